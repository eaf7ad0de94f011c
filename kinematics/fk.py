"""Forward kinematics: find the pose whose inverse kinematics gives the measured lengths.

Four cable lengths, three unknowns: min_k 1/2 ||l(k) - l_measured||^2. Two solvers:

- `refine`: Levenberg-Marquardt from given initial guesses, kept inside the pose bounds, for
  the cascaded estimator. Batches run vectorised; one sample runs a scalar twin of the same
  iteration, because numpy's per-call overhead dominates at N = 1 (the control loop's case).
- `random_start`: the published baseline, undamped Gauss-Newton from one random guess each.

Every sample gets a verdict. A pose is reported only with CONVERGED; every other verdict leaves
NaN in `poses` (the last iterate stays available in `iterates` for diagnosis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from kinematics.robot import Robot, as_configs, as_lengths, as_poses, length_jacobian

RESIDUAL_TOL_M = 1e-6
STEP_TOL = 1e-12
SINGULAR_TOL = 1e-10
LAMBDA_START = 1e-3
LAMBDA_MAX = 1e12
EPS = np.finfo(float).eps


class Verdict(IntEnum):
    """What a solver can say about one sample."""

    CONVERGED = 0
    NOT_CONVERGED = 1
    SINGULAR = 2
    LEFT_WORKSPACE = 3
    INVALID_INPUT = 4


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
) -> FKResult:
    """Levenberg-Marquardt refinement from `initial` (N, 3), projected onto the pose bounds.

    CONVERGED needs a stationary point whose RMS residual is at most `residual_tol` (metres)
    and a well-conditioned Jacobian. A stationary point with a larger residual is
    LEFT_WORKSPACE when it sits on the pose bounds and NOT_CONVERGED otherwise.
    """
    lengths = as_lengths(lengths)
    initial = as_poses(initial)
    if len(initial) != len(lengths):
        raise ValueError(f"initial: expected {len(lengths)} rows (one per sample), got {len(initial)}")
    configs = as_configs(configs, len(lengths))
    if len(lengths) == 1:
        return _result(*_refine_one(robot, lengths[0], configs[0], initial[0], residual_tol, max_iter))
    return _refine_batch(robot, lengths, configs, initial, residual_tol, max_iter)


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
    x = np.random.default_rng(seed).uniform(lo, hi)
    valid = _valid_inputs(robot, lengths, configs, x)
    stationary = np.zeros(len(x), dtype=bool)
    iterations = np.zeros(len(x), dtype=np.int64)
    active = np.flatnonzero(valid)
    for _ in range(max_iter):
        if not active.size:
            break
        r, jx, jy, jp = _residuals(robot, x[active], configs[active], lengths[active])
        step = _solve_normal(jx, jy, jp, r, 0.0)
        blown = ~np.all(np.isfinite(step), axis=1) | ~np.all(np.isfinite(x[active] - step), axis=1)
        x[active[~blown]] -= step[~blown]
        iterations[active] += 1
        small = np.max(np.abs(step), axis=1) <= STEP_TOL
        done = small | blown
        stationary[active[small]] = True
        active = active[~done]
    x[:, 2] = np.angle(np.exp(1j * x[:, 2]))
    verdict, residual = _verdicts(robot, x, lengths, configs, valid, stationary, lo, hi, residual_tol, outside=True)
    return _result(x, residual, iterations, verdict)


def _refine_batch(robot, lengths, configs, initial, residual_tol, max_iter) -> FKResult:
    lo, hi = robot.pose_bounds(configs)
    valid = _valid_inputs(robot, lengths, configs, initial)
    x = np.clip(np.where(np.isfinite(initial), initial, 0.0), lo, hi)
    stationary = np.zeros(len(x), dtype=bool)
    iterations = np.zeros(len(x), dtype=np.int64)

    idx = np.flatnonzero(valid)
    xa, la, ca, loa, hia = x[idx], lengths[idx], configs[idx], lo[idx], hi[idx]
    r, jx, jy, jp = _residuals(robot, xa, ca, la)
    cost = np.sum(r * r, axis=1)
    floor = _cost_floor(la)
    lam = np.full(len(idx), LAMBDA_START)
    for _ in range(max_iter):
        if not idx.size:
            break
        candidate = np.clip(xa - _solve_normal(jx, jy, jp, r, lam), loa, hia)
        rc, jxc, jyc, jpc = _residuals(robot, candidate, ca, la)
        cost_c = np.sum(rc * rc, axis=1)
        better = cost_c < cost
        small = np.max(np.abs(candidate - xa), axis=1) <= STEP_TOL
        done = (small & (~better | (lam <= 1.0))) | (np.where(better, cost_c, cost) <= floor)
        xa[better], r[better], cost[better] = candidate[better], rc[better], cost_c[better]
        jx[better], jy[better], jp[better] = jxc[better], jyc[better], jpc[better]
        lam = np.where(better, np.maximum(lam * 0.1, EPS), lam * 10.0)
        iterations[idx] += 1
        done |= lam > LAMBDA_MAX
        x[idx] = xa
        stationary[idx[done]] = True
        keep = ~done
        idx, xa, la, ca, loa, hia = idx[keep], xa[keep], la[keep], ca[keep], loa[keep], hia[keep]
        r, jx, jy, jp, cost, floor, lam = r[keep], jx[keep], jy[keep], jp[keep], cost[keep], floor[keep], lam[keep]
    verdict, residual = _verdicts(robot, x, lengths, configs, valid, stationary, lo, hi, residual_tol, outside=False)
    return _result(x, residual, iterations, verdict)


def _residuals(robot: Robot, poses, configs, lengths):
    """Residuals l(k) - l_measured and the Jacobian columns, each (N, 4)."""
    model, jx, jy, jp = length_jacobian(*robot.cable_vectors(poses, configs))
    return model - lengths, jx, jy, jp


def _cost_floor(lengths: np.ndarray) -> np.ndarray:
    """Squared residual below which the lengths are matched to rounding error."""
    return 4.0 * (8.0 * EPS * np.max(lengths, axis=-1)) ** 2


def _solve_normal(jx, jy, jp, r, lam) -> np.ndarray:
    """Step d of (J^T J + lam diag(J^T J)) d = J^T r, closed-form 3x3 solve, (N, 3)."""
    damp = 1.0 + lam
    a = np.sum(jx * jx, axis=1) * damp
    b = np.sum(jx * jy, axis=1)
    c = np.sum(jx * jp, axis=1)
    d = np.sum(jy * jy, axis=1) * damp
    e = np.sum(jy * jp, axis=1)
    f = np.sum(jp * jp, axis=1) * damp
    g0, g1, g2 = np.sum(jx * r, axis=1), np.sum(jy * r, axis=1), np.sum(jp * r, axis=1)
    ca, cb, cc = d * f - e * e, c * e - b * f, b * e - c * d
    cd, ce, cf = a * f - c * c, b * c - a * e, a * d - b * b
    with np.errstate(invalid="ignore", divide="ignore"):
        inv_det = 1.0 / (a * ca + b * cb + c * cc)
    return np.stack(
        [(ca * g0 + cb * g1 + cc * g2) * inv_det, (cb * g0 + cd * g1 + ce * g2) * inv_det, (cc * g0 + ce * g1 + cf * g2) * inv_det],
        axis=1,
    )


def _scaled_gram_det(jx, jy, jp) -> np.ndarray:
    """det of J^T J after scaling its diagonal to 1: in (0, 1], near 0 when J loses rank."""
    a, d, f = np.sum(jx * jx, axis=1), np.sum(jy * jy, axis=1), np.sum(jp * jp, axis=1)
    b, c, e = np.sum(jx * jy, axis=1), np.sum(jx * jp, axis=1), np.sum(jy * jp, axis=1)
    det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
    with np.errstate(invalid="ignore", divide="ignore"):
        return det / (a * d * f)


def _valid_inputs(robot: Robot, lengths, configs, initial) -> np.ndarray:
    return robot.valid_lengths(lengths) & robot.valid_configurations(configs) & np.all(np.isfinite(initial), axis=1)


def _verdicts(robot, x, lengths, configs, valid, stationary, lo, hi, residual_tol, *, outside):
    """Verdict and RMS residual per sample, from the final iterates."""
    finite = valid & np.all(np.isfinite(x), axis=1)
    safe_x = np.where(finite[:, None], x, 0.0)
    r, jx, jy, jp = _residuals(robot, safe_x, configs, np.where(finite[:, None], lengths, 0.0))
    residual = np.where(finite, np.sqrt(np.mean(r * r, axis=1)), np.nan)
    singular = ~(np.nan_to_num(_scaled_gram_det(jx, jy, jp)) >= SINGULAR_TOL)
    if outside:
        off_bounds = np.any((safe_x < lo) | (safe_x > hi), axis=1)
    else:
        off_bounds = np.any((safe_x <= lo) | (safe_x >= hi), axis=1)
    with np.errstate(invalid="ignore"):
        matched = residual <= residual_tol
    verdict = np.full(len(x), Verdict.NOT_CONVERGED, dtype=np.int8)
    if outside:
        verdict[stationary & matched] = Verdict.CONVERGED
        verdict[finite & off_bounds] = Verdict.LEFT_WORKSPACE
    else:
        verdict[stationary & matched] = Verdict.CONVERGED
        verdict[stationary & ~matched & off_bounds] = Verdict.LEFT_WORKSPACE
    verdict[finite & singular] = Verdict.SINGULAR
    verdict[~valid] = Verdict.INVALID_INPUT
    return verdict, residual


def _result(x, residual, iterations, verdict) -> FKResult:
    x = np.atleast_2d(np.asarray(x, dtype=float))
    verdict = np.atleast_1d(np.asarray(verdict, dtype=np.int8))
    poses = np.where((verdict == Verdict.CONVERGED)[:, None], x, np.nan)
    return FKResult(poses, x, np.atleast_1d(np.asarray(residual, float)), np.atleast_1d(np.asarray(iterations)), verdict)


def _refine_one(robot: Robot, lengths, config, initial, residual_tol, max_iter):
    """Scalar twin of `_refine_batch` for one sample: same iteration, same verdict rules."""
    l = [float(v) for v in lengths]
    q = [float(v) for v in config]
    x = [float(v) for v in initial]
    lmin, lmax = robot.length_limits
    if not (all(lmin <= v <= lmax for v in l) and _valid_config_one(robot, q) and all(map(math.isfinite, x))):
        return x, math.nan, 0, Verdict.INVALID_INPUT
    geometry = _ScalarGeometry(robot, q, l)
    lo, hi = geometry.lo, geometry.hi
    x = [min(max(v, a), b) for v, a, b in zip(x, lo, hi)]
    cost, normal = geometry.normal_equations(x)
    floor = 4.0 * (8.0 * EPS * max(l)) ** 2
    lam = LAMBDA_START
    stationary = False
    iterations = 0
    while iterations < max_iter:
        iterations += 1
        step = _solve_one(normal, lam)
        candidate = [min(max(v - d, a), b) for v, d, a, b in zip(x, step, lo, hi)]
        cost_c, normal_c = geometry.normal_equations(candidate)
        better = cost_c < cost
        small = max(abs(c - v) for c, v in zip(candidate, x)) <= STEP_TOL
        done = (small and (not better or lam <= 1.0)) or (min(cost_c, cost) <= floor)
        if better:
            x, cost, normal = candidate, cost_c, normal_c
            lam = max(lam * 0.1, EPS)
        else:
            lam *= 10.0
        if done or lam > LAMBDA_MAX:
            stationary = True
            break
    residual = math.sqrt(cost / 4.0)
    a, b, c, d, e, f = normal[:6]
    gram = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
    if not gram >= SINGULAR_TOL * a * d * f:
        verdict = Verdict.SINGULAR
    elif stationary and residual <= residual_tol:
        verdict = Verdict.CONVERGED
    elif stationary and any(v <= p or v >= u for v, p, u in zip(x, lo, hi)):
        verdict = Verdict.LEFT_WORKSPACE
    else:
        verdict = Verdict.NOT_CONVERGED
    return x, residual, iterations, verdict


def _solve_one(normal, lam):
    """Scalar twin of `_solve_normal`."""
    a, b, c, d, e, f, g0, g1, g2 = normal
    damp = 1.0 + lam
    a, d, f = a * damp, d * damp, f * damp
    ca, cb, cc = d * f - e * e, c * e - b * f, b * e - c * d
    cd, ce, cf = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * ca + b * cb + c * cc
    if det == 0.0 or not math.isfinite(det):
        return (0.0, 0.0, 0.0)
    return ((ca * g0 + cb * g1 + cc * g2) / det, (cb * g0 + cd * g1 + ce * g2) / det, (cc * g0 + ce * g1 + cf * g2) / det)


def _valid_config_one(robot: Robot, q: list[float]) -> bool:
    """Scalar twin of `Robot.valid_configurations` (NaN fails every comparison)."""
    (ulo, uhi), (alo, ahi), (blo, bhi) = robot.u_limits, robot.alpha_limits, robot.beta_limits
    return all(ulo <= u <= uhi for u in q[:4]) and alo <= q[4] <= ahi and blo <= q[5] <= bhi


class _ScalarGeometry:
    """One sample's anchors, attachments, measured lengths and pose bounds, in plain floats."""

    def __init__(self, robot: Robot, q: list[float], lengths: list[float]) -> None:
        trig = ((math.cos(q[4]), math.sin(q[4])), (math.cos(q[5]), math.sin(q[5])))
        anchors = []
        for (sx, sy), column, u in zip(robot.base_list, robot.angle_column_list, q[:4]):
            cos_t, sin_t = trig[column]
            anchors.append((sx - u * cos_t, sy + u * sin_t))
        self.cables = [(ax, ay, bx, by, m) for (ax, ay), (bx, by), m in zip(anchors, robot.attachments_list, lengths)]
        r = robot.platform_radius
        xs, ys = [a[0] for a in anchors], [a[1] for a in anchors]
        self.lo = [min(xs) - r, min(ys) - r, robot.phi_limits[0]]
        self.hi = [max(xs) + r, max(ys) + r, robot.phi_limits[1]]

    def normal_equations(self, pose):
        """Squared residual and (J^T J upper triangle a, b, c, d, e, f; J^T r) at `pose`."""
        x, y, phi = pose
        cos_p, sin_p = math.cos(phi), math.sin(phi)
        a = b = c = d = e = f = g0 = g1 = g2 = cost = 0.0
        for ax, ay, bx, by, measured in self.cables:
            rbx = cos_p * bx - sin_p * by
            rby = sin_p * bx + cos_p * by
            vx = ax - x - rbx
            vy = ay - y - rby
            length = math.sqrt(vx * vx + vy * vy)
            inv = 1.0 / length if length > 0.0 else math.inf
            jx, jy, jp = -vx * inv, -vy * inv, (rby * vx - rbx * vy) * inv
            res = length - measured
            a += jx * jx
            b += jx * jy
            c += jx * jp
            d += jy * jy
            e += jy * jp
            f += jp * jp
            g0 += jx * res
            g1 += jy * res
            g2 += jp * res
            cost += res * res
        return cost, (a, b, c, d, e, f, g0, g1, g2)
