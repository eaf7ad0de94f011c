"""The planar cable robot: inverse kinematics, Jacobian, structure matrix and workspace.

Shapes: poses (N, 3) as (x, y, phi); configurations (N, 6) as (u1..u4, alpha, beta), or one
(6,) configuration shared by all N poses; lengths (N, 4). SI units, radians.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cablesquad.errors import UserError
from kinematics.noise import NoiseModel, resolution_noise
from kinematics.robot_config import RobotConfig, load_robot_config

if TYPE_CHECKING:
    from kinematics.fk import FKResult

SINGULAR_TENSION_SCALE = 1e-12
# Measured inputs this far outside the configured limits are still accepted: encoder noise
# around a limit (an anchor parked at u = 0) is not a broken sensor.
INPUT_MARGIN_M = 0.005
INPUT_MARGIN_RAD = float(np.radians(0.5))
WORKSPACE_BLOCK = 8192  # poses per evaluation: small enough for the working set to stay in cache


class Robot:
    """Geometry of one robot, with vectorised kinematics over batches of poses."""

    def __init__(self, config: RobotConfig) -> None:
        self.config = config
        base = np.zeros((4, 2))
        angle = np.zeros(4, dtype=int)
        for column, name in ((0, "alpha"), (1, "beta")):
            cable = config.stay_cables[name]
            for anchor in cable.anchors:
                base[anchor - 1] = cable.base_m
                angle[anchor - 1] = column
        self.base = base
        self.angle_column = angle
        self.attachments = np.asarray(config.attachments_m, dtype=float)
        self.length_limits = config.cable_length_m
        self.u_limits = config.u_m
        self.alpha_limits = _radians(config.alpha_deg)
        self.beta_limits = _radians(config.beta_deg)
        self.phi_limits = _radians(config.phi_deg)
        self.accepted_lengths = _widened(self.length_limits, INPUT_MARGIN_M)
        self.accepted_u = _widened(self.u_limits, INPUT_MARGIN_M)
        self.accepted_alpha = _widened(self.alpha_limits, INPUT_MARGIN_RAD)
        self.accepted_beta = _widened(self.beta_limits, INPUT_MARGIN_RAD)
        self.platform_radius = float(np.max(np.linalg.norm(self.attachments, axis=1)))
        self.base_list = [tuple(p) for p in base.tolist()]
        self.angle_column_list = angle.tolist()
        self.attachments_list = [tuple(p) for p in self.attachments.tolist()]
        self.noise = noise_model(config)

    @classmethod
    def from_yaml(cls, path: str | Path) -> Robot:
        """Load and validate `configs/robot/*.yaml`; raises ConfigError naming file and key."""
        return cls(load_robot_config(path))

    @property
    def content_hash(self) -> str:
        return self.config.content_hash

    def nominal_configuration(self) -> np.ndarray:
        """The config's nominal (u1..u4, alpha, beta) in metres and radians, shape (6,)."""
        nominal = self.config.nominal
        if nominal is None:
            raise UserError(f"robot {self.config.name!r} has no nominal configuration")
        return np.array([*nominal.u_m, np.radians(nominal.alpha_deg), np.radians(nominal.beta_deg)])

    def anchors(self, configs: np.ndarray) -> np.ndarray:
        """Anchor points A_i(u_i) in {g}, shape (N, 4, 2)."""
        ax, ay = self.anchor_xy(as_configs(configs, None))
        return np.stack([ax.T, ay.T], axis=-1)

    def inverse(self, poses: np.ndarray, configs: np.ndarray) -> np.ndarray:
        """Cable lengths l_i = ||A_i - p - R(phi) B_i||, shape (N, 4). Closed form, unique."""
        poses = as_poses(poses)
        vx, vy, _, _ = self.cable_vectors(poses.T, self.anchor_xy(as_configs(configs, len(poses))))
        return np.sqrt(vx * vx + vy * vy).T

    def jacobian(self, poses: np.ndarray, configs: np.ndarray) -> np.ndarray:
        """d l_i / d (x, y, phi), shape (N, 4, 3); equals -W^T (W the structure matrix)."""
        _, jx, jy, jp = self._length_jacobian(poses, configs)
        return np.stack([jx.T, jy.T, jp.T], axis=-1)

    def structure_matrix(self, poses: np.ndarray, configs: np.ndarray) -> np.ndarray:
        """W, shape (N, 3, 4): column i is the unit cable direction e_i and the moment B_i^g x e_i."""
        return -np.swapaxes(self.jacobian(poses, configs), 1, 2)

    def tension_factor(self, poses: np.ndarray, configs: np.ndarray) -> np.ndarray:
        """TF = min(n)/max(n) of the null vector n of W, shape (N,).

        In (0, 1] inside the wrench-closure workspace, <= 0 outside it (mixed signs), NaN where
        W has rank below 3 (no unique null vector).
        """
        _, jx, jy, jp = self._length_jacobian(poses, configs)
        return tension_factor(jx, jy, jp)

    def in_workspace(
        self, poses: np.ndarray, configs: np.ndarray, min_tension_factor: float = 0.0, min_cable_m: float | None = None
    ) -> np.ndarray:
        """Inside the WCW with TF > min_tension_factor, inside the pose bounds, and every cable
        within its length limits (raised to `min_cable_m` when given), shape (N,)."""
        poses = as_poses(poses)
        configs = as_configs(configs, len(poses))
        out = np.empty(len(poses), dtype=bool)
        for start in range(0, len(poses), WORKSPACE_BLOCK):
            block = slice(start, start + WORKSPACE_BLOCK)
            anchors = self.anchor_xy(configs[block])
            out[block] = self.in_workspace_at(
                np.ascontiguousarray(poses[block].T), anchors, self.bounds_of_anchors(anchors), min_tension_factor, min_cable_m
            )
        return out

    def in_workspace_at(
        self, poses: np.ndarray, anchors, bounds, min_tension_factor: float = 0.0, min_cable_m: float | None = None
    ) -> np.ndarray:
        """`in_workspace` for component-major poses (3, N) with anchors (`anchor_xy`) and
        bounds (`bounds_of_anchors`) already at hand, as samplers that reuse them need."""
        lengths, jx, jy, jp = length_jacobian(*self.cable_vectors(poses, anchors))
        shortest = self.length_limits[0] if min_cable_m is None else max(self.length_limits[0], min_cable_m)
        lo, hi = bounds
        with np.errstate(invalid="ignore"):
            return (
                (tension_factor(jx, jy, jp) > max(min_tension_factor, 0.0))
                & np.all((lengths >= shortest) & (lengths <= self.length_limits[1]), axis=0)
                & np.all((poses >= lo) & (poses <= hi), axis=0)
            )

    def configuration_sensitivity(self, poses: np.ndarray, configs: np.ndarray) -> np.ndarray:
        """d l_i / d (u_i, alpha, beta), shape (N, 4, 3): how each cable length moves with its own
        anchor's position and with the inclination of each stay cable (zero for the other one)."""
        poses = as_poses(poses)
        configs = as_configs(configs, len(poses))
        vx, vy, _, _ = self.cable_vectors(poses.T, self.anchor_xy(configs))
        lengths = np.sqrt(vx * vx + vy * vy)
        angles = configs[:, 4:6].T[self.angle_column]  # (4, N): each cable's stay cable inclination
        cos_t, sin_t = np.cos(angles), np.sin(angles)
        with np.errstate(invalid="ignore", divide="ignore"):
            du = (-vx * cos_t + vy * sin_t) / lengths
            dtheta = configs[:, :4].T * (vx * sin_t + vy * cos_t) / lengths
        out = np.zeros((len(poses), 4, 3))
        out[:, :, 0] = du.T
        for column in (0, 1):
            mine = self.angle_column == column
            out[:, mine, 1 + column] = dtheta[mine].T
        return out

    def pose_bounds(self, configs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Box that holds every pose the platform can take: the anchors' bounding box grown by
        the platform radius, and the configured phi limits. Each (N, 3)."""
        lo, hi = self.bounds_of_anchors(self.anchor_xy(as_configs(configs, None)))
        return lo.T, hi.T

    def anchor_xy(self, configs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Anchor coordinates x and y, cable-major (4, N) each, for validated configurations (N, 6).

        The batch kernels keep cables (and pose components) on the first axis so that every
        operation runs over long contiguous rows of N samples.
        """
        u = configs[:, :4].T
        angles = configs[:, 4:6].T
        column = self.angle_column
        return self.base[:, :1] - u * np.cos(angles)[column], self.base[:, 1:] + u * np.sin(angles)[column]

    def cable_vectors(self, poses: np.ndarray, anchors: tuple[np.ndarray, np.ndarray]):
        """v_i = A_i - p - R(phi) B_i and R(phi) B_i as (x, y) pairs, cable-major (4, N), from
        component-major poses (3, N) and `anchor_xy`."""
        ax, ay = anchors
        c = np.cos(poses[2])
        s = np.sin(poses[2])
        bx, by = self.attachments[:, :1], self.attachments[:, 1:]
        rbx = bx * c - by * s
        rby = bx * s + by * c
        vx = ax - poses[0] - rbx
        vy = ay - poses[1] - rby
        return vx, vy, rbx, rby

    def bounds_of_anchors(self, anchors: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """`pose_bounds`, component-major (3, N), from `anchor_xy`."""
        ax, ay = anchors
        r = self.platform_radius
        n = ax.shape[1]
        lo = np.stack([ax.min(axis=0) - r, ay.min(axis=0) - r, np.full(n, self.phi_limits[0])])
        hi = np.stack([ax.max(axis=0) + r, ay.max(axis=0) + r, np.full(n, self.phi_limits[1])])
        return lo, hi

    def _length_jacobian(self, poses: np.ndarray, configs: np.ndarray):
        poses = as_poses(poses)
        return length_jacobian(*self.cable_vectors(poses.T, self.anchor_xy(as_configs(configs, len(poses)))))

    def valid_configurations(self, configs: np.ndarray) -> np.ndarray:
        """Finite and within the accepted range (limits plus the input margin) of u, alpha and
        beta, shape (N,)."""
        configs = as_configs(configs, None)
        u, alpha, beta = configs[:, :4], configs[:, 4], configs[:, 5]
        with np.errstate(invalid="ignore"):
            return (
                np.all(np.isfinite(configs), axis=1)
                & np.all((u >= self.accepted_u[0]) & (u <= self.accepted_u[1]), axis=1)
                & (alpha >= self.accepted_alpha[0])
                & (alpha <= self.accepted_alpha[1])
                & (beta >= self.accepted_beta[0])
                & (beta <= self.accepted_beta[1])
            )

    def valid_lengths(self, lengths: np.ndarray) -> np.ndarray:
        """Finite and within the accepted range (limits plus the input margin) of cable lengths, shape (N,)."""
        lo, hi = self.accepted_lengths
        with np.errstate(invalid="ignore"):
            return np.all(np.isfinite(lengths) & (lengths >= lo) & (lengths <= hi), axis=1)

    def forward(self, lengths: np.ndarray, configs: np.ndarray, initial: np.ndarray, **options) -> FKResult:
        """FK refinement (Levenberg-Marquardt within the pose bounds) from initial guesses; see `kinematics.fk.refine`."""
        from kinematics.fk import refine

        return refine(self, lengths, configs, initial, **options)

    def forward_random_start(
        self, lengths: np.ndarray, configs: np.ndarray, seed: int | np.random.Generator = 0, **options
    ) -> FKResult:
        """Baseline FK: Gauss-Newton from one random guess per sample; see `kinematics.fk.random_start`."""
        from kinematics.fk import random_start

        return random_start(self, lengths, configs, seed=seed, **options)


def noise_model(config: RobotConfig) -> NoiseModel:
    """The robot file's noise model; where it states none, the encoders' quantisation: one tick
    of the coarsest winch and wheel encoder, and one micro-degree of the inclinometers (the wire
    format's unit), each over sqrt(12)."""
    if config.noise is not None:
        noise = config.noise
        return NoiseModel(
            noise.length_mm * 1e-3, noise.anchor_mm * 1e-3, math.radians(noise.inclination_deg), noise.timing_ms * 1e-3
        )
    length, inclination = resolution_noise(min(map(abs, config.encoders.winch.ticks_per_m)))
    anchor, _ = resolution_noise(min(map(abs, config.encoders.wheel.ticks_per_m)))
    return NoiseModel(length, anchor, inclination)


def length_jacobian(vx, vy, rbx, rby):
    """Cable lengths and their derivatives by x, y and phi, cable-major (4, N), from `cable_vectors`."""
    lengths = np.sqrt(vx * vx + vy * vy)
    with np.errstate(invalid="ignore", divide="ignore"):
        minus_inv = -1.0 / lengths
        return lengths, vx * minus_inv, vy * minus_inv, (rbx * vy - rby * vx) * minus_inv


def tension_factor(jx, jy, jp) -> np.ndarray:
    """TF from the cable-major Jacobian columns (4, N): the null vector of W = -J^T is the
    generalised cross product of J^T's columns, normalised so its largest entry is positive."""
    cols = [(jx[i], jy[i], jp[i]) for i in range(4)]

    def det(a, b, c):
        return a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) + a[2] * (b[0] * c[1] - b[1] * c[0])

    n = np.stack(
        [
            det(cols[1], cols[2], cols[3]),
            -det(cols[0], cols[2], cols[3]),
            det(cols[0], cols[1], cols[3]),
            -det(cols[0], cols[1], cols[2]),
        ]
    )
    largest = np.max(n, axis=0)
    smallest = np.min(n, axis=0)
    flip = -smallest > largest
    top = np.where(flip, -smallest, largest)
    bottom = np.where(flip, -largest, smallest)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(top > SINGULAR_TENSION_SCALE, bottom / top, np.nan)


def as_poses(poses: np.ndarray) -> np.ndarray:
    """Validate the shape of a batch of poses, (N, 3)."""
    return _as_batch(poses, 3, "poses (x, y, phi)")


def as_lengths(lengths: np.ndarray) -> np.ndarray:
    """Validate the shape of a batch of cable lengths, (N, 4)."""
    return _as_batch(lengths, 4, "lengths (l1..l4)")


def as_configs(configs: np.ndarray, n: int | None) -> np.ndarray:
    """Validate configurations, (N, 6) or one (6,) broadcast to n rows."""
    configs = np.asarray(configs, dtype=float)
    if configs.shape == (6,):
        return configs[None] if n in (None, 1) else np.broadcast_to(configs, (n, 6))
    configs = _as_batch(configs, 6, "configurations (u1..u4, alpha, beta)")
    if n is not None and len(configs) != n:
        raise ValueError(f"configurations: expected {n} rows (one per sample) or a single (6,) row, got {len(configs)}")
    return configs


def _as_batch(values: np.ndarray, width: int, what: str) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    if values.ndim != 2 or values.shape[1] != width:
        raise ValueError(f"{what}: expected an array of shape (N, {width}), got shape {values.shape}")
    return values


def _widened(interval: tuple[float, float], margin: float) -> tuple[float, float]:
    return interval[0] - margin, interval[1] + margin


def _radians(interval_deg: tuple[float, float]) -> tuple[float, float]:
    lo, hi = interval_deg
    return float(np.radians(lo)), float(np.radians(hi))
