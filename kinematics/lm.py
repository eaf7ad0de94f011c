"""Vectorised least-squares iterations for FK over batches (numpy): Levenberg-Marquardt within
pose bounds, undamped Gauss-Newton, and the verdict rules both share with the scalar twin."""

from __future__ import annotations

import numpy as np

from kinematics.robot import Robot, length_jacobian

EPS = np.finfo(float).eps
STEP_TOL = 1e-12
LAMBDA_START = 1e-3
LAMBDA_MAX = 1e12
SINGULAR_TOL = 1e-8

CONVERGED, NOT_CONVERGED, SINGULAR, LEFT_WORKSPACE, INVALID_INPUT = range(5)


def levenberg_marquardt(robot: Robot, lengths, configs, initial, lo, hi, max_iter: int):
    """Marquardt-scaled LM from `initial`, each iterate clipped to [lo, hi]; samples stop when a
    step no longer moves them (stationary), when the lengths are matched to rounding, or at
    max_iter. Returns final iterates (N, 3), iteration counts and the stationary mask."""
    x = np.clip(initial, lo, hi)
    stationary = np.zeros(len(x), dtype=bool)
    iterations = np.zeros(len(x), dtype=np.int64)
    idx = np.arange(len(x))
    xa, la, ca, loa, hia = x.copy(), lengths, configs, lo, hi
    r, jx, jy, jp = residuals(robot, xa, ca, la)
    cost = np.sum(r * r, axis=1)
    floor = cost_floor(la)
    lam = np.full(len(idx), LAMBDA_START)
    for _ in range(max_iter):
        if not idx.size:
            break
        candidate = np.clip(xa - solve_normal(jx, jy, jp, r, lam), loa, hia)
        rc, jxc, jyc, jpc = residuals(robot, candidate, ca, la)
        cost_c = np.sum(rc * rc, axis=1)
        better = cost_c < cost
        small = np.max(np.abs(candidate - xa), axis=1) <= STEP_TOL
        done = (small & (~better | (lam <= 1.0))) | (np.minimum(cost_c, cost) <= floor)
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
    return x, iterations, stationary


def gauss_newton(robot: Robot, lengths, configs, initial, max_iter: int):
    """Undamped, unbounded Gauss-Newton (the published baseline); stops when a step is below
    STEP_TOL (stationary) or not finite (singular normal equations)."""
    x = initial.copy()
    stationary = np.zeros(len(x), dtype=bool)
    iterations = np.zeros(len(x), dtype=np.int64)
    active = np.arange(len(x))
    for _ in range(max_iter):
        if not active.size:
            break
        with np.errstate(over="ignore", invalid="ignore"):
            r, jx, jy, jp = residuals(robot, x[active], configs[active], lengths[active])
            step = solve_normal(jx, jy, jp, r, 0.0)
        moved = x[active] - step
        blown = ~np.all(np.isfinite(moved), axis=1)
        x[active[~blown]] = moved[~blown]
        iterations[active] += 1
        small = np.max(np.abs(step), axis=1) <= STEP_TOL
        stationary[active[small]] = True
        active = active[~(small | blown)]
    return x, iterations, stationary


def verdicts(robot: Robot, x, lengths, configs, stationary, lo, hi, residual_tol: float, *, bounded: bool):
    """Verdict codes and RMS residuals from final iterates of valid samples.

    CONVERGED: stationary, RMS residual <= residual_tol, Jacobian of full rank (and, for the
    unbounded baseline, inside the bounds). SINGULAR overrides everything: the lengths do not
    pin the pose down. LEFT_WORKSPACE: a bounded solve stuck on the bounds with a residual, or
    an unbounded one that ended outside them.
    """
    r, jx, jy, jp = residuals(robot, x, configs, lengths)
    residual = np.sqrt(np.mean(r * r, axis=1))
    singular = ~(smallest_scaled_eigenvalue(jx, jy, jp, robot.platform_radius) >= SINGULAR_TOL)
    with np.errstate(invalid="ignore"):
        matched = stationary & (residual <= residual_tol)
    verdict = np.full(len(x), NOT_CONVERGED, dtype=np.int8)
    if bounded:
        verdict[matched] = CONVERGED
        verdict[stationary & ~matched & np.any((x <= lo) | (x >= hi), axis=1)] = LEFT_WORKSPACE
    else:
        verdict[matched] = CONVERGED
        verdict[np.any((x < lo) | (x > hi), axis=1)] = LEFT_WORKSPACE
    verdict[singular] = SINGULAR
    return verdict, residual


def residuals(robot: Robot, poses, configs, lengths):
    """Residuals l(k) - l_measured and the Jacobian columns, each (N, 4)."""
    model, jx, jy, jp = length_jacobian(*robot.cable_vectors(poses, configs))
    return model - lengths, jx, jy, jp


def cost_floor(lengths: np.ndarray) -> np.ndarray:
    """Squared residual below which the lengths are matched to rounding error."""
    return 4.0 * (8.0 * EPS * np.max(lengths, axis=-1)) ** 2


def solve_normal(jx, jy, jp, r, lam) -> np.ndarray:
    """Step d of (J^T J + lam diag(J^T J)) d = J^T r by a closed-form 3x3 solve, (N, 3)."""
    damp = 1.0 + lam
    a, b, c, d, e, f = _gram(jx, jy, jp)
    a, d, f = a * damp, d * damp, f * damp
    g0, g1, g2 = np.sum(jx * r, axis=1), np.sum(jy * r, axis=1), np.sum(jp * r, axis=1)
    ca, cb, cc = d * f - e * e, c * e - b * f, b * e - c * d
    cd, ce, cf = a * f - c * c, b * c - a * e, a * d - b * b
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        inv_det = 1.0 / (a * ca + b * cb + c * cc)
        return np.stack(
            [(ca * g0 + cb * g1 + cc * g2) * inv_det, (cb * g0 + cd * g1 + ce * g2) * inv_det,
             (cc * g0 + ce * g1 + cf * g2) * inv_det],
            axis=1,
        )


def smallest_scaled_eigenvalue(jx, jy, jp, radius: float) -> np.ndarray:
    """Smallest eigenvalue of J^T J with the phi column in metres of platform radius, so all
    three columns are dimensionless; its square root is J's smallest singular value."""
    a, b, c, d, e, f = _gram(jx, jy, jp / radius)
    return symmetric3_min_eigenvalue(a, b, c, d, e, f)


def symmetric3_min_eigenvalue(a, b, c, d, e, f):
    """Smallest eigenvalue of [[a, b, c], [b, d, e], [c, e, f]] in closed form (trigonometric)."""
    q = (a + d + f) / 3.0
    p1 = b * b + c * c + e * e
    p = np.sqrt(((a - q) ** 2 + (d - q) ** 2 + (f - q) ** 2 + 2.0 * p1) / 6.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        ba, bd, bf, bb, bc, be = (a - q) / p, (d - q) / p, (f - q) / p, b / p, c / p, e / p
        half_det = (ba * (bd * bf - be * be) - bb * (bb * bf - be * bc) + bc * (bb * be - bd * bc)) / 2.0
        angle = np.arccos(np.clip(half_det, -1.0, 1.0)) / 3.0
    return np.where(p > 0, q + 2.0 * p * np.cos(angle + 2.0 * np.pi / 3.0), q)


def _gram(jx, jy, jp):
    """Upper triangle (a, b, c, d, e, f) of J^T J."""
    return (np.sum(jx * jx, axis=1), np.sum(jx * jy, axis=1), np.sum(jx * jp, axis=1),
            np.sum(jy * jy, axis=1), np.sum(jy * jp, axis=1), np.sum(jp * jp, axis=1))
