"""The refinement policy over a workspace far wider than the training recipes: exact poses from
poor starts or none, a noise model whose covariance and test statistic match a Monte Carlo, one
verdict on every path, honest verdicts under noise, no pose from bad input or a cut-short solve."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares

from cablesquad.errors import UserError
from kinematics import ConfigError, Robot, Verdict
from kinematics.cascade import CascadeEstimator
from kinematics.lm_scalar import Geometry
from kinematics.noise import NoiseModel, assess, assess_one
from kinematics.policy import DISTINCT_D2, FIRST, GLOBAL, SAME_BASIN, RefinementPolicy, _first_of_basins, global_starts
from kinematics.workspace import random_poses
from tests.conftest import PAPER_YAML

# IK lengths are exact to rounding (~1e-16 m); told 1 nm, the test refuses any other minimum that
# does not fit to the nanometre, while the true pose's T stays ~1e-14. Under the robot file's
# quantisation model (2.9 um) a second minimum that fits to 3 um makes a sample AMBIGUOUS, honestly:
# 2 of 1000 wide samples of another seed; none of this file's 1000.
EXACT = NoiseModel(1e-9, 1e-9, 1e-9)
POSE_TOL = 1e-9  # m and rad: a converged solve on exact lengths (measured worst 1.6e-12)


def wide_samples(robot: Robot, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Poses uniform in the wrench-closure workspace of configurations no recipe trains on: each
    u_i within 0.6 m of the nominal (clipped to its limits), alpha 20..50 deg, beta 30..60 deg."""
    rng = np.random.default_rng(seed)
    nominal = robot.nominal_configuration()
    u = np.clip(nominal[:4] + rng.uniform(-0.6, 0.6, (n, 4)), *robot.u_limits)
    configs = np.column_stack([u, np.radians(rng.uniform(20.0, 50.0, n)), np.radians(rng.uniform(30.0, 60.0, n))])
    return random_poses(robot, configs, seed=rng), configs


def noisy_q(robot: Robot, n: int, seed: int, sigma_m: float) -> tuple[np.ndarray, np.ndarray]:
    """q (n, 10) of wide samples with normal length noise of `sigma_m`, and the true poses."""
    poses, configs = wide_samples(robot, n, seed)
    lengths = robot.inverse(poses, configs) + np.random.default_rng(seed + 1).normal(0.0, sigma_m, (n, 4))
    return np.column_stack([lengths, configs]), poses


def mahalanobis2(delta: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """d^2 = delta^T C^-1 delta per row of delta (N, 3) and covariance (N, 3, 3)."""
    return np.einsum("ni,ni->n", delta, np.linalg.solve(covariance, delta[..., None])[..., 0])


def least_squares_pose(robot: Robot, lengths: np.ndarray, config: np.ndarray, start: np.ndarray) -> np.ndarray:
    """scipy's least-squares pose from `start` with tight tolerances (MINPACK; the bounded solver
    where the minimiser lies beyond the pose bounds), independent of the policy's solver."""
    low, high = (b[0] for b in robot.pose_bounds(config))
    tight = {"jac": lambda k: robot.jacobian(k[None], config)[0], "xtol": 1e-15, "ftol": 1e-15, "gtol": 1e-15}
    fit = least_squares(lambda k: robot.inverse(k[None], config)[0] - lengths, start, method="lm", **tight).x
    if np.all((fit > low) & (fit < high)):
        return fit
    return least_squares(
        lambda k: robot.inverse(k[None], config)[0] - lengths,
        np.clip(start, low, high),
        bounds=(low, high),
        method="trf",
        **tight,
    ).x


class FixedGuesses:
    """Stands in for the network: the guess given for each row of q (NaN for unknown rows)."""

    def __init__(self, robot: Robot, q: np.ndarray, guesses: np.ndarray) -> None:
        self.robot_hash, self.version, self.card = robot.content_hash, "fixed", {}
        self.envelope = None  # no training range: every sample is judged on its solve alone
        self.by_row = {row.tobytes(): guess for row, guess in zip(q, guesses)}

    def predict(self, q: np.ndarray) -> np.ndarray:
        rows = np.atleast_2d(q)
        guesses = np.array([self.by_row.get(row.tobytes(), np.full(3, np.nan)) for row in rows])
        return guesses if q.ndim == 2 else guesses[0]

    predict_one = predict


def test_exact_lengths_anywhere_in_the_wide_envelope_give_the_exact_pose_from_poor_starts(robot):
    poses, configs = wide_samples(robot, 1000, seed=51)
    lengths = robot.inverse(poses, configs)
    lo, hi = robot.pose_bounds(configs)
    signs = np.random.default_rng(52).choice([-1.0, 1.0], poses.shape)
    starts = {
        "centre of the pose box": (lo + hi) / 2.0,
        "truth + 10 cm / 30 deg": poses + signs * [0.1, 0.1, math.radians(30.0)],
        "no guess at all": np.full(poses.shape, np.nan),
    }
    policy = RefinementPolicy(robot, EXACT)
    for name, start in starts.items():
        found = policy.solve_batch(lengths, configs, start)
        assert np.all(found.verdict == Verdict.CONVERGED), f"{name}: {np.bincount(found.verdict, minlength=6)}"
        assert np.max(np.abs(found.poses - poses)) < POSE_TOL, name
        stages = np.bincount(found.stage, minlength=4)
        print(f"{name}: stages first/near/wide/global {stages.tolist()}, worst error {np.max(np.abs(found.poses - poses)):.1e}")
        if name == "centre of the pose box":
            assert stages[GLOBAL] >= 10, "the retries and the global search must do some of the work"
        if name == "no guess at all":
            assert np.all(found.stage == GLOBAL)
    quantised = RefinementPolicy(robot, robot.noise).solve_batch(lengths, configs, starts["centre of the pose box"])
    converged = quantised.verdict == Verdict.CONVERGED
    assert np.all(converged | (quantised.verdict == Verdict.AMBIGUOUS)) and np.mean(converged) >= 0.995
    assert np.max(np.abs(quantised.poses[converged] - poses[converged])) < POSE_TOL


def test_a_sample_with_no_guess_gets_the_global_search_on_the_one_sample_path_too(robot):
    """`solve_batch` sends a non-finite guess straight to the global search; `solve_one` must do
    the same (a network whose float32 output overflowed), not call the sample INVALID_INPUT."""
    poses, configs = wide_samples(robot, 20, seed=53)
    lengths = robot.inverse(poses, configs)
    policy = RefinementPolicy(robot, EXACT)
    batch = policy.solve_batch(lengths, configs, np.full(poses.shape, np.nan))
    assert np.all(batch.verdict == Verdict.CONVERGED)
    for k in range(len(poses)):
        one = policy.solve_one(lengths[k], configs[k], np.full(3, np.nan))
        assert one.verdict == Verdict.CONVERGED, f"row {k}: {one.verdict!r}, the batch says CONVERGED"
        assert np.max(np.abs(one.pose - poses[k])) < POSE_TOL


def test_the_noise_model_matches_a_monte_carlo_of_length_anchor_and_inclination_noise(robot):
    """2000 draws at one pose: lengths from IK at a perturbed true configuration plus length noise,
    solved at the measured (nominal) one. Each source alone moves the pose by a comparable amount."""
    noise = NoiseModel(1e-4, 2e-4, math.radians(0.02))
    n = 2000
    rng = np.random.default_rng(61)
    measured = robot.nominal_configuration()
    pose = np.array([-0.49, 0.43, 1.0])  # tension factor 0.96, shortest cable 6 cm
    true = measured + np.column_stack([rng.normal(0.0, noise.anchor_m, (n, 4)), rng.normal(0.0, noise.inclination_rad, (n, 2))])
    lengths = robot.inverse(np.broadcast_to(pose, (n, 3)), true) + rng.normal(0.0, noise.length_m, (n, 4))
    configs, starts = np.broadcast_to(measured, (n, 6)).copy(), np.broadcast_to(pose, (n, 3)).copy()
    found = RefinementPolicy(robot, noise).solve_batch(lengths, configs, starts)
    ok = found.verdict == Verdict.CONVERGED
    empirical, reported = np.cov(found.poses[ok].T), found.covariance[ok].mean(axis=0)
    ratio = np.sqrt(np.diag(empirical) / np.diag(reported))
    # A sample std over N normal draws has relative std 1/sqrt(2(N-1)) = 1.6%: 10% is 6 of those,
    # room for the first-order covariance's own error at 0.1 mm noise (measured ratios 0.98..1.03).
    assert np.all(np.abs(ratio - 1.0) < 0.10), ratio
    # A sample correlation has std (1 - rho^2)/sqrt(N) <= 0.022: 0.1 is 4.5 of those.
    scale = np.sqrt(np.outer(np.diag(empirical), np.diag(empirical)))
    assert np.max(np.abs(empirical / scale - reported / np.sqrt(np.outer(np.diag(reported), np.diag(reported))))) < 0.1
    # T ~ chi-square(1): mean 1, variance 2, so the mean of N has std sqrt(2/N) = 0.032; 4 of those.
    statistic = found.statistic
    assert abs(statistic.mean() - 1.0) < 4.0 * math.sqrt(2.0 / n), statistic.mean()
    # At the default false-alarm rate 1e-4 the refusals are Poisson(0.2): 4 or more has p = 6e-5.
    assert np.sum(~ok) <= 3
    # At a false-alarm rate of 5%: Binomial(2000, 0.05), mean 100, std 9.7; and the refused draws
    # are exactly those whose T exceeds the threshold.
    strict = RefinementPolicy(robot, noise.with_changes(false_alarm=0.05))
    refused = strict.solve_batch(lengths, configs, starts).verdict != Verdict.CONVERGED
    assert abs(refused.sum() - 0.05 * n) < 4.0 * math.sqrt(n * 0.05 * 0.95), refused.sum()
    assert np.array_equal(refused, statistic > strict.noise.threshold)
    print(f"std ratios {np.round(ratio, 3).tolist()}, mean T {statistic.mean():.3f}, refused at 5%: {refused.sum()} of {n}")


def test_the_scalar_assessment_equals_the_batch_one(robot):
    poses, configs = wide_samples(robot, 200, seed=62)
    rng = np.random.default_rng(63)
    lengths = robot.inverse(poses, configs) + rng.normal(0.0, 1e-4, (200, 4))
    spread = rng.uniform(0.0, 1e-3, (200, 10)) * np.r_[np.ones(8), np.full(2, 0.01)]
    solved = poses + rng.normal(0.0, 1e-4, poses.shape)
    noise = NoiseModel(5e-5, 1e-4, math.radians(0.01))
    jacobian = robot.jacobian(solved, configs)
    # The covariance inverts J^T J twice, so the two summation orders differ by up to its condition
    # number times eps (measured: at most 0.53 of that; 2.3e-12 relative where the condition is 3e5).
    rounding = np.linalg.cond(np.einsum("nia,nib->nab", jacobian, jacobian)) * np.finfo(float).eps
    for extra in (None, spread):
        statistic, covariance, _ = assess(robot, solved, lengths, configs, noise, extra)
        for k in range(len(poses)):
            geometry = Geometry(robot, configs[k].tolist(), lengths[k].tolist())
            t, c, _ = assess_one(
                geometry, configs[k].tolist(), solved[k].tolist(), noise, None if extra is None else extra[k].tolist()
            )
            assert t == pytest.approx(statistic[k], rel=1e-12, abs=0.0)
            scale = np.sqrt(np.outer(np.diag(covariance[k]), np.diag(covariance[k])))
            assert np.max(np.abs(np.array(c) - covariance[k]) / scale) <= max(1e-12, rounding[k])


def solution_reach(covariance: np.ndarray, residual: np.ndarray, lengths: np.ndarray, sigma_m: float) -> np.ndarray:
    """How far apart (N, 3) two solves of the same minimum may end: the cost sum r_i^2 is evaluated
    to about 16 |r| eps l_max (each r_i to 2 eps l_i), so LM stops where the quadratic rise
    dk^T J^T J dk is that small; with J^T J = sigma^2 C^-1 (length noise only) each end point lies
    within sqrt(16 |r| eps l) std_k / sigma of the minimum, and two within twice that."""
    rounding = 16.0 * residual * np.finfo(float).eps * np.max(lengths, axis=1)
    return 2.0 * np.sqrt(rounding)[:, None] * np.sqrt(np.einsum("nkk->nk", covariance)) / sigma_m


def test_every_path_gives_the_same_verdict_and_pose(robot, network):
    """800 wide samples (the nominal network's guesses are poor there; about 12% need a retry or the
    global search), 10 um length noise: batch, one by one, and both streams agree on every row."""
    sigma = 1e-5
    q, _ = noisy_q(robot, 800, seed=71, sigma_m=sigma)
    estimator = CascadeEstimator(robot, network, noise=NoiseModel(sigma, 1e-9, 1e-9))
    batch = estimator.estimate(q)
    ones = [estimator.estimate_one(row) for row in q]
    cold, warm = estimator.stream(q, warm_start=False), estimator.stream(q, warm_start=True)
    paths = {
        "one": (np.array([s.verdict for s in ones]), np.array([s.pose for s in ones])),
        "cold stream": (cold.verdict, cold.poses),
        "warm stream": (warm.verdict, warm.poses),
    }
    hard = int(np.sum(batch.stage != FIRST))
    print(f"{hard} of {len(q)} samples needed a retry or the global search; {batch.counts()}")
    assert hard > 50, "the samples must be hard for the test to mean anything"
    ok = batch.converged
    reach = solution_reach(batch.covariance[ok], batch.residual[ok], q[ok, :4], sigma)
    for name, (verdict, poses) in paths.items():
        differ = np.flatnonzero(verdict != batch.verdict)
        assert not differ.size, f"{name}: rows {differ[:10].tolist()} get another verdict than the batch"
        gap = np.abs(poses[ok] - batch.poses[ok])
        print(f"{name}: worst pose difference {gap.max():.1e}, worst / rounding reach {np.max(gap / reach):.2f}")
        # Different starts (and the vectorised vs the scalar solver) stop on the same minimum only
        # to the cost's rounding (`solution_reach`); measured worst 3.0e-10, 0.09 of that reach.
        assert np.all(gap <= reach + 1e-12) and gap.max() < 1e-8
    assert np.all(np.isnan(batch.poses[~ok])) and np.all(np.isnan(paths["one"][1][~ok]))


def test_verdicts_under_noise_are_honest(robot, network):
    """1500 wide samples with 0.1 mm length noise, the noise model told so: at least 99% CONVERGED,
    every AMBIGUOUS one confirmed (the truth's own least-squares pose passes the test and the global
    search finds a second one), and no CONVERGED pose farther from the truth than its covariance
    allows. The samples lie outside the network's training envelope (it was trained at the nominal
    configuration), so each gets the second look: before that, 2 of these 1500 first solves settled
    on a second minimum 30 cm / 58 deg and 5.5 mm off with a tiny T. Measured with the envelope on
    20,000 samples of another seed: d^2 > 30 on none at 100 um and none at 10 um (the goal is 1e-4)."""
    sigma = 1e-4
    q, truth = noisy_q(robot, 1500, seed=11, sigma_m=sigma)
    noise = NoiseModel(sigma, 1e-9, 1e-9)
    estimator = CascadeEstimator(robot, network, noise=noise)
    result = estimator.estimate(q)
    ok = result.converged
    assert ok.mean() >= 0.99, result.counts()
    for k in np.flatnonzero(result.verdict == Verdict.AMBIGUOUS):
        lengths, config = q[k, :4], q[k, 4:]
        mine = least_squares_pose(robot, lengths, config, truth[k])
        statistic, covariance, _ = assess(robot, mine[None], lengths[None], config[None], noise)
        assert statistic[0] <= noise.threshold, f"row {k}: the truth's own least-squares pose fails the test"
        others = accepted_poses(estimator.policy, lengths, config)
        distinct = [min(mahalanobis2((pose - mine)[None], c[None])[0] for c in (cov, covariance[0])) for pose, cov in others]
        assert max(distinct) > DISTINCT_D2, f"row {k}: the global search found no second pose"
    d2 = mahalanobis2(result.poses[ok] - truth[ok], result.covariance[ok])
    far = np.flatnonzero(ok)[d2 > 30.0]
    print(
        f"{result.counts()}; d^2 > 30 on rows {far.tolist()} ({len(far) / ok.sum():.1e}), d^2 {np.round(d2[d2 > 30.0]).tolist()}"
    )
    # chi-square(3) exceeds 30 with p = 1.4e-6: every such pose is a wrong minimum, not noise.
    assert not len(far), f"CONVERGED poses far from the truth: rows {far.tolist()}, d^2 {d2[d2 > 30.0].tolist()}"


def accepted_poses(policy: RefinementPolicy, lengths: np.ndarray, config: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Every pose (and covariance) the policy's global search accepts for one sample."""
    candidates, _ = global_starts(policy.robot, lengths[None], config[None])
    _, starts, _ = policy._screened(np.zeros(len(candidates), dtype=np.int64), candidates, lengths[None], config[None])
    m = len(starts)
    poses, _, _, _, verdict, covariance, _ = policy._solve_many(
        np.repeat(lengths[None], m, 0), np.repeat(config[None], m, 0), starts, None
    )
    return [(poses[k], covariance[k]) for k in range(m) if verdict[k] == Verdict.CONVERGED]


def test_a_first_solve_that_settles_on_a_second_minimum_is_not_trusted(robot):
    """Row 516 of the honest-verdicts test, as numbers: from the network's guess the first solve
    ends 30 cm and 58 deg from the truth, with T 2.3 and a well-determined covariance, so it is
    taken without a second look; the truth's least-squares pose passes too (T 0.018): AMBIGUOUS."""
    lengths = np.array([0.640812154611898, 0.1953464186276151, 1.6357899379425587, 0.28656706589001774])
    config = np.array([0.0, 0.4984194594465862, 2.101866551962143, 0.7912073101770694, 0.48686385110533886, 0.7230531477868745])
    guess = np.array([-0.014628710578237225, 0.37957646882687335, -2.194439384737321])
    truth = np.array([-0.30842985977334214, 0.2630767344232414, -1.4413790360926695])
    noise = NoiseModel(1e-4, 1e-9, 1e-9)
    mine = least_squares_pose(robot, lengths, config, truth)
    assert assess(robot, mine[None], lengths[None], config[None], noise)[0][0] <= noise.threshold
    policy = RefinementPolicy(robot, noise)
    batch, one = policy.solve_batch(lengths[None], config[None], guess[None]), policy.solve_one(lengths, config, guess)
    for verdict, pose in ((Verdict(int(batch.verdict[0])), batch.poses[0]), (one.verdict, one.pose)):
        assert verdict == Verdict.AMBIGUOUS, f"{verdict!r} at {pose.tolist()}, {np.abs(pose - truth).tolist()} from the truth"


def test_a_sample_outside_the_training_envelope_always_gets_the_second_look(robot):
    """Row 536 of 20,000 wide samples (seed 101, 10 um noise): the published-architecture network,
    trained at the nominal configuration only, guesses next to a second pose that fits the lengths
    (T 0.002), 76 mm and 46 deg from the truth, whose own least-squares pose fits too (T 0.06). The
    first solve settles there: tiny T, well determined. Only the network's envelope (this sample's
    anchors and inclinations are far outside it) says that guess is not to be trusted."""
    lengths = np.array([1.114584929044486, 0.1340719862087599, 0.19639699937607222, 0.440864056401514])
    config = np.array([0.0, 1.1602021335443915, 1.0850298885853527, 1.454512418006388, 0.5224188929193709, 0.9469627111135722])
    guess = np.array([-0.8367150402126817, 0.5482176072335789, 0.8494806650790809])
    truth = np.array([-0.6527999393726848, 0.6185940712381627, -0.9751465021537803])
    noise = NoiseModel(1e-5, 1e-9, 1e-9)
    trusting = RefinementPolicy(robot, noise).solve_one(lengths, config, guess)
    assert trusting.verdict == Verdict.CONVERGED and np.abs(trusting.pose - truth).max() > 0.05, "the case is no longer hard"
    nominal = robot.nominal_configuration()
    trained_at_nominal = (np.concatenate([[0.0] * 4, nominal]), np.concatenate([[2.0] * 4, nominal]))
    policy = RefinementPolicy(robot, noise, envelope=trained_at_nominal)
    batch, one = policy.solve_batch(lengths[None], config[None], guess[None]), policy.solve_one(lengths, config, guess)
    for verdict in (Verdict(int(batch.verdict[0])), one.verdict):
        assert verdict == Verdict.AMBIGUOUS, verdict
    assert batch.stage[0] == GLOBAL and one.stage == GLOBAL


def test_bad_input_gets_no_pose_on_every_path(robot, network):
    poses, configs = wide_samples(robot, 2, seed=91)
    good = np.column_stack([robot.inverse(poses, configs), configs])
    q = np.repeat(good[:1], 8, axis=0)
    q[0, 1] = np.nan
    q[1, 2] = np.inf
    q[2, 0] = -0.1
    q[3, 4] = -0.5  # u1 beyond its limit (0 m) and the 5 mm margin
    q[4, 8] = np.radians(85.0)  # alpha beyond 80 deg
    q[5, 9] = np.nan
    q[6, 6] = np.inf
    q[7] = good[1]
    estimator = CascadeEstimator(robot, network)
    results = {
        "batch": estimator.estimate(q),
        "cold stream": estimator.stream(q, warm_start=False),
        "warm stream": estimator.stream(q),
    }
    for name, result in results.items():
        assert np.all(result.verdict[:7] == Verdict.INVALID_INPUT), name
        assert np.all(np.isnan(result.poses[:7])) and np.all(np.isnan(result.covariance[:7])), name
        assert result.converged[7] and np.max(np.abs(result.poses[7] - poses[1])) < POSE_TOL, name
    for row in q[:7]:
        one = estimator.estimate_one(row)
        assert one.verdict == Verdict.INVALID_INPUT and np.all(np.isnan(one.pose)) and np.all(np.isnan(one.covariance))


@pytest.mark.parametrize("field", ["length_m", "anchor_m", "inclination_rad"])
@pytest.mark.parametrize("value", [0.0, -1e-6, math.nan, math.inf])
def test_a_noise_model_needs_positive_finite_deviations(field, value):
    values = {"length_m": 1e-4, "anchor_m": 1e-4, "inclination_rad": 1e-4} | {field: value}
    with pytest.raises(UserError, match=field):
        NoiseModel(**values)


@pytest.mark.parametrize("changes", [{"timing_s": -1e-3}, {"timing_s": math.nan}, {"false_alarm": 0.0}, {"false_alarm": 0.5}])
def test_a_noise_model_refuses_a_bad_timing_or_false_alarm_rate(changes):
    with pytest.raises(UserError, match=next(iter(changes))):
        NoiseModel(1e-4, 1e-4, 1e-4, **changes)
    assert NoiseModel(1e-4, 1e-4, 1e-4, timing_s=0.0).timing_s == 0.0


def test_a_robot_file_with_a_negative_noise_is_refused(tmp_path):
    config = yaml.safe_load(PAPER_YAML.read_text())
    config["noise"] = {"length_mm": -1, "anchor_mm": 0.1, "inclination_deg": 0.01}
    path = tmp_path / "noisy.yaml"
    path.write_text(yaml.safe_dump(config))
    with pytest.raises(ConfigError, match=r"noise\.length_mm: expected a positive number, got -1"):
        Robot.from_yaml(path)
    config["noise"]["length_mm"] = 0.05
    path.write_text(yaml.safe_dump(config))
    assert Robot.from_yaml(path).noise == NoiseModel(5e-5, 1e-4, math.radians(0.01))


def test_a_solve_cut_short_by_max_solve_s_is_not_converged_never_a_guess(robot):
    poses, configs = wide_samples(robot, 200, seed=95)
    lengths = robot.inverse(poses, configs)
    lo, hi = robot.pose_bounds(configs)
    starts = (lo + hi) / 2.0
    free = RefinementPolicy(robot, EXACT)
    k = next(i for i in range(len(poses)) if free.solve_one(lengths[i], configs[i], starts[i]).stage != FIRST)
    found = free.solve_one(lengths[k], configs[k], starts[k])
    assert found.verdict == Verdict.CONVERGED and np.max(np.abs(found.pose - poses[k])) < POSE_TOL
    capped = RefinementPolicy(robot, EXACT, max_solve_s=1e-7).solve_one(lengths[k], configs[k], starts[k])
    assert capped.verdict == Verdict.NOT_CONVERGED and np.all(np.isnan(capped.pose)) and np.all(np.isnan(capped.covariance))
    q = np.column_stack([lengths, configs])[k : k + 1]
    estimator = CascadeEstimator(robot, FixedGuesses(robot, q, starts[k : k + 1]), noise=EXACT, max_solve_s=1e-7)
    one, stream = estimator.estimate_one(q[0]), estimator.stream(q)
    assert one.verdict == Verdict.NOT_CONVERGED and np.all(np.isnan(one.pose))
    assert stream.verdict[0] == Verdict.NOT_CONVERGED and np.all(np.isnan(stream.poses[0]))
    batch = estimator.estimate(q)  # the cap is the control loop's: the batch path takes its time
    assert batch.converged[0] and np.max(np.abs(batch.poses[0] - poses[k])) < POSE_TOL


def first_of_basins_one_by_one(owners: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The greedy the policy's vectorised dedup must equal: in order, a point is kept unless a kept point of its owner
    lies within SAME_BASIN of it on every axis."""
    kept: dict[int, list[np.ndarray]] = {}
    out = []
    for owner, x in zip(owners.tolist(), points):
        near = any(not np.any(np.abs(x - y) > (SAME_BASIN[0], SAME_BASIN[0], SAME_BASIN[1])) for y in kept.get(owner, []))
        out.append(not near)
        if not near:
            kept.setdefault(owner, []).append(x)
    return np.array(out, dtype=bool)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 40), st.integers(1, 4))
def test_the_screened_starts_keep_the_first_of_each_basin(seed, m, owners_count):
    """Points in clusters around a few centres, spaced about the basin size apart, so that chains (a near b near c,
    a not near c) occur, with owners interleaved and NaN points (near every point, as in the loop it replaced)."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-0.01, 0.01, (3, 3))
    points = centres[rng.integers(0, 3, m)] + rng.uniform(-1.5, 1.5, (m, 3)) * (SAME_BASIN[0], SAME_BASIN[0], SAME_BASIN[1])
    points[rng.random(m) < 0.1] = np.nan
    owners = rng.integers(0, owners_count, m)
    assert np.array_equal(_first_of_basins(owners, points), first_of_basins_one_by_one(owners, points))
