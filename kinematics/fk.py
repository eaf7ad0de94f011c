"""Forward kinematics: find the pose whose inverse kinematics gives the measured lengths.

Four cable lengths, three unknowns: min_k 1/2 ||l(k) - l_measured||^2. Two solvers:

- `refine`: Levenberg-Marquardt from given initial guesses, kept inside the pose bounds, for
  the cascaded estimator. Batches run vectorised (`kinematics.lm`); one sample runs a scalar
  twin of the same iteration (`kinematics.lm_scalar`), the control loop's case.
- `random_start`: the published baseline, undamped Gauss-Newton from one random guess each.

Every sample gets a verdict. A pose is reported only with CONVERGED; every other verdict leaves
NaN in `poses` (the last iterate stays in `iterates` for diagnosis).
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from kinematics import lm
from kinematics.lm_scalar import levenberg_marquardt_one
from kinematics.robot import Robot, as_configs, as_lengths, as_poses

RESIDUAL_TOL_M = 1e-9


class Verdict(IntEnum):
    """What a solver can say about one sample."""

    CONVERGED = lm.CONVERGED
    NOT_CONVERGED = lm.NOT_CONVERGED
    SINGULAR = lm.SINGULAR
    LEFT_WORKSPACE = lm.LEFT_WORKSPACE
    INVALID_INPUT = lm.INVALID_INPUT
    AMBIGUOUS = 5  # the estimator's policy only: a second pose fits the lengths as well (kinematics.policy)


RETRIED = (Verdict.NOT_CONVERGED, Verdict.LEFT_WORKSPACE)
SCALAR_RETRIES_BELOW = 64


@dataclass(slots=True)
class FKResult:
    """Per-sample solver output; `poses` is NaN wherever `verdict` is not CONVERGED."""

    poses: np.ndarray
    iterates: np.ndarray
    residual: np.ndarray
    iterations: np.ndarray
    verdict: np.ndarray

    @property
    def converged(self) -> np.ndarray:
        return self.verdict == Verdict.CONVERGED

    def counts(self) -> dict[str, int]:
        """How many samples got each verdict."""
        return {v.name.lower(): int(np.sum(self.verdict == v)) for v in Verdict}


def refine(
    robot: Robot,
    lengths: np.ndarray,
    configs: np.ndarray,
    initial: np.ndarray,
    *,
    residual_tol: float = RESIDUAL_TOL_M,
    max_iter: int = 200,
    retry_radius_m: float = 0.02,
    retry_radius_deg: float = 5.0,
) -> FKResult:
    """Levenberg-Marquardt refinement from `initial` (N, 3), projected onto the pose bounds.

    CONVERGED needs a stationary point whose RMS length residual is at most `residual_tol`
    (metres; the default suits exact lengths, measured ones need their noise level) and a
    Jacobian of full rank. Where a guess ends in a wrong local minimum (stationary, residual
    above the tolerance), the solve is retried from the 26 neighbours of the guess on a grid of
    +-retry_radius (0 disables): the basin of the true pose can be smaller than the guess's
    error where the Jacobian is ill-conditioned. A retry counts only if it converges within
    twice the radius of the guess. `iterations` counts every attempt. Noisy
    lengths at an ill-conditioned pose converge only linearly, hence the generous max_iter.
    """
    lengths = as_lengths(lengths)
    initial = as_poses(initial)
    if len(initial) != len(lengths):
        raise ValueError(f"initial: expected {len(lengths)} rows (one per sample), got {len(initial)}")
    configs = as_configs(configs, len(lengths))
    offsets = retry_offsets(retry_radius_m, retry_radius_deg)
    if len(lengths) == 1:
        return _refine_one(robot, lengths[0], configs[0], initial[0], residual_tol, max_iter, offsets)
    return _refine_batch(robot, lengths, configs, initial, residual_tol, max_iter, offsets)


def random_start(
    robot: Robot,
    lengths: np.ndarray,
    configs: np.ndarray,
    *,
    seed: int | np.random.Generator = 0,
    residual_tol: float = RESIDUAL_TOL_M,
    max_iter: int = 100,
) -> FKResult:
    """The published baseline: Gauss-Newton (Newton-Raphson on the normal equations) from one
    uniformly random pose inside the pose bounds per sample, without damping or bounds. A
    generator as `seed` goes on drawing, so batches of a series draw the starts of the whole."""
    lengths = as_lengths(lengths)
    configs = as_configs(configs, len(lengths))
    lo, hi = robot.pose_bounds(configs)
    start = lo + np.random.default_rng(seed).random(lo.shape) * (hi - lo)
    valid = _valid_inputs(robot, lengths, configs, start)
    x = np.full(start.shape, np.nan)
    residual = np.full(len(x), np.nan)
    iterations = np.zeros(len(x), dtype=np.int64)
    verdict = np.full(len(x), Verdict.INVALID_INPUT, dtype=np.int8)
    l, anchors = np.ascontiguousarray(lengths[valid].T), robot.anchor_xy(configs[valid])
    xv, iterations[valid], stationary = lm.gauss_newton(robot, l, anchors, np.ascontiguousarray(start[valid].T), max_iter)
    xv[2] = np.angle(np.exp(1j * xv[2]))
    x[valid] = xv.T
    with np.errstate(over="ignore", invalid="ignore"):
        cost, normal = lm.evaluate(robot, xv, anchors, l)
    verdict[valid], residual[valid] = lm.verdicts(
        robot, xv, cost, normal, stationary, lo[valid].T, hi[valid].T, residual_tol, bounded=False
    )
    return _result(x, residual, iterations, verdict)


@functools.lru_cache(maxsize=16)
def retry_offsets(radius_m: float, radius_deg: float) -> np.ndarray:
    """The 26 neighbours of a guess on a 3x3x3 grid of the given radius, nearest first."""
    if radius_m == 0 and radius_deg == 0:
        return np.empty((0, 3))
    steps = itertools.product((0.0, -1.0, 1.0), repeat=3)
    offsets = np.array(sorted((s for s in steps if any(s)), key=lambda s: sum(map(abs, s))))
    offsets = offsets * [radius_m, radius_m, np.radians(radius_deg)]
    offsets.flags.writeable = False
    return offsets


def _refine_batch(robot, lengths, configs, initial, residual_tol, max_iter, offsets) -> FKResult:
    valid = _valid_inputs(robot, lengths, configs, initial)
    x = np.full(initial.shape, np.nan)
    residual = np.full(len(x), np.nan)
    iterations = np.zeros(len(x), dtype=np.int64)
    verdict = np.full(len(x), Verdict.INVALID_INPUT, dtype=np.int8)
    todo = np.flatnonzero(valid)
    ax, ay = robot.anchor_xy(configs[todo])
    lo, hi = robot.bounds_of_anchors((ax, ay))
    l, start = np.ascontiguousarray(lengths[todo].T), np.ascontiguousarray(initial[todo].T)
    pending = np.arange(todo.size)
    for k, offset in enumerate((np.zeros(3), *offsets)):
        if k and pending.size <= SCALAR_RETRIES_BELOW:
            _retry_one_by_one(
                robot,
                todo[pending],
                lengths,
                configs,
                initial,
                residual_tol,
                max_iter,
                offsets[k - 1 :],
                x,
                residual,
                iterations,
                verdict,
            )
            break
        xs, its, stationary, cost, normal = lm.levenberg_marquardt(
            robot,
            l[:, pending],
            (ax[:, pending], ay[:, pending]),
            start[:, pending] + offset[:, None],
            lo[:, pending],
            hi[:, pending],
            max_iter,
        )
        v, res = lm.verdicts(robot, xs, cost, normal, stationary, lo[:, pending], hi[:, pending], residual_tol, bounded=True)
        rows = todo[pending]
        if k:
            v[~_near(xs.T, initial[rows], offsets)] = Verdict.NOT_CONVERGED
        take = (verdict[rows] == Verdict.INVALID_INPUT) | (v == Verdict.CONVERGED)
        x[rows[take]], residual[rows[take]], verdict[rows[take]] = xs[:, take].T, res[take], v[take]
        iterations[rows] += its
        retry = np.isin(verdict[rows], RETRIED)
        if k == 0:
            retry &= its < max_iter  # a slow solve is not a wrong minimum: no retries for it
        pending = pending[retry]
        if not pending.size:
            break
    return _result(x, residual, iterations, verdict)


def _retry_one_by_one(
    robot, rows, lengths, configs, initial, residual_tol, max_iter, offsets, x, residual, iterations, verdict
) -> None:
    """Retries of a few samples on the scalar path, where numpy's per-call cost would dominate."""
    for row in rows:
        xs, res, its, v = _retries_one(robot, lengths[row], configs[row], initial[row], residual_tol, max_iter, offsets)
        iterations[row] += its
        if v == Verdict.CONVERGED:
            x[row], residual[row], verdict[row] = xs, res, v


def _retries_one(robot, lengths, config, initial, residual_tol, max_iter, offsets):
    """The first converged solve from initial + each offset in turn, with the iterations spent;
    the last attempt's outcome when none converges."""
    spent = 0
    x, residual, verdict = None, np.nan, Verdict.NOT_CONVERGED
    for offset in offsets:
        x, residual, its, verdict = levenberg_marquardt_one(robot, lengths, config, initial + offset, residual_tol, max_iter)
        spent += its
        if verdict == Verdict.CONVERGED and _near(np.array([x]), initial[None], offsets)[0]:
            break
        verdict = Verdict.NOT_CONVERGED
    return x, residual, spent, verdict


def _refine_one(robot, lengths, config, initial, residual_tol, max_iter, offsets) -> FKResult:
    x, residual, iterations, verdict = levenberg_marquardt_one(robot, lengths, config, initial, residual_tol, max_iter)
    if verdict in RETRIED and iterations < max_iter and len(offsets):
        xs, res, its, v = _retries_one(robot, lengths, config, initial, residual_tol, max_iter, offsets)
        iterations += its
        if v == Verdict.CONVERGED:
            x, residual, verdict = xs, res, v
    iterate = np.array([x])
    pose = iterate if verdict == Verdict.CONVERGED else np.full((1, 3), np.nan)
    return FKResult(pose, iterate, np.array([residual]), np.array([iterations]), np.array([verdict], dtype=np.int8))


def _near(poses: np.ndarray, initial: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Whether retried solutions stay within twice the retry radius of their guesses: a retry
    explores the guess's neighbourhood; a minimum found far away (noisy lengths can fit a wrong
    pose better than the true one) is not trusted."""
    reach = 2.0 * np.max(np.abs(offsets), axis=0)
    return np.all(np.abs(poses - initial) <= reach, axis=1)


def _valid_inputs(robot: Robot, lengths, configs, initial) -> np.ndarray:
    return robot.valid_lengths(lengths) & robot.valid_configurations(configs) & np.all(np.isfinite(initial), axis=1)


def _result(x, residual, iterations, verdict) -> FKResult:
    poses = np.where((verdict == Verdict.CONVERGED)[:, None], x, np.nan)
    return FKResult(poses, x, residual, iterations, verdict)
