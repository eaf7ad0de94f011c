"""Kinematics on one core: batch IK, batch FK refinement, one-sample FK refinement.

Baselines: IK written the straightforward numpy way (rotation matrices, einsum, norm), and
`scipy.optimize.least_squares` (MINPACK LM, analytic Jacobian, default tolerances) per sample.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import least_squares

from bench.common import Row, best_of
from kinematics.paper import PAPER_ROBOT
from kinematics.robot import Robot
from kinematics.workspace import random_poses


def straightforward_inverse(robot: Robot, poses: np.ndarray, configs: np.ndarray) -> np.ndarray:
    """IK as the formula reads: A_i - p - R(phi) B_i with (N, 2, 2) rotation matrices."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    rotation = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    attached = np.einsum("nij,kj->nki", rotation, robot.attachments)
    return np.linalg.norm(robot.anchors(configs) - poses[:, None, :2] - attached, axis=-1)


def samples(robot: Robot, n: int, seed: int):
    """Poses in the workspace of configurations around the published one, and near-truth guesses."""
    rng = np.random.default_rng(seed)
    nominal = robot.nominal_configuration()
    configs = np.column_stack(
        [
            np.clip(nominal[:4] + rng.uniform(-0.25, 0.25, (n, 4)), 0.0, None),
            np.radians(rng.uniform(28.0, 38.0, n)),
            np.radians(rng.uniform(40.0, 50.0, n)),
        ]
    )
    poses = random_poses(robot, configs, seed=rng, min_cable_m=0.05)
    guesses = poses + np.column_stack([rng.uniform(-0.02, 0.02, (n, 2)), np.radians(rng.uniform(-5, 5, n))])
    return poses, configs, robot.inverse(poses, configs), guesses


def scipy_refine(robot: Robot, lengths, config, initial) -> np.ndarray:
    fit = least_squares(
        lambda k: robot.inverse(k[None], config)[0] - lengths,
        initial,
        jac=lambda k: robot.jacobian(k[None], config)[0],
        method="lm",
    )
    return fit.x


def bench_batch_ik(robot: Robot) -> Row:
    n = 1_000_000
    poses, configs, _, _ = samples(robot, 20_000, seed=1)
    poses, configs = np.resize(poses, (n, 3)), np.resize(configs, (n, 6))
    assert np.allclose(robot.inverse(poses[:1000], configs[:1000]), straightforward_inverse(robot, poses[:1000], configs[:1000]))
    ours = n / best_of(lambda: robot.inverse(poses, configs))
    base = n / best_of(lambda: straightforward_inverse(robot, poses, configs), repeats=3)
    return Row(
        "batch IK, 1M poses",
        f"{ours / 1e6:.2f} M poses/s",
        f"{base / 1e6:.2f} M poses/s",
        ours / base,
        ">= 2 M poses/s",
        ours >= 2e6,
    )


def bench_batch_refine(robot: Robot) -> Row:
    n = 36_000
    poses, configs, lengths, guesses = samples(robot, n, seed=2)
    result = robot.forward(lengths, configs, guesses)
    assert result.converged.all() and np.abs(result.poses - poses).max() < 1e-9
    ours = best_of(lambda: robot.forward(lengths, configs, guesses), repeats=15)
    subset = 500
    start = time.perf_counter()
    for i in range(subset):
        scipy_refine(robot, lengths[i], configs[i], guesses[i])
    base = (time.perf_counter() - start) * n / subset
    return Row(
        f"FK refinement, {n} near-truth samples",
        f"{ours * 1e3:.0f} ms",
        f"{base:.1f} s (scipy per sample, {subset} timed)",
        base / ours,
        "< 100 ms",
        ours < 0.1,
    )


def bench_one_sample(robot: Robot, passes: int = 3) -> list[Row]:
    """Per-call latency, ours and scipy interleaved sample by sample so both see the same
    machine; of `passes` passes the one with the median ratio is reported (this VM's speed
    drifts by tens of percent over seconds)."""
    n = 2000
    poses, configs, lengths, guesses = samples(robot, n, seed=3)
    results = []
    for _ in range(passes):
        ours, base = [], []
        for i in range(n):
            l, q, g = lengths[i : i + 1], configs[i], guesses[i : i + 1]
            start = time.perf_counter_ns()
            result = robot.forward(l, q, g)
            ours.append(time.perf_counter_ns() - start)
            assert result.converged[0] and np.abs(result.poses[0] - poses[i]).max() < 1e-9
            if i % 4 == 0:
                start = time.perf_counter_ns()
                scipy_refine(robot, lengths[i], q, guesses[i])
                base.append(time.perf_counter_ns() - start)
        p50, p99 = np.percentile(ours, [50, 99]) / 1e3
        b50, b99 = np.percentile(base, [50, 99]) / 1e3
        results.append((b50 / p50, p50, p99, b50, b99))
    ratio, p50, p99, b50, b99 = sorted(results)[len(results) // 2]
    return [
        Row(
            "FK refinement, one sample, p50",
            f"{p50:.0f} us",
            f"{b50:.0f} us (scipy)",
            ratio,
            ">= 10x faster than scipy",
            ratio >= 10,
        ),
        Row("FK refinement, one sample, p99", f"{p99:.0f} us", f"{b99:.0f} us (scipy)", b99 / p99, "(reported)", True),
    ]


def run() -> list[Row]:
    robot = Robot.from_yaml(PAPER_ROBOT)
    return [bench_batch_ik(robot), bench_batch_refine(robot), *bench_one_sample(robot)]
