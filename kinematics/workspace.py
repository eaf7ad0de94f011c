"""Pose sampling inside the wrench-closure workspace (WCW) of a configuration."""

from __future__ import annotations

import numpy as np

from kinematics.robot import Robot, as_configs

OVERSAMPLE = 16
BLOCK_ROWS = 512
MAX_ROUNDS = 400


def grid_poses(
    robot: Robot,
    config: np.ndarray,
    step_m: float = 0.005,
    step_deg: float = 0.5,
    min_tension_factor: float = 0.0,
    min_cable_m: float | None = None,
) -> np.ndarray:
    """Every pose of a regular grid (multiples of the steps) inside the workspace of one
    configuration (6,), as in the published data set (0.5 cm, 0.5 deg). Shape (M, 3). Built
    one phi slice at a time (`grid_slice`), so memory holds the result and one slice."""
    slices = [
        grid_slice(robot, config, phi, step_m, min_tension_factor, min_cable_m) for phi in grid_angles(robot, config, step_deg)
    ]
    return np.concatenate(slices) if slices else np.empty((0, 3))


def grid_angles(robot: Robot, config: np.ndarray, step_deg: float) -> np.ndarray:
    """The grid's phi values (radians): multiples of step_deg within the phi limits."""
    _check_grid(config, step_deg)
    lo, hi = robot.pose_bounds(config)
    return np.radians(_multiples(np.degrees(lo[0, 2]), np.degrees(hi[0, 2]), step_deg))


def grid_slice(
    robot: Robot,
    config: np.ndarray,
    phi: float,
    step_m: float = 0.005,
    min_tension_factor: float = 0.0,
    min_cable_m: float | None = None,
) -> np.ndarray:
    """The grid poses at one phi inside the workspace, x-major then y, shape (M, 3)."""
    poses = lattice(robot, config, phi, step_m)
    return poses[robot.in_workspace(poses, config, min_tension_factor, min_cable_m)]


def lattice(robot: Robot, config: np.ndarray, phi: float, step_m: float) -> np.ndarray:
    """Every multiple of `step_m` in x and y within the pose bounds of one configuration (6,) at one phi, x-major
    then y, (M, 3): the grid before any region is cut from it."""
    _check_grid(config, step_m)
    lo, hi = robot.pose_bounds(config)
    gx, gy = (
        g.ravel()
        for g in np.meshgrid(_multiples(lo[0, 0], hi[0, 0], step_m), _multiples(lo[0, 1], hi[0, 1], step_m), indexing="ij")
    )
    return np.stack([gx, gy, np.full(gx.shape, phi)], axis=1)


def _check_grid(config: np.ndarray, step: float) -> None:
    if np.shape(config) != (6,):
        raise ValueError(f"config: expected one configuration of shape (6,), got shape {np.shape(config)}")
    if not step > 0:
        raise ValueError(f"grid steps must be positive, got {step}")


def random_poses(
    robot: Robot,
    configs: np.ndarray,
    seed: int | np.random.Generator = 0,
    count: int | None = None,
    min_tension_factor: float = 0.0,
    min_cable_m: float | None = None,
) -> np.ndarray:
    """One pose drawn uniformly from the workspace of each configuration (N, 6), or `count`
    poses for one configuration (6,). Rejection sampling from the pose bounds; raises
    ValueError naming the configurations whose workspace looks empty."""
    configs = np.asarray(configs, dtype=float)
    if configs.ndim == 1:
        if count is None:
            raise ValueError("random_poses: give `count` when sampling one configuration")
        configs = np.broadcast_to(configs, (count, 6))
    configs = as_configs(configs, None)
    rng = np.random.default_rng(seed)
    ax, ay = robot.anchor_xy(configs)
    lo, hi = robot.bounds_of_anchors((ax, ay))
    poses = np.full((3, len(configs)), np.nan)
    pending = np.arange(len(configs))
    for _ in range(MAX_ROUNDS):
        if not pending.size:
            return np.ascontiguousarray(poses.T)
        # Candidates in cache-sized blocks: memory stays flat whatever the number of rows.
        unfound = []
        for block in np.array_split(pending, -(-pending.size // BLOCK_ROWS)):
            rows = np.repeat(block, OVERSAMPLE)
            low, high = lo[:, rows], hi[:, rows]
            candidates = low + rng.random(low.shape) * (high - low)
            inside = robot.in_workspace_at(candidates, (ax[:, rows], ay[:, rows]), (low, high), min_tension_factor, min_cable_m)
            hit = inside.reshape(-1, OVERSAMPLE)
            found = np.flatnonzero(hit.any(axis=1))
            first = np.argmax(hit[found], axis=1)
            poses[:, block[found]] = candidates[:, found * OVERSAMPLE + first]
            unfound.append(np.delete(block, found))
        pending = np.concatenate(unfound)
    raise ValueError(
        f"no pose found inside the workspace for {pending.size} configuration(s) after "
        f"{MAX_ROUNDS * OVERSAMPLE} draws each (first: row {pending[0]}); the workspace may be empty"
    )


def _multiples(lo: float, hi: float, step: float) -> np.ndarray:
    """Multiples of step within [lo, hi], so grids line up across configurations."""
    return step * np.arange(np.ceil(lo / step - 1e-9), np.floor(hi / step + 1e-9) + 1)
