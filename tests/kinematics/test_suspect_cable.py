"""Per-cable attribution (`suspect_cable`) on a smooth simulated walk whose one encoder slips.

The walk is exact inverse kinematics of the published robot at its nominal configuration, 100 Hz,
with noise drawn from the robot file's noise model (its encoders' quantisation, 2.9 um); from
sample SLIP on, one winch encoder reads 3 mm or 20 mm long.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinematics.cascade import CascadeEstimator
from kinematics.fk import Verdict
from kinematics.noise import NoiseModel
from kinematics.robot import Robot
from kinematics.suspect import PRIOR_MAX_AGE_S, Prior, chi2_3_quantile, suspect_cable

RATE_HZ = 100.0
SAMPLES = 60
SLIP = 50  # the first slipped sample: the last ten read long
CENTRE = np.array([-0.32, 0.53, math.radians(49.0)])  # on the published trajectory, inside the wrench-closure workspace
ALONG = np.array([-1.0, 0.8693]) / math.hypot(1.0, 0.8693)  # the published trajectory's direction


def walk(robot: Robot, samples: int = SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """Times (s) and poses of a smooth walk around CENTRE: +-4 cm along the published trajectory,
    +-1 cm across it, +-3 deg; at most 6.1 cm/s and 3.8 deg/s, within the platform motion the
    attribution allows for (PLATFORM_MOTION)."""
    t = np.arange(samples) / RATE_HZ
    along, across = 0.04 * np.sin(2 * np.pi * t / 4.0), 0.01 * np.sin(2 * np.pi * t / 3.0)
    xy = along[:, None] * ALONG + across[:, None] * [ALONG[1], -ALONG[0]]
    poses = CENTRE + np.column_stack([xy, np.radians(3.0) * np.sin(2 * np.pi * t / 5.0)])
    assert robot.in_workspace(poses, robot.nominal_configuration(), min_tension_factor=0.05, min_cable_m=0.05).all()
    return t, poses


def readings(robot: Robot, poses: np.ndarray, noise: NoiseModel, seed: int, cable: int = 0, slip_m: float = 0.0) -> np.ndarray:
    """q (N, 10): exact lengths and configuration plus noise drawn from `noise`; from SLIP on,
    winch encoder `cable` (1-4) reads `slip_m` long."""
    rng = np.random.default_rng(seed)
    n = len(poses)
    config = robot.nominal_configuration()
    q = np.column_stack([robot.inverse(poses, config), np.tile(config, (n, 1))])
    q[:, :4] += rng.normal(0.0, noise.length_m, (n, 4))
    q[:, 4:8] += rng.normal(0.0, noise.anchor_m, (n, 4))
    q[:, 8:] += rng.normal(0.0, noise.inclination_rad, (n, 2))
    if cable:
        q[SLIP:, cable - 1] += slip_m
    return q


@pytest.fixture(scope="module")
def slipped(robot, network) -> dict[tuple[int, float], np.ndarray]:
    """For each slipping cable and offset (3 mm, 20 mm): the walk's stream result."""
    estimator = CascadeEstimator(robot, network)
    t, poses = walk(robot)
    return {
        (cable, slip): estimator.stream(readings(robot, poses, robot.noise, cable, cable, slip), times_s=t)
        for cable in (1, 2, 3, 4)
        for slip in (3e-3, 20e-3)
    }


def test_a_slipped_encoder_fails_the_test_and_keeps_its_pose_withheld(slipped):
    """3 mm is a thousand standard deviations of the 2.9 um noise: every slipped sample fails,
    every sample before converges, and a named suspect is a diagnosis, not a rescue."""
    for key, result in slipped.items():
        assert np.all(result.verdict[:SLIP] == Verdict.CONVERGED) and np.all(result.suspect_cable[:SLIP] == 0), key
        assert np.all(result.verdict[SLIP:] == Verdict.NOT_CONVERGED), key
        assert np.all(np.isnan(result.poses[SLIP:])) and np.all(np.isnan(result.covariance[SLIP:])), key


def test_a_20mm_slip_is_named_at_its_onset_and_no_other_cable_ever_is(slipped):
    """With the prior 10 ms old its grown standard deviation is 5 mm and 0.5 deg (PLATFORM_MOTION):
    a 20 mm slip moves every three-cable pose that keeps the slipped cable far past that, so the
    onset names the slipped cable (measured: 268 of 268 onsets along the walk). From 20 ms on the
    prior has grown too far to tell (0 of 264) and nobody is named, never a wrong cable."""
    for cable in (1, 2, 3, 4):
        suspects = slipped[cable, 20e-3].suspect_cable
        assert suspects[SLIP] == cable
        assert np.all(suspects[SLIP + 1 :] == 0), cable


def test_a_3mm_slip_cannot_be_told_and_names_no_one(slipped):
    """3 mm moves the wrong three-cable poses by a few mm, inside the 5 mm the platform may have
    moved in 10 ms: every four of them fit the prior, so nobody is named (measured: 0 of 268)."""
    for cable in (1, 2, 3, 4):
        assert np.all(slipped[cable, 3e-3].suspect_cable == 0), cable


def test_no_fault_gets_no_suspect_even_where_noise_fails_the_test(robot, network):
    """At a false-alarm rate of 1%, about 1% of fault-free samples fail the test; each is judged
    against its prior and none is named: all four three-cable poses agree with it."""
    noise = robot.noise.with_changes(false_alarm=0.01)
    estimator = CascadeEstimator(robot, network, noise=noise)
    t, poses = walk(robot, 1000)
    result = estimator.stream(readings(robot, poses, noise, 7), times_s=t)
    assert np.sum(result.verdict == Verdict.NOT_CONVERGED) >= 3
    assert np.all(result.suspect_cable == 0)


def test_the_batch_path_names_the_same_cables_as_the_stream(robot, network, slipped):
    estimator = CascadeEstimator(robot, network)
    t, poses = walk(robot)
    q = readings(robot, poses, robot.noise, 2, 2, 20e-3)
    batch = estimator.estimate(q, times_s=t)
    np.testing.assert_array_equal(batch.verdict, slipped[2, 20e-3].verdict)
    np.testing.assert_array_equal(batch.suspect_cable, slipped[2, 20e-3].suspect_cable)
    assert np.all(estimator.estimate(q).suspect_cable == 0), "without times there is no prior"


def test_leaving_out_the_slipped_cable_fits_the_prior_and_an_old_prior_names_no_one(robot):
    config = robot.nominal_configuration()
    lengths = robot.inverse(CENTRE[None], config)[0]
    prior = Prior(CENTRE + [1e-4, -1e-4, math.radians(0.01)], np.eye(3) * 1e-12, 0.01)
    assert suspect_cable(robot, robot.noise, lengths, config, prior) is None  # no fault: every three-cable pose fits
    for cable in (1, 2, 3, 4):
        slipped = lengths.copy()
        slipped[cable - 1] += 0.02
        assert suspect_cable(robot, robot.noise, slipped, config, prior) == cable
        old = Prior(prior.pose, prior.covariance, PRIOR_MAX_AGE_S + 0.01)
        assert suspect_cable(robot, robot.noise, slipped, config, old, motion=(1e-6, 1e-6)) is None
    assert 21.10 < chi2_3_quantile(1e-4) < 21.11  # scipy.stats.chi2.ppf(1 - 1e-4, 3) = 21.1075
