"""The cascaded estimator on one core: one-sample latency and batch throughput.

The network is the published architecture (10 -> 64 -> 128 -> 256 -> 512 -> 3, sigmoid),
trained here in plain torch on IK samples of the nominal configuration, long enough for guesses
of a few millimetres. Baseline: the straightforward way, torch eager inference of the same
network (one thread, no_grad) and `scipy.optimize.least_squares` from its guess, per sample.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from scipy.special import erfc
from torch import nn

from bench.common import Row, best_of
from bench.kinematics_bench import scipy_refine
from kinematics.cascade import CascadeEstimator
from kinematics.network import PoseNetwork
from kinematics.noise import NoiseModel
from kinematics.paper import PAPER_ROBOT
from kinematics.robot import Robot
from kinematics.workspace import random_poses
from testkit.quick_model import nominal_envelope, nominal_samples, train, write_artifact

PUBLISHED = (64, 128, 256, 512)


class TorchPoseNet(nn.Module):
    """The artifact's network as a PyTorch user would run it: nn.Linear and nn.Sigmoid in float32."""

    def __init__(self, state: dict[str, torch.Tensor]) -> None:
        super().__init__()
        n = sum(k.endswith(".weight") for k in state)
        self.layers = nn.ModuleList(nn.Linear(*state[f"layers.{i}.weight"].shape[::-1]) for i in range(n))
        self.activation = nn.Sigmoid()
        for name in ("input_mean", "input_std", "output_mean", "output_std"):
            self.register_buffer(name, state[name].clone())
        self.load_state_dict(state)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        h = (q - self.input_mean) / self.input_std
        for layer in self.layers[:-1]:
            h = self.activation(layer(h))
        return self.layers[-1](h) * self.output_std + self.output_mean


def baseline_one(model: TorchPoseNet, robot: Robot, q: np.ndarray) -> np.ndarray:
    """Torch guess, then scipy's least squares from it."""
    with torch.no_grad():
        guess = model(torch.from_numpy(q[None].astype(np.float32)))[0].double().numpy()
    return scipy_refine(robot, q[:4], q[4:], guess)


CHUNK = 250  # samples per contender in turn: each runs with its own working set in cache


def bench_one_sample(estimators: dict[str, CascadeEstimator], model: TorchPoseNet, q: np.ndarray, poses: np.ndarray) -> list[Row]:
    """Per-call latency, one estimator at a time. It and the baseline take turns in chunks of
    CHUNK samples (the baseline on every fourth sample of its chunk), so both see the same
    machine while each keeps its weights in cache, as a control loop that does nothing else
    between ticks would. The first estimator is the one the goals are for (float32, the
    default); the others are reported."""
    robot = next(iter(estimators.values())).robot
    ours = {name: [] for name in estimators}
    base = []
    for name, estimator in estimators.items():
        for chunk in range(0, len(q), CHUNK):
            rows = range(chunk, min(chunk + CHUNK, len(q)))
            estimator.estimate_one(q[rows[0]])
            for i in rows:
                start = time.perf_counter_ns()
                sample = estimator.estimate_one(q[i])
                ours[name].append(time.perf_counter_ns() - start)
                assert not sample.converged or np.abs(sample.pose - poses[i]).max() < 1e-9
            baseline_one(model, robot, q[rows[0]])
            for i in rows[::4]:
                start = time.perf_counter_ns()
                baseline_one(model, robot, q[i])
                base.append(time.perf_counter_ns() - start)
    b50, b99 = np.percentile(base, [50, 99]) / 1e3
    out = []
    for k, (name, times) in enumerate(ours.items()):
        p50, p99 = np.percentile(times, [50, 99]) / 1e3
        ratio = b50 / p50
        goal50, met50 = ("<= 60 us, >= 10x faster", p50 <= 60 and ratio >= 10) if k == 0 else ("(reported)", True)
        goal99, met99 = ("<= 200 us", p99 <= 200) if k == 0 else ("(reported)", True)
        out += [
            Row(
                f"cascade ({name}), one sample, p50 of {len(q)}",
                f"{p50:.0f} us",
                f"{b50:.0f} us (torch + scipy)",
                ratio,
                goal50,
                met50,
            ),
            Row(f"cascade ({name}), one sample, p99", f"{p99:.0f} us", f"{b99:.0f} us (torch + scipy)", b99 / p99, goal99, met99),
        ]
    return out


def bench_batch(estimators: dict[str, CascadeEstimator], model: TorchPoseNet, q: np.ndarray, poses: np.ndarray) -> list[Row]:
    """Throughput on one batch against the baseline's per-sample loop (timed on 500 samples)."""
    subset = 500
    start = time.perf_counter()
    for row in q[:subset]:
        baseline_one(model, next(iter(estimators.values())).robot, row)
    base = subset / (time.perf_counter() - start)
    rows = []
    for k, (name, estimator) in enumerate(estimators.items()):
        result = estimator.estimate(q)
        converged = result.converged
        assert np.abs(result.poses[converged] - poses[converged]).max() < 1e-9
        ours = len(q) / best_of(lambda: estimator.estimate(q), repeats=3)
        goal, met = (">= 100,000 samples/s", ours >= 1e5) if k == 0 else ("(reported)", True)
        rows.append(
            Row(
                f"cascade ({name}), batch of {len(q)}",
                f"{ours / 1e3:.0f} k samples/s ({converged.mean():.3%} converged)",
                f"{base:,.0f} samples/s (torch + scipy per sample)",
                ours / base,
                goal,
                met,
            )
        )
    return rows


def bench_network_floor(estimator: CascadeEstimator, model: TorchPoseNet, q: np.ndarray) -> list[Row]:
    """The network alone, the floor under the cascade's time on this machine (its 175,000 multiply-adds a sample
    are in every estimate): one sample p50 and batch throughput, against torch eager on one thread."""
    network = estimator.network
    ours = []
    for row in q[:2000]:
        start = time.perf_counter_ns()
        network.predict_one(row)
        ours.append(time.perf_counter_ns() - start)
    base = []
    with torch.no_grad():
        for row in q[:2000:4]:
            start = time.perf_counter_ns()
            model(torch.from_numpy(row[None].astype(np.float32)))
            base.append(time.perf_counter_ns() - start)
        batch = torch.from_numpy(q.astype(np.float32))
        torch_rate = len(q) / best_of(lambda: model(batch), repeats=3)
    p50, b50 = np.percentile(ours, 50) / 1e3, np.percentile(base, 50) / 1e3
    rate = len(q) / best_of(lambda: network.predict(q), repeats=3)
    return [
        Row(
            "network alone (published architecture), one sample, p50",
            f"{p50:.0f} us",
            f"{b50:.0f} us (torch eager)",
            b50 / p50,
            "(reported: the cascade's floor)",
            True,
        ),
        Row(
            f"network alone, batch of {len(q)}",
            f"{rate / 1e3:.0f} k samples/s",
            f"{torch_rate / 1e3:.0f} k samples/s (torch eager, one thread)",
            rate / torch_rate,
            "(reported: the cascade's floor)",
            True,
        ),
    ]


def wide_envelope(robot: Robot, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact samples over configurations no recipe trains on: anchors within 0.6 m of the
    nominal ones, alpha 20-50 deg, beta 30-60 deg, poses anywhere in the wrench-closure workspace."""
    rng = np.random.default_rng(seed)
    configs = np.tile(robot.nominal_configuration(), (n, 1))
    configs[:, :4] = np.clip(configs[:, :4] + rng.uniform(-0.6, 0.6, (n, 4)), *robot.u_limits)
    configs[:, 4] = np.radians(rng.uniform(20.0, 50.0, n))
    configs[:, 5] = np.radians(rng.uniform(30.0, 60.0, n))
    poses = random_poses(robot, configs, rng)
    return np.column_stack([robot.inverse(poses, configs), configs]), poses


def bench_fallback(estimator: CascadeEstimator, n: int = 300) -> list[Row]:
    """What a hard sample costs: wide-envelope samples started from the centre of their pose box
    (a network that knows nothing), so the retries and the global search do the work. Baseline:
    scipy's LM from the same start, per sample."""
    robot, policy = estimator.robot, estimator.policy
    q, poses = wide_envelope(robot, n, seed=11)
    lo, hi = robot.pose_bounds(q[:, 4:])
    starts = (lo + hi) / 2
    spent, right, hard = [], 0, 0
    for i in range(n):
        began = time.perf_counter_ns()
        found = policy.solve_one(q[i, :4], q[i, 4:], starts[i])
        took = time.perf_counter_ns() - began
        right += int(found.verdict == 0 and np.abs(found.pose - poses[i]).max() < 1e-6)
        if found.stage > 0:
            hard += 1
            spent.append(took)
    base, base_right = [], 0
    for i in range(0, n, 3):
        began = time.perf_counter_ns()
        x = scipy_refine(robot, q[i, :4], q[i, 4:], starts[i])
        base.append(time.perf_counter_ns() - began)
        base_right += int(np.abs(x - poses[i]).max() < 1e-6)
    p50, p99, worst = np.percentile(spent, [50, 99, 100]) / 1e6
    b50 = np.percentile(base, 50) / 1e6
    return [
        Row(
            f"cascade fallback (retries, global search), per hard sample, {hard} of {n}",
            f"p50 {p50:.1f} / p99 {p99:.1f} / max {worst:.1f} ms; {right / n:.1%} right pose",
            f"scipy LM from the same start: p50 {b50:.1f} ms, {base_right / len(base):.1%} right pose",
            (right / n) / max(base_right / len(base), 1e-9),
            "every sample right; cost reported",
            right == n,
        )
    ]


def bench_outside_envelope(estimator: CascadeEstimator, n: int = 2000) -> list[Row]:
    """What the second look costs where the network was not trained: wide-envelope samples, every
    one outside the nominal training envelope, so each gets the global search, in one batch.
    Baseline: scipy's LM from the network's guess, per sample (timed on every tenth)."""
    robot = estimator.robot
    q, poses = wide_envelope(robot, n, seed=12)
    result = estimator.estimate(q)
    seconds = best_of(lambda: estimator.estimate(q), repeats=2)
    right = result.converged & np.all(np.abs(result.poses - poses) < 1e-6, axis=1)
    guesses = estimator.network.predict(q)
    rows = range(0, n, 10)
    start = time.perf_counter()
    fits = [scipy_refine(robot, q[i, :4], q[i, 4:], guesses[i]) for i in rows]
    base = len(rows) / (time.perf_counter() - start)
    base_right = np.mean([np.abs(x - poses[i]).max() < 1e-6 for x, i in zip(fits, rows)])
    return [
        Row(
            f"cascade, batch of {n} samples outside the training envelope (each gets the global search)",
            f"{n / seconds:,.0f} samples/s; {right.mean():.2%} right pose, {result.counts()['ambiguous']} AMBIGUOUS",
            f"scipy LM from the network's guess: {base:,.0f} samples/s, {base_right:.1%} right pose",
            (n / seconds) / base,
            "(reported)",
            True,
        )
    ]


PRECISE_M = 5e-3  # the "none more than 5 mm off"
RARE = 1e-4  # at most this share of accepted poses more than PRECISE_M off stands for "none"


def bench_precision_bound(estimator: CascadeEstimator, sigma_m: float = 1e-4, n: int = 4000) -> list[Row]:
    """Whether "none more than 5 mm off" and ">= 99% CONVERGED at 100 um" can hold together over the
    wide envelope. Bound: the Cramer-Rao covariance sigma^2 (J^T J)^-1 at each true pose (length noise
    only), the least error covariance of any unbiased estimator and the least-squares pose's to first
    order, gives each sample's chance of an x or y error above 5 mm for errors normal with it;
    accepting the most precise samples first, the share whose mean chance stays at RARE is the most
    such an estimator can accept (100,000 samples). Ours: the cascade on n of
    them with that noise (every one outside the nominal training envelope, so each gets the second look)."""
    robot = estimator.robot
    q, poses = wide_envelope(robot, 100_000, seed=13)
    jacobian = robot.jacobian(poses, q[:, 4:])
    crb = sigma_m**2 * np.linalg.inv(np.einsum("nki,nkj->nij", jacobian, jacobian))
    worst_sd = np.sqrt(np.maximum(crb[:, 0, 0], crb[:, 1, 1]))
    chance = np.sort(erfc(PRECISE_M / worst_sd / np.sqrt(2.0)))
    most = np.searchsorted(np.cumsum(chance) / np.arange(1, len(chance) + 1), RARE, side="right") / len(chance)
    lengths = q[:n, :4] + np.random.default_rng(14).normal(0.0, sigma_m, (n, 4))
    noisy = CascadeEstimator(robot, estimator.network, noise=NoiseModel(sigma_m, 1e-9, 1e-9))
    result = noisy.estimate(np.column_stack([lengths, q[:n, 4:]]))
    off = np.max(np.abs(result.poses[result.converged, :2] - poses[:n][result.converged, :2]), axis=1) > PRECISE_M
    return [
        Row(
            f"cascade at {sigma_m * 1e6:.0f} um length noise over the wide envelope, {n} samples",
            f"{result.converged.mean():.2%} CONVERGED, {off.sum()} of them > 5 mm off",
            f"an efficient estimator (Cramer-Rao): at most {most:.2%} accepted for <= 1 in {1 / RARE:,.0f} > 5 mm off",
            result.converged.mean() / most,
            ">= 99% CONVERGED and none > 5 mm off: contradict each other",
            False,
        )
    ]


def run() -> list[Row]:
    torch.set_num_threads(1)
    robot = Robot.from_yaml(PAPER_ROBOT)
    state = train(robot, hidden=PUBLISHED, activation="sigmoid", steps=8000, batch=512, lr=1e-2)
    with tempfile.TemporaryDirectory() as folder:
        artifact = write_artifact(Path(folder) / "model", state, "sigmoid", robot, nominal_envelope(robot))
        estimators = {
            name: CascadeEstimator(robot, PoseNetwork(artifact, dtype=dtype))
            for name, dtype in (("float32, default", np.float32), ("float64 opt-in", np.float64))
        }
    model = TorchPoseNet(state).eval()
    q, poses = nominal_samples(robot, 36_000, seed=7)
    return [
        *bench_one_sample(estimators, model, q[:5000], poses[:5000]),
        *bench_batch(estimators, model, q, poses),
        *bench_network_floor(next(iter(estimators.values())), model, q),
        *bench_fallback(next(iter(estimators.values()))),
        *bench_outside_envelope(next(iter(estimators.values()))),
        *bench_precision_bound(next(iter(estimators.values()))),
    ]
