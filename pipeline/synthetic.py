"""Synthetic samples from a recipe: configurations, poses inside their region (the wrench-closure
workspace, the cable length limits, or a mix of both by shares), and the inverse kinematics,
generated in shards across processes and written as Parquet.

Shards depend only on the recipe (never on the number of workers), so the output is the same
bit for bit whatever machine builds it.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cablesquad.errors import UserError
from cablesquad.splits import SPLITS
from kinematics.robot import Robot
from kinematics.workspace import MAX_ROUNDS, grid_angles, lattice, random_poses
from pipeline.recipe import CABLE_LIMITS, WRENCH_CLOSURE, Poses, Recipe, Stream
from pipeline.table import rows, write_shard

ROWS_PER_SHARD = 100_000


@dataclass(frozen=True)
class Shard:
    index: int
    first_config: int
    configs: np.ndarray  # (k, 6)


def configurations(recipe: Recipe, robot: Robot) -> np.ndarray:
    """The recipe's configurations (C, 6), metres and radians."""
    nominal = robot.nominal_configuration()
    spec = recipe.configurations
    if spec.kind == "nominal":
        return nominal[None]
    rng = np.random.default_rng([recipe.seed, Stream.CONFIGURATIONS])
    u = np.clip(nominal[:4] + rng.uniform(*spec.u_offset_m, (spec.count, 4)), robot.u_limits[0], robot.u_limits[1])
    alpha = np.radians(rng.uniform(*spec.alpha_deg, spec.count))
    beta = np.radians(rng.uniform(*spec.beta_deg, spec.count))
    return np.column_stack([u, alpha, beta])


def configuration_splits(recipe: Recipe, count: int) -> np.ndarray:
    """For split group `configuration`: the split of each configuration, by a seeded shuffle."""
    order = np.random.default_rng([recipe.seed, Stream.CONFIGURATION_SPLITS]).permutation(count)
    return assign_splits(order, count, recipe.split.fractions)


def assign_splits(order: np.ndarray, n: int, fractions) -> np.ndarray:
    """Split names for n items, cutting the shuffled `order` by the fractions."""
    cuts = np.round(np.cumsum(fractions)[:2] * n).astype(int)
    names = np.empty(n, dtype=object)
    names[order[: cuts[0]]], names[order[cuts[0] : cuts[1]]], names[order[cuts[1] :]] = SPLITS
    return names


def generate(
    recipe: Recipe, folder: Path, workers: int | None = None, progress: Callable[[int], None] | None = None
) -> list[dict]:
    """Write the recipe's synthetic samples as Parquet shards in `folder`; returns their
    manifest entries in shard order."""
    robot = recipe.robot()
    if recipe.poses.kind == "grid":
        return _grid(recipe, robot, folder, workers, progress)
    configs = configurations(recipe, robot)
    per_shard = max(1, ROWS_PER_SHARD // recipe.poses.per_configuration)
    shards = [Shard(i, start, configs[start : start + per_shard]) for i, start in enumerate(range(0, len(configs), per_shard))]
    splits = configuration_splits(recipe, len(configs)) if recipe.split.group == "configuration" else None
    jobs = [(recipe, shard, folder, splits) for shard in shards]
    return _run(_random_shard, jobs, workers, progress)


def _run(function, jobs, workers, progress) -> list[dict]:
    workers = min(workers or os.cpu_count() or 1, len(jobs))
    if workers <= 1:
        results = []
        for job in jobs:
            results.append(function(job))
            if progress:
                progress(results[-1]["rows"])
        return results
    with multiprocessing.get_context("fork").Pool(workers) as pool:
        results = []
        for result in pool.imap(function, jobs):
            results.append(result)
            if progress:
                progress(result["rows"])
        return results


def _random_shard(job) -> dict:
    recipe, shard, folder, splits = job
    robot = recipe.robot()
    n = recipe.poses.per_configuration
    q = np.repeat(shard.configs, n, axis=0)
    rng = np.random.default_rng([recipe.seed, Stream.RANDOM_POSES, shard.index])
    try:
        poses = _region_poses(robot, q, recipe.poses, rng)
    except ValueError as exc:
        raise EmptyWorkspace(f"recipe {recipe.name!r}: {exc}") from None
    config_index = np.repeat(np.arange(shard.first_config, shard.first_config + len(shard.configs)), n)
    if splits is not None:
        split = splits[config_index]
    else:
        split = assign_splits(rng.permutation(len(q)), len(q), recipe.split.fractions)
    group = np.array([f"config-{i:07d}" for i in config_index], dtype=object)
    table = rows(q, robot.inverse(poses, q), poses, "synthetic", group, 0, 1.0, split)
    return write_shard(table, folder / f"synthetic-{shard.index:05d}.parquet")


def _region_poses(robot: Robot, configs: np.ndarray, spec: Poses, rng: np.random.Generator) -> np.ndarray:
    """One pose (N, 3) per row of `configs` (N, 6), uniform in the region the row drew by the shares
    (a single region draws nothing, so it samples as before regions existed). ValueError where a
    region looks empty."""
    drawn = (
        np.zeros(len(configs), dtype=int) if len(spec.region) == 1 else rng.choice(len(spec.region), len(configs), p=spec.shares)
    )
    poses = np.empty((len(configs), 3))
    for index, (name, _) in enumerate(spec.region):
        rows = drawn == index
        if not rows.any():
            continue
        if name == WRENCH_CLOSURE:
            poses[rows] = random_poses(
                robot, configs[rows], seed=rng, min_tension_factor=spec.min_tension_factor, min_cable_m=spec.min_cable_m
            )
        else:
            poses[rows] = _within_limits_poses(robot, configs[rows], spec.min_cable_m, rng)
    return poses


def _within_cable_limits(robot: Robot, poses: np.ndarray, configs: np.ndarray, min_cable_m: float) -> np.ndarray:
    """Inside the pose bounds with every cable within the robot's length limits (the shortest
    raised to `min_cable_m`), whatever the tension factor: the `cable-limits` region, shape (N,)."""
    lo, hi = robot.pose_bounds(configs)
    lengths = robot.inverse(poses, configs)
    shortest = max(robot.length_limits[0], min_cable_m)
    return np.all((lengths >= shortest) & (lengths <= robot.length_limits[1]), axis=1) & np.all(
        (poses >= lo) & (poses <= hi), axis=1
    )


def _within_limits_poses(robot: Robot, configs: np.ndarray, min_cable_m: float, rng: np.random.Generator) -> np.ndarray:
    """One pose (N, 3) per row of `configs` (N, 6), uniform in its `cable-limits` region: rejection from the pose bounds."""
    lo, hi = robot.pose_bounds(configs)
    poses = np.full((len(configs), 3), np.nan)
    pending = np.arange(len(configs))
    for _ in range(MAX_ROUNDS):
        candidates = lo[pending] + rng.random((pending.size, 3)) * (hi[pending] - lo[pending])
        inside = _within_cable_limits(robot, candidates, configs[pending], min_cable_m)
        poses[pending[inside]] = candidates[inside]
        pending = pending[~inside]
        if not pending.size:
            return poses
    raise ValueError(
        f"no pose found within the cable length limits for {pending.size} configuration(s) after {MAX_ROUNDS} draws "
        f"each (first: row {pending[0]}); the region may be empty"
    )


def _grid(recipe: Recipe, robot: Robot, folder: Path, workers, progress) -> list[dict]:
    """The grid of the nominal configuration: phi slices in parallel, then the seeded draw of
    `limit` poses (by the regions' shares where they mix) and the split, then shards."""
    spec = recipe.poses
    q = configurations(recipe, robot)[0]
    angles = grid_angles(robot, q, spec.step_deg)
    blocks = np.array_split(np.arange(len(angles)), max(1, min(len(angles), 8 * (workers or os.cpu_count() or 1))))
    pieces = _run(_grid_slices, [(recipe, q, angles[block]) for block in blocks], workers, None)
    poses = np.concatenate([p["poses"] for p in pieces])
    if not len(poses):
        raise EmptyWorkspace(f"recipe {recipe.name!r}: no grid pose lies inside the region")
    rng = np.random.default_rng([recipe.seed, Stream.GRID])
    if len(spec.region) > 1:
        poses = poses[_mixed_draw(recipe, np.concatenate([p["members"] for p in pieces]), rng)]
    elif spec.limit and spec.limit < len(poses):
        poses = poses[np.sort(rng.choice(len(poses), spec.limit, replace=False))]
    split = assign_splits(rng.permutation(len(poses)), len(poses), recipe.split.fractions)
    lengths = robot.inverse(poses, q)
    out = []
    for index, start in enumerate(range(0, len(poses), ROWS_PER_SHARD)):
        part = slice(start, start + ROWS_PER_SHARD)
        n = len(poses[part])
        table = rows(np.tile(q, (n, 1)), lengths[part], poses[part], "synthetic", "config-0000000", 0, 1.0, split[part])
        out.append(write_shard(table, folder / f"synthetic-{index:05d}.parquet"))
        if progress:
            progress(n)
    return out


def _mixed_draw(recipe: Recipe, members: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices, in grid order, of `limit` grid poses: a multinomial count per region by its share,
    each drawn from that region's poses not drawn already (a pose is kept once). `members`: (M, R)."""
    spec = recipe.poses
    taken = np.zeros(len(members), dtype=bool)
    for (name, _), count, member in zip(spec.region, rng.multinomial(spec.limit, spec.shares), members.T):
        free = np.flatnonzero(member & ~taken)
        if count > len(free):
            raise EmptyWorkspace(
                f"recipe {recipe.name!r}: region {name}'s share of limit {spec.limit:,} is {count:,} poses, the grid "
                f"holds {len(free):,} more of them: lower limit or take a finer step"
            )
        taken[rng.choice(free, count, replace=False)] = True
    return np.flatnonzero(taken)


def _grid_slices(job) -> dict:
    """The grid poses at the given phi values that lie in any region of the recipe, in order
    (x-major then y, as `kinematics.workspace.grid_slice`), and which regions each lies in."""
    recipe, q, angles = job
    robot = recipe.robot()
    spec = recipe.poses
    poses, members = [np.empty((0, 3))], [np.empty((0, len(spec.region)), dtype=bool)]
    for phi in angles:
        candidates = lattice(robot, q, phi, spec.step_m)
        inside = np.column_stack([_in_region(robot, candidates, q, spec, name) for name, _ in spec.region])
        kept = inside.any(axis=1)
        poses.append(candidates[kept])
        members.append(inside[kept])
    return {"poses": np.concatenate(poses), "members": np.concatenate(members), "rows": 0}


def _in_region(robot: Robot, poses: np.ndarray, config: np.ndarray, spec: Poses, name: str) -> np.ndarray:
    """Which poses lie in region `name` of one configuration."""
    if name == CABLE_LIMITS:
        return _within_cable_limits(robot, poses, config, spec.min_cable_m)
    return robot.in_workspace(poses, config, spec.min_tension_factor, spec.min_cable_m)


class EmptyWorkspace(UserError):
    """A recipe whose workspace holds no pose."""
