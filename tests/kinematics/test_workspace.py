"""Workspace sampling: grid and uniform random poses inside the WCW."""

from __future__ import annotations

import numpy as np
import pytest

from kinematics.workspace import grid_poses, random_poses
from tests.conftest import random_configs


def test_grid_is_every_lattice_pose_inside_the_workspace(robot):
    config = robot.nominal_configuration()
    step_m, step_deg = 0.05, 10.0
    poses = grid_poses(robot, config, step_m=step_m, step_deg=step_deg, min_tension_factor=0.05)
    assert len(poses) > 100
    # On the lattice of step multiples.
    assert np.allclose(poses[:, :2] / step_m, np.round(poses[:, :2] / step_m), atol=1e-9)
    assert np.allclose(np.degrees(poses[:, 2]) / step_deg, np.round(np.degrees(poses[:, 2]) / step_deg), atol=1e-9)
    # Exactly the lattice points of the pose bounds that pass the workspace test.
    lo, hi = robot.pose_bounds(config)
    axes = [
        np.arange(np.ceil(lo[0, k] / s), np.floor(hi[0, k] / s) + 1) * s
        for k, s in enumerate((step_m, step_m, np.radians(step_deg)))
    ]
    lattice = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = lattice[robot.in_workspace(lattice, config, min_tension_factor=0.05)]
    assert len(inside) == len(poses)
    assert np.allclose(np.sort(inside, axis=0), np.sort(poses, axis=0), atol=1e-12)
    assert np.all(robot.tension_factor(poses, config) > 0.05)


def test_random_poses_are_inside_and_uniform(robot):
    config = robot.nominal_configuration()
    poses = random_poses(robot, config, seed=1, count=20_000, min_tension_factor=0.05, min_cable_m=0.05)
    assert np.all(robot.in_workspace(poses, config, min_tension_factor=0.05, min_cable_m=0.05))
    assert np.all(robot.inverse(poses, config) >= 0.05)
    # Uniform in the workspace: its mean matches the mean of a fine grid of the same region,
    # within 4 standard errors of the sample mean plus the grid's own error (under half a step).
    steps = np.array([0.01, 0.01, np.radians(2.0)])
    grid = grid_poses(robot, config, step_m=steps[0], step_deg=2.0, min_tension_factor=0.05, min_cable_m=0.05)
    standard_error = grid.std(axis=0) / np.sqrt(len(poses))
    assert np.all(np.abs(poses.mean(axis=0) - grid.mean(axis=0)) < 4 * standard_error + steps / 2)


def test_random_poses_per_configuration_and_reproducible(robot):
    configs = random_configs(robot, 500, np.random.default_rng(2))
    first = random_poses(robot, configs, seed=3)
    assert np.all(robot.in_workspace(first, configs))
    assert np.array_equal(first, random_poses(robot, configs, seed=3))
    assert not np.array_equal(first, random_poses(robot, configs, seed=4))


def test_an_empty_workspace_is_refused_not_filled(robot):
    with pytest.raises(ValueError, match="workspace may be empty"):
        random_poses(robot, robot.nominal_configuration(), seed=0, count=3, min_tension_factor=0.9999)
    with pytest.raises(ValueError, match="give `count`"):
        random_poses(robot, robot.nominal_configuration(), seed=0)
    with pytest.raises(ValueError, match="steps must be positive"):
        grid_poses(robot, robot.nominal_configuration(), step_m=0.0)
