"""The cascaded estimator with a real trained network: exact poses on exact lengths, the
least-squares pose on noisy ones, streaming with warm starts, and no pose without convergence."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from scipy.optimize import least_squares

from kinematics import Robot, Verdict, cascade
from kinematics.cascade import CHUNK, NETWORK, WARM, CascadeEstimator
from kinematics.network import BLOCK_ROWS, PoseNetwork
from kinematics.paper import published_trajectory
from testkit.quick_model import nominal_samples
from tests.conftest import PAPER_YAML
from tests.kinematics.test_suspect_cable import readings, walk

POSE_TOL = 1e-9  # metres and radians (1e-6 mm): exact lengths and a converged refinement


def as_q(robot: Robot, poses: np.ndarray, lengths: np.ndarray | None = None) -> np.ndarray:
    config = robot.nominal_configuration()
    lengths = robot.inverse(poses, config) if lengths is None else lengths
    return np.column_stack([lengths, np.broadcast_to(config, (len(poses), 6))])


def smooth_path(n: int = 400) -> np.ndarray:
    """A closed figure-eight inside the nominal workspace, at most 3 mm and 0.2 deg per step."""
    t = np.linspace(0.0, 2.0 * np.pi, n)
    return np.column_stack([-0.49 + 0.03 * np.sin(t), 0.43 + 0.03 * np.sin(2 * t), 1.0 + 0.09 * np.sin(t)])


def test_every_validation_pose_is_recovered_exactly(estimator, robot):
    q, poses = nominal_samples(robot, 5000, seed=31)
    result = estimator.estimate(q)
    assert result.counts()["converged"] == len(q)
    assert np.max(np.abs(result.poses - poses)) < POSE_TOL
    assert np.array_equal(result.guesses, estimator.network.predict(q))
    assert np.all(result.start == NETWORK)
    for first in range(0, len(q), CHUNK):  # a chunk's time shared out over its samples
        chunk = result.seconds[first : first + CHUNK]
        assert np.all(chunk == chunk[0]) and 0 < chunk[0] < 1e-2
    guess_error = np.abs(result.guesses - poses)
    print(
        f"network alone: mean |error| {guess_error[:, :2].mean() * 1e3:.2f} mm, {np.degrees(guess_error[:, 2].mean()):.2f} deg;"
        f" cascade: {result.iterations.mean():.2f} iterations a sample"
    )


def test_a_float32_network_gives_the_same_exact_poses(artifact, estimator, robot):
    q, poses = nominal_samples(robot, 2000, seed=37)
    fast = CascadeEstimator(robot, PoseNetwork(artifact, dtype=np.float32))
    result = fast.estimate(q)
    assert np.all(result.converged) and np.max(np.abs(result.poses - poses)) < POSE_TOL
    assert np.max(np.abs(result.poses - estimator.estimate(q).poses)) < 1e-12
    one = fast.estimate_one(q[0])
    assert one.converged and np.max(np.abs(one.pose - poses[0])) < POSE_TOL


def test_the_published_trajectory_is_recovered_exactly(estimator, robot):
    poses = published_trajectory()
    q = as_q(robot, poses)
    for result in (estimator.estimate(q), estimator.stream(q), estimator.stream(q, warm_start=False)):
        assert np.all(result.converged)
        assert np.max(np.abs(result.poses - poses)) < POSE_TOL
    for row, pose in zip(q, poses):
        one = estimator.estimate_one(row)
        assert one.converged and np.max(np.abs(one.pose - pose)) < POSE_TOL


def test_the_one_sample_path_agrees_with_the_batch(estimator, robot):
    q, _ = nominal_samples(robot, 300, seed=32)
    batch = estimator.estimate(q)
    for i, row in enumerate(q):
        one = estimator.estimate_one(row)
        assert one.verdict == batch.verdict[i] and one.start == NETWORK
        assert np.max(np.abs(one.pose - batch.poses[i])) < 1e-12
        assert np.max(np.abs(one.guess - batch.guesses[i])) < 1e-14
        assert one.residual < 1e-12 and one.iterations > 0 and 0 < one.seconds < 0.1


def test_noisy_lengths_give_their_exact_least_squares_pose(robot, network):
    """0.1 mm encoder noise: the cascade, told the noise level, must land on the minimiser that
    scipy finds from the true pose with tight tolerances (MINPACK; the bounded solver where the
    minimiser sits on the pose bounds), on every sample. Cables of at least 5 cm: a platform
    millimetres from an anchor has other minima that fit noisy lengths better than the true one."""
    q, poses = nominal_samples(robot, 1000, seed=33, min_cable_m=0.05)
    noisy = q.copy()
    noisy[:, :4] += np.random.default_rng(34).normal(0.0, 1e-4, (len(q), 4))
    estimator = CascadeEstimator(robot, network, residual_tol=5e-4)
    result = estimator.estimate(noisy)
    assert result.counts()["converged"] == len(q)
    config = robot.nominal_configuration()
    low, high = (b[0] for b in robot.pose_bounds(config))
    worst = 0.0
    for pose, measured, found in zip(poses, noisy[:, :4], result.poses):
        residual = lambda k: robot.inverse(k[None], config)[0] - measured
        jacobian = lambda k: robot.jacobian(k[None], config)[0]
        tight = {"jac": jacobian, "xtol": 1e-15, "ftol": 1e-15, "gtol": 1e-15}
        inside = np.all((found > low) & (found < high))
        fit = (
            least_squares(residual, pose, method="lm", **tight)
            if inside
            else least_squares(residual, np.clip(pose, low, high), bounds=(low, high), method="trf", **tight)
        )
        worst = max(worst, float(np.max(np.abs(found - fit.x))))
    assert worst < 1e-6
    print(f"noisy lengths: largest difference from scipy's least-squares pose {worst:.1e}")
    assert np.max(result.residual) > 1e-6, "the noise must be visible in the residual"


def test_streaming_with_warm_starts_gives_the_batch_poses(estimator, robot):
    poses = smooth_path()
    q = as_q(robot, poses)
    batch, warm, cold = estimator.estimate(q), estimator.stream(q), estimator.stream(q, warm_start=False)
    for result in (batch, warm, cold):
        assert np.all(result.converged)
        assert np.max(np.abs(result.poses - poses)) < POSE_TOL
    assert np.max(np.abs(warm.poses - batch.poses)) < 1e-12
    assert warm.start[0] == NETWORK and np.all(warm.start[1:] == WARM)
    assert np.all(np.isnan(warm.guesses[1:])), "a warm-started sample does not need the network"
    assert np.all(cold.start == NETWORK) and np.allclose(cold.guesses, batch.guesses, rtol=0, atol=1e-14)
    assert np.all(warm.seconds > 0)


def test_streaming_falls_back_to_the_network_after_a_jump_or_a_failure(estimator, robot):
    poses = smooth_path(60)
    poses[30:] += [0.0, 0.0, 0.35]  # the platform turns 20 deg between samples 29 and 30
    assert np.all(robot.in_workspace(poses, robot.nominal_configuration()))
    q = as_q(robot, poses)
    q[45, 0] = np.nan  # a lost encoder reading
    result = estimator.stream(q)
    assert result.start[30] == NETWORK and result.converged[30]
    assert result.verdict[45] == Verdict.INVALID_INPUT and np.isnan(result.poses[45]).all()
    assert result.start[46] == NETWORK, "no warm start from a sample that did not converge"
    assert np.flatnonzero(result.start == NETWORK).tolist() == [0, 30, 45, 46]
    ok = np.arange(60) != 45
    assert np.all(result.converged[ok]) and np.max(np.abs(result.poses[ok] - poses[ok])) < POSE_TOL


def test_invalid_input_gets_its_verdict_and_no_pose(estimator, robot):
    q, _ = nominal_samples(robot, 6, seed=35)
    q[0, 1] = np.nan
    q[1, 2] = 3.5  # beyond the 3 m cable limit
    q[2, 0] = -0.2
    q[3, 4] = -0.5  # u1 below its limit
    q[4, 8] = np.radians(85.0)  # alpha beyond its 80 deg limit
    q[5, 3] = np.inf
    for result in (estimator.estimate(q), estimator.stream(q)):
        assert np.all(result.verdict == Verdict.INVALID_INPUT) and np.all(np.isnan(result.poses))
    for row in q:
        one = estimator.estimate_one(row)
        assert one.verdict == Verdict.INVALID_INPUT and np.isnan(one.pose).all() and not one.converged


def test_lengths_no_pose_can_produce_get_no_pose(estimator, robot):
    q, _ = nominal_samples(robot, 100, seed=36)
    q[:, 0] += 0.05  # one cable 5 cm longer than the pose the other three fit
    for result in (estimator.estimate(q), estimator.stream(q)):
        assert not np.any(result.converged) and np.all(np.isnan(result.poses))
        assert np.all(np.isfinite(result.guesses[result.start == NETWORK]))
    one = estimator.estimate_one(q[0])
    assert not one.converged and np.isnan(one.pose).all() and one.residual > 1e-9


def test_a_network_for_another_robot_is_refused(network, tmp_path):
    config = yaml.safe_load(PAPER_YAML.read_text())
    config["name"] = "recalibrated"
    config["attachments_m"][0] = [-0.096, -0.095]
    path = tmp_path / "recalibrated.yaml"
    path.write_text(yaml.safe_dump(config))
    other = Robot.from_yaml(path)
    with pytest.raises(ValueError) as caught:
        CascadeEstimator(other, network)
    message = str(caught.value)
    assert network.robot_hash in message and other.content_hash in message
    assert "'recalibrated'" in message and "'paper-table3'" in message


def test_shapes_are_checked(estimator):
    with pytest.raises(ValueError, match=r"expected an array of shape \(N, 10\)"):
        estimator.estimate(np.zeros(10))
    with pytest.raises(ValueError, match=r"expected an array of shape \(N, 10\)"):
        estimator.stream(np.zeros((3, 9)))
    with pytest.raises(ValueError, match=r"expected shape \(10,\)"):
        estimator.estimate_one(np.zeros((1, 10)))
    empty = estimator.estimate(np.zeros((0, 10)))
    assert empty.poses.shape == (0, 3) and empty.verdict.shape == (0,)


class FarGuesses:
    """Stands in for the network: each true pose plus a large offset, as the network's worst
    guesses on the envelope recipe are (centimetres and tens of degrees off)."""

    def __init__(self, robot: Robot, q: np.ndarray, guesses: np.ndarray) -> None:
        self.robot_hash, self.version, self.card = robot.content_hash, "far", {}
        self.envelope = None  # no training range: every sample is judged on its solve alone
        self.by_row = {row.tobytes(): guess for row, guess in zip(q, guesses)}

    def predict(self, q: np.ndarray) -> np.ndarray:
        rows = np.atleast_2d(q)
        guesses = np.array([self.by_row[row.tobytes()] for row in rows])
        return guesses if q.ndim == 2 else guesses[0]

    predict_one = predict


def test_a_guess_far_off_is_recovered_by_the_wide_search(robot):
    from kinematics.fk import refine
    from tests.conftest import random_samples

    poses, configs = random_samples(robot, 300, seed=41)
    q = np.column_stack([robot.inverse(poses, configs), configs])
    far = poses + np.random.default_rng(42).choice([-1.0, 1.0], (len(poses), 3)) * [0.04, 0.04, np.radians(20.0)]
    near_only = refine(robot, q[:, :4], q[:, 4:], far)
    assert not np.all(near_only.converged), "the offsets must defeat the near retries for this test to mean anything"
    estimator = CascadeEstimator(robot, FarGuesses(robot, q, far))
    result = estimator.estimate(q)
    assert np.all(result.converged) and np.max(np.abs(result.poses - poses)) < POSE_TOL
    for k in range(0, len(q), 30):
        one = estimator.estimate_one(q[k])
        assert one.converged and np.max(np.abs(one.pose - poses[k])) < POSE_TOL


def test_a_batch_refined_a_chunk_at_a_time_is_the_batch_refined_at_once(artifact, robot, monkeypatch):
    """Chunks of the network's block size give every sample's guess (the float32 network's, which depends on the block
    it is computed in), verdict, stage and suspect cable bit for bit, a slip at a chunk's edge judged against the last
    pose accepted in the chunk before. The vectorised solves' rounding depends on a sample's place in its batch on this
    machine (one of 1,324 samples here took 78 steps in one and 76 in the other), so poses agree within 1e-3 of their
    standard deviation, far inside it, and T and residuals to 1e-6 of themselves, as in tests/replay/test_replay_windows.py."""
    estimator = CascadeEstimator(robot, PoseNetwork(artifact))
    t, poses = walk(robot, 2 * BLOCK_ROWS + 300)
    q = readings(robot, poses, robot.noise, 11)
    slipped = slice(BLOCK_ROWS, BLOCK_ROWS + 3)  # the second chunk opens with a 20 mm slip of cable 3
    q[slipped, 2] += 20e-3
    results = {}
    for chunk in (BLOCK_ROWS, 10 * len(q)):
        monkeypatch.setattr(cascade, "CHUNK", chunk)
        results[chunk] = estimator.estimate(q, times_s=t)
    chunked, whole = results.values()
    for name in ("guesses", "verdict", "stage", "start", "suspect_cable"):
        np.testing.assert_array_equal(getattr(chunked, name), getattr(whole, name), err_msg=name)
    std = np.sqrt(np.diagonal(whole.covariance, axis1=1, axis2=2))
    assert np.array_equal(np.isnan(chunked.poses), np.isnan(whole.poses))
    assert np.nanmax(np.abs(chunked.poses - whole.poses) / std) <= 1e-3
    np.testing.assert_allclose(chunked.statistic, whole.statistic, rtol=1e-6)
    np.testing.assert_allclose(chunked.residual, whole.residual, rtol=1e-6, atol=1e-12)
    assert np.all(whole.verdict[slipped] != Verdict.CONVERGED) and whole.suspect_cable[BLOCK_ROWS] == 3
    assert np.any(whole.stage != 0), "some samples went past their first solve"
