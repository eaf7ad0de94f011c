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


RETRIED = (Verdict.NOT_CONVERGED, Verdict.LEFT_WORKSPACE)


@dataclass(frozen=True)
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
    max_iter: int = 50,
    retry_radius_m: float = 0.02,
    retry_radius_deg: float = 5.0,
) -> FKResult:
    """Levenberg-Marquardt refinement from `initial` (N, 3), projected onto the pose bounds.

    CONVERGED needs a stationary point whose RMS length residual is at most `residual_tol`
    (metres; the default suits exact lengths, measured ones need their noise level) and a
    Jacobian of full rank. Where a guess ends in a wrong local minimum, the solve is retried
    from the 26 neighbours of the guess on a grid of +-retry_radius (0 disables): the basin of
    the true pose can be smaller than the guess's error where the Jacobian is ill-conditioned.
    `iterations` counts every attempt.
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
    seed: int = 0,
    residual_tol: float = RESIDUAL_TOL_M,
    max_iter: int = 100,
) -> FKResult:
    """The published baseline: Gauss-Newton (Newton-Raphson on the normal equations) from one
    uniformly random pose inside the pose bounds per sample, without damping or bounds."""
    lengths = as_lengths(lengths)
    configs = as_configs(configs, len(lengths))
    lo, hi = robot.pose_bounds(configs)
    start = lo + np.random.default_rng(seed).random(lo.shape) * (hi - lo)
    valid = _valid_inputs(robot, lengths, configs, start)
    x = np.full(start.shape, np.nan)
    residual = np.full(len(x), np.nan)
    iterations = np.zeros(len(x), dtype=np.int64)
    verdict = np.full(len(x), Verdict.INVALID_INPUT, dtype=np.int8)
    l, q = lengths[valid], configs[valid]
    xv, iterations[valid], stationary = lm.gauss_newton(robot, l, q, start[valid], max_iter)
    xv[:, 2] = np.angle(np.exp(1j * xv[:, 2]))
    x[valid] = xv
    verdict[valid], residual[valid] = lm.verdicts(
        robot, xv, l, q, stationary, lo[valid], hi[valid], residual_tol, bounded=False
    )
    return _result(x, residual, iterations, verdict)


def retry_offsets(radius_m: float, radius_deg: float) -> np.ndarray:
    """The 26 neighbours of a guess on a 3x3x3 grid of the given radius, nearest first."""
    if radius_m == 0 and radius_deg == 0:
        return np.empty((0, 3))
    steps = itertools.product((0.0, -1.0, 1.0), repeat=3)
    offsets = sorted((s for s in steps if any(s)), key=lambda s: sum(map(abs, s)))
    return np.array(offsets) * [radius_m, radius_m, np.radians(radius_deg)]


def _refine_batch(robot, lengths, configs, initial, residual_tol, max_iter, offsets) -> FKResult:
    lo, hi = robot.pose_bounds(configs)
    valid = _valid_inputs(robot, lengths, configs, initial)
    x = np.where(np.isfinite(initial), initial, np.nan)
    residual = np.full(len(x), np.nan)
    iterations = np.zeros(len(x), dtype=np.int64)
    verdict = np.full(len(x), Verdict.INVALID_INPUT, dtype=np.int8)
    todo = np.flatnonzero(valid)
    for offset in (np.zeros(3), *offsets):
        xs, its, stationary = lm.levenberg_marquardt(
            robot, lengths[todo], configs[todo], initial[todo] + offset, lo[todo], hi[todo], max_iter
        )
        v, res = lm.verdicts(robot, xs, lengths[todo], configs[todo], stationary, lo[todo], hi[todo], residual_tol, bounded=True)
        first = verdict[todo] == Verdict.INVALID_INPUT
        take = first | (v == Verdict.CONVERGED)
        x[todo[take]], residual[todo[take]], verdict[todo[take]] = xs[take], res[take], v[take]
        iterations[todo] += its
        todo = todo[np.isin(verdict[todo], RETRIED)]
        if not todo.size:
            break
    return _result(x, residual, iterations, verdict)


def _refine_one(robot, lengths, config, initial, residual_tol, max_iter, offsets) -> FKResult:
    x, residual, iterations, verdict = levenberg_marquardt_one(robot, lengths, config, initial, residual_tol, max_iter)
    for offset in offsets if verdict in RETRIED else ():
        xs, res, its, v = levenberg_marquardt_one(robot, lengths, config, initial + offset, residual_tol, max_iter)
        iterations += its
        if v == Verdict.CONVERGED:
            x, residual, verdict = xs, res, v
            break
    return _result(np.array([x]), np.array([residual]), np.array([iterations]), np.array([verdict], dtype=np.int8))


def _valid_inputs(robot: Robot, lengths, configs, initial) -> np.ndarray:
    return robot.valid_lengths(lengths) & robot.valid_configurations(configs) & np.all(np.isfinite(initial), axis=1)


def _result(x, residual, iterations, verdict) -> FKResult:
    poses = np.where((verdict == Verdict.CONVERGED)[:, None], x, np.nan)
    return FKResult(poses, x, residual, iterations, verdict)
