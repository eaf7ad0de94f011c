"""FK solvers: exact recovery, honest verdicts, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from scipy.optimize import least_squares

from kinematics import Robot, Verdict
from kinematics.fk import refine
from kinematics.lm import STEP_TOL
from tests.conftest import PAPER_YAML, perturb, random_samples

POSE_TOL = 1e-9  # metres and radians: what exact data and a converged refinement must reach


@pytest.fixture(scope="module")
def samples(robot):
    poses, configs = random_samples(robot, 10_000, seed=11)
    return poses, configs, robot.inverse(poses, configs)


def pose_error(result, truth):
    return np.max(np.abs(result.iterates - truth), axis=1)


def test_refinement_recovers_every_pose_to_machine_precision(robot, samples):
    poses, configs, lengths = samples
    result = robot.forward(lengths, configs, perturb(poses, np.random.default_rng(12)))
    assert result.counts()["converged"] == len(poses)
    assert np.max(np.abs(result.poses - poses)) < POSE_TOL
    assert np.max(result.residual) < 1e-12


def test_converged_is_never_given_to_a_wrong_pose(robot, samples):
    """From random starts the baseline lands on wrong minima too; those are never marked converged."""
    poses, configs, lengths = samples
    for seed in range(3):
        baseline = robot.forward_random_start(lengths, configs, seed=seed)
        ok = baseline.converged
        assert np.all(pose_error(baseline, poses)[ok] < POSE_TOL)
        assert np.all(np.isnan(baseline.poses[~ok]))
        rate = ok.mean()
        print(f"random-start Gauss-Newton, seed {seed}: {rate:.3f} converged, {baseline.counts()}")
        assert 0.5 < rate < 1.0, "the baseline should neither be broken nor (implausibly) perfect"
    far = refine(robot, lengths, configs, perturb(poses, np.random.default_rng(13), metres=0.3, degrees=60.0))
    assert np.all(pose_error(far, poses)[far.converged] < POSE_TOL)
    assert np.all(np.isnan(far.poses[~far.converged]))


def test_one_sample_path_matches_the_batch(robot, samples):
    poses, configs, lengths = (a[:400] for a in samples)
    initial = perturb(poses, np.random.default_rng(14), metres=0.1, degrees=20.0)
    batch = robot.forward(lengths, configs, initial)
    for i in range(len(poses)):
        one = robot.forward(lengths[i : i + 1], configs[i], initial[i : i + 1])
        assert one.verdict[0] == batch.verdict[i]
        assert one.iterations[0] == batch.iterations[i]
        assert np.allclose(one.iterates[0], batch.iterates[i], rtol=0, atol=1e-12)


def test_noisy_lengths_converge_to_the_least_squares_pose(robot, samples):
    """With inconsistent (noisy) lengths the refinement stops at the least-squares pose within
    the pose bounds, the one scipy finds with tight tolerances (MINPACK inside the bounds, the
    bounded solver on them); the residual decides the verdict."""
    poses, configs, lengths = (a[:300] for a in samples)
    noisy = lengths + np.random.default_rng(15).normal(0.0, 1e-4, lengths.shape)
    result = robot.forward(noisy, configs, poses, residual_tol=1e-3)
    assert result.counts()["converged"] == len(poses)
    lo, hi = robot.pose_bounds(configs)
    for pose, measured, config, found, low, high in zip(poses, noisy, configs, result.poses, lo, hi):
        residual = lambda k: robot.inverse(k[None], config)[0] - measured
        jacobian = lambda k: robot.jacobian(k[None], config)[0]
        inside = np.all((found > low) & (found < high))
        fit = (
            least_squares(residual, pose, jac=jacobian, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
            if inside
            else least_squares(
                residual,
                np.clip(pose, low, high),
                bounds=(low, high),
                jac=jacobian,
                method="trf",
                xtol=1e-15,
                ftol=1e-15,
                gtol=1e-15,
            )
        )
        # Rounding of the cost (eps times its value) hides steps below sqrt(eps cost / lambda_min),
        # how well the minimiser is defined in floating point at this pose; and stopping at a
        # 1e-12 step under linear convergence (rate up to 0.99) leaves up to 100 times that.
        j = jacobian(found)
        resolvable = np.sqrt(np.finfo(float).eps * residual(found) @ residual(found) / np.linalg.eigvalsh(j.T @ j)[0])
        assert np.max(np.abs(found - fit.x)) < 100 * resolvable + 100 * STEP_TOL
    strict = robot.forward(noisy, configs, poses, residual_tol=5e-5)
    assert np.array_equal(strict.converged, strict.residual <= 5e-5)
    # Noise makes wrong poses fit too: what a stricter tolerance still accepts stays near the guess.
    assert np.all(np.abs(strict.poses[strict.converged] - poses[strict.converged]) <= [0.04, 0.04, np.radians(10)])
    assert np.all(np.isnan(strict.poses[~strict.converged]))


def test_bad_lengths_get_an_invalid_input_verdict_not_a_pose(robot, samples):
    poses, configs, lengths = (a[:6].copy() for a in samples)
    lengths[0, 1] = np.nan
    lengths[1, 2] = np.inf
    lengths[2, 0] = -0.3
    lengths[3, 3] = 10.0  # beyond the 3 m cable-length limit
    configs[4, 4] = np.radians(85.0)  # alpha beyond its 80 deg limit
    configs[5, 0] = np.nan
    for result in (robot.forward(lengths, configs, poses), robot.forward_random_start(lengths, configs)):
        assert np.all(result.verdict == Verdict.INVALID_INPUT)
        assert np.all(np.isnan(result.poses))
    for i in range(6):
        one = robot.forward(lengths[i : i + 1], configs[i], poses[i : i + 1])
        assert one.verdict[0] == Verdict.INVALID_INPUT and np.isnan(one.poses).all()


def test_lengths_no_pose_can_produce_are_not_converged(robot, samples):
    poses, configs, lengths = (a[:200].copy() for a in samples)
    lengths[:, 0] += 0.05  # one cable 5 cm longer than the pose that fits the other three
    result = robot.forward(lengths, configs, poses)
    assert not np.any(result.converged)
    assert np.all(np.isnan(result.poses))
    assert set(np.unique(result.verdict)) <= {Verdict.NOT_CONVERGED, Verdict.LEFT_WORKSPACE}
    assert np.all(result.residual > 1e-9)


def test_a_pose_beyond_the_bounds_is_reported_as_left_workspace(robot, samples):
    poses, configs, _ = (a[:50].copy() for a in samples)
    beyond = poses.copy()
    beyond[:, 2] = np.radians(91.0)  # phi just outside the configured [-90, 90] deg
    result = robot.forward(robot.inverse(beyond, configs), configs, beyond)
    assert np.all(result.verdict == Verdict.LEFT_WORKSPACE)
    assert np.all(np.isnan(result.poses))
    assert np.allclose(result.iterates[:, 2], np.radians(90.0), rtol=0, atol=1e-15)
    far = beyond.copy()
    far[:, 2] = np.radians(150.0)
    elsewhere = robot.forward(robot.inverse(far, configs), configs, poses)
    assert set(np.unique(elsewhere.verdict)) <= {Verdict.NOT_CONVERGED, Verdict.LEFT_WORKSPACE}


def square_robot(tmp_path) -> Robot:
    """Vertical stay cables at x = -1 and x = 1 with a square platform: at the centre pose every
    cable line passes through the platform's centre, so no cable can make a moment."""
    data = yaml.safe_load(PAPER_YAML.read_text())
    data["stay_cables"] = {"beta": {"base_m": [-1.0, 0.0], "anchors": [1, 4]}, "alpha": {"base_m": [1.0, 0.0], "anchors": [2, 3]}}
    data["attachments_m"] = [[-0.2, -0.2], [0.2, -0.2], [0.2, 0.2], [-0.2, 0.2]]
    data["configuration_limits"]["alpha_deg"] = [10.0, 90.0]
    data["configuration_limits"]["beta_deg"] = [10.0, 90.0]
    path = tmp_path / "square.yaml"
    path.write_text(yaml.safe_dump(data))
    return Robot.from_yaml(path)


def test_a_singular_pose_is_reported_as_singular(tmp_path):
    robot = square_robot(tmp_path)
    config = np.array([0.0, 0.0, 2.0, 2.0, np.pi / 2, np.pi / 2])
    centre = np.array([[0.0, 1.0, 0.0]])
    assert np.isnan(robot.tension_factor(centre, config)[0])
    lengths = robot.inverse(centre, config)
    for initial in (centre + [[0.001, -0.002, 0.01]], centre):
        result = robot.forward(np.repeat(lengths, 2, axis=0), config, np.repeat(initial, 2, axis=0))
        assert np.all(result.verdict == Verdict.SINGULAR)
        one = robot.forward(lengths, config, initial)
        assert one.verdict[0] == Verdict.SINGULAR and np.isnan(one.poses).all()


def test_wrong_shapes_raise_clear_errors(robot, samples):
    poses, configs, lengths = (a[:3] for a in samples)
    with pytest.raises(ValueError, match=r"lengths \(l1..l4\): expected an array of shape \(N, 4\), got shape \(3, 3\)"):
        robot.forward(lengths[:, :3], configs, poses)
    with pytest.raises(ValueError, match="initial: expected 3 rows"):
        robot.forward(lengths, configs, poses[:2])
    with pytest.raises(ValueError, match="configurations: expected 3 rows"):
        robot.forward_random_start(lengths, configs[:2])


def test_encoder_noise_just_outside_a_limit_is_accepted(robot):
    """An anchor parked at u = 0 reads slightly negative under noise; that is a measurement, not
    a broken sensor, so it is solved (up to INPUT_MARGIN beyond the limits, refused after)."""
    from kinematics.robot import INPUT_MARGIN_M

    pose = np.array([[0.0, 0.3, np.radians(20.0)]])
    for u1, verdict in (
        (-1e-5, Verdict.CONVERGED),
        (-INPUT_MARGIN_M * 0.99, Verdict.CONVERGED),
        (-INPUT_MARGIN_M * 1.01, Verdict.INVALID_INPUT),
    ):
        noisy = robot.nominal_configuration()
        noisy[0] = u1
        lengths = robot.inverse(pose, noisy)
        for result in (
            robot.forward(lengths, noisy, pose),
            robot.forward(np.repeat(lengths, 2, 0), noisy, np.repeat(pose, 2, 0)),
        ):
            assert np.all(result.verdict == verdict), (u1, result.verdict)
