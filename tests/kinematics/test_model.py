"""IK, Jacobian, structure matrix and tension factor against independent computations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import null_space

from tests.conftest import random_configs, random_samples


def reference_lengths(robot, pose, config):
    """Design brief, section 2, one cable at a time with an explicit rotation matrix."""
    x, y, phi = pose
    rotation = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    cables = robot.config.stay_cables
    out = []
    for i in range(4):
        name = "beta" if i + 1 in cables["beta"].anchors else "alpha"
        theta = config[5] if name == "beta" else config[4]
        anchor = np.array(cables[name].base_m) + config[i] * np.array([-np.cos(theta), np.sin(theta)])
        out.append(np.linalg.norm(anchor - np.array([x, y]) - rotation @ np.array(robot.config.attachments_m[i])))
    return np.array(out)


def poses_in_bounds(robot, n, seed):
    """Random configurations and poses uniform in their bounds, inside the WCW or not."""
    rng = np.random.default_rng(seed)
    configs = random_configs(robot, n, rng)
    lo, hi = robot.pose_bounds(configs)
    return rng.uniform(lo, hi), configs


def test_inverse_matches_the_published_formula(robot):
    poses, configs = poses_in_bounds(robot, 200, seed=3)
    lengths = robot.inverse(poses, configs)
    expected = np.array([reference_lengths(robot, p, q) for p, q in zip(poses, configs)])
    assert np.allclose(lengths, expected, rtol=1e-14, atol=1e-15)


def test_inverse_of_a_hand_computed_pose(robot):
    config = np.array([0.0, 0.0, 0.0, 0.0, np.radians(30.0), np.radians(45.0)])
    lengths = robot.inverse(np.array([[0.1, 0.2, 0.0]]), config)[0]
    # u = 0 puts every anchor at its stay cable's base point; phi = 0 leaves B_i unrotated.
    expected = [
        np.hypot(0.125 - 0.1 + 0.095, -0.2 + 0.095),
        np.hypot(0.23 - 0.1 - 0.095, -0.2 + 0.095),
        np.hypot(0.23 - 0.1 - 0.095, -0.2 - 0.095),
        np.hypot(0.125 - 0.1 + 0.095, -0.2 - 0.095),
    ]
    assert np.allclose(lengths, expected, rtol=1e-15)


def test_one_shared_configuration_broadcasts(robot):
    poses, configs = random_samples(robot, 20, seed=4)
    shared = robot.inverse(poses, configs[0])
    assert np.array_equal(shared, robot.inverse(poses, np.tile(configs[0], (20, 1))))


def test_jacobian_matches_central_differences(robot):
    poses, configs = random_samples(robot, 500, seed=5)
    analytic = robot.jacobian(poses, configs)
    h = 1e-6
    numeric = np.empty_like(analytic)
    for k in range(3):
        step = np.zeros(3)
        step[k] = h
        numeric[:, :, k] = (robot.inverse(poses + step, configs) - robot.inverse(poses - step, configs)) / (2 * h)
    # Truncation h^2/6 |l'''| with cables >= 5 cm (|l'''| <~ 1/l^2 ~ 400) gives ~1e-10;
    # rounding eps * l / h ~ 1e-10 for l <~ 1 m.
    assert np.max(np.abs(analytic - numeric)) < 1e-8


def test_structure_matrix_null_vector_and_tension_factor(robot):
    poses, configs = poses_in_bounds(robot, 300, seed=6)
    w = robot.structure_matrix(poses, configs)
    assert np.allclose(np.linalg.norm(w[:, :2, :], axis=1), 1.0, rtol=1e-14)
    tf = robot.tension_factor(poses, configs)
    for wi, t in zip(w, tf):
        n = null_space(wi)[:, 0]
        n = n * np.sign(n[np.argmax(np.abs(n))])
        assert t == pytest.approx(n.min() / n.max(), abs=1e-9)
    assert np.all((tf > -1 - 1e-12) & (tf <= 1 + 1e-12))
    assert 0 < np.mean(tf > 0) < 1, "random poses in the bounds should fall both inside and outside the WCW"


def test_workspace_membership_follows_tension_factor_and_limits(robot):
    poses, configs = poses_in_bounds(robot, 2000, seed=7)
    tf = robot.tension_factor(poses, configs)
    lengths = robot.inverse(poses, configs)
    inside = robot.in_workspace(poses, configs, min_tension_factor=0.1, min_cable_m=0.05)
    assert np.array_equal(inside, (tf > 0.1) & np.all((lengths >= 0.05) & (lengths <= 3.0), axis=1))


def test_wrong_shapes_are_refused(robot):
    with pytest.raises(ValueError, match=r"poses \(x, y, phi\): expected an array of shape \(N, 3\), got shape \(3,\)"):
        robot.inverse(np.zeros(3), robot.nominal_configuration())
    with pytest.raises(ValueError, match="configurations: expected 2 rows"):
        robot.inverse(np.zeros((2, 3)), np.zeros((3, 6)))
    with pytest.raises(ValueError, match=r"shape \(N, 6\)"):
        robot.inverse(np.zeros((2, 3)), np.zeros((2, 5)))
