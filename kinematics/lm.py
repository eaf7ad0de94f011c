"""Vectorised least-squares iterations for FK over batches (numpy): Levenberg-Marquardt within
pose bounds, undamped Gauss-Newton, and the verdict rules both share with the scalar twin.

Arrays here are component-major: poses and bounds (3, N), per-cable values (4, N), so each
numpy operation runs over long contiguous rows (short inner axes are several times slower).
"""

from __future__ import annotations

import numpy as np

from kinematics.robot import Robot, length_jacobian

EPS = np.finfo(float).eps
STEP_TOL = 1e-12
LAMBDA_START = 1e-5
LAMBDA_MAX = 1e12
SINGULAR_TOL = 1e-8
# Relative length error that rounding in the geometry (anchors, rotation, norm) can leave.
ROUNDING = 64.0 * EPS

CONVERGED, NOT_CONVERGED, SINGULAR, LEFT_WORKSPACE, INVALID_INPUT = range(5)


def levenberg_marquardt(robot: Robot, lengths, anchors, initial, lo, hi, max_iter: int):
    """Marquardt-scaled LM from `initial` (3, N), each iterate clipped to [lo, hi]; samples
    stop when a step no longer moves them (stationary), when the lengths (4, N) are matched to
    rounding, or at max_iter. `anchors` come from `Robot.anchor_xy`. Returns final iterates
    (3, N), iteration counts, the stationary mask, and the squared residual (N,) and normal
    equations (9, N) at the final iterates."""
    x = np.clip(initial, lo, hi)
    n = x.shape[1]
    stationary = np.zeros(n, dtype=bool)
    iterations = np.zeros(n, dtype=np.int64)
    cost, normal = evaluate(robot, x, anchors, lengths)
    out_cost, out_normal = cost.copy(), normal.copy()
    # Per-sample state of the samples still iterating (sample axis last); compacted whenever some finish.
    state = [np.arange(n), x.copy(), lengths, *anchors, lo, hi, cost, normal, cost_floor(lengths), np.full(n, LAMBDA_START)]
    for _ in range(max_iter):
        idx, xa, la, ax, ay, loa, hia, cost, normal, floor, lam = state
        if not idx.size:
            break
        candidate = np.clip(xa - solve(normal, lam, free_variables(xa, loa, hia, normal[6:])), loa, hia)
        cost_c, normal_c = evaluate(robot, candidate, (ax, ay), la)
        better = cost_c < cost
        moved = np.abs(candidate - xa)
        small = (moved[0] <= STEP_TOL) & (moved[1] <= STEP_TOL) & (moved[2] <= STEP_TOL)
        done = (small & (~better | (lam <= 1.0))) | (np.minimum(cost_c, cost) <= floor)
        if not better.all():
            worse = ~better
            for new, old in ((candidate, xa), (cost_c, cost), (normal_c, normal)):
                np.copyto(new, old, where=worse)
        state[1], state[7], state[8] = candidate, cost_c, normal_c
        state[-1] = np.where(better, np.maximum(lam * 0.1, EPS), lam * 10.0)
        iterations[idx] += 1
        done |= state[-1] > LAMBDA_MAX
        if done.any():
            rows = idx[done]
            x[:, rows], out_cost[rows], out_normal[:, rows] = candidate[:, done], cost_c[done], normal_c[:, done]
            stationary[rows] = True
            state = [a[..., ~done] for a in state]
    idx, xa, cost, normal = state[0], state[1], state[7], state[8]
    if idx.size == n:
        return xa, iterations, stationary, cost, normal
    x[:, idx], out_cost[idx], out_normal[:, idx] = xa, cost, normal
    return x, iterations, stationary, out_cost, out_normal


def gauss_newton(robot: Robot, lengths, anchors, initial, max_iter: int):
    """Undamped, unbounded Gauss-Newton (the published baseline) from `initial` (3, N); stops
    when a step is below STEP_TOL (stationary) or not finite (singular normal equations)."""
    x = initial.copy()
    stationary = np.zeros(x.shape[1], dtype=bool)
    iterations = np.zeros(x.shape[1], dtype=np.int64)
    active = np.arange(x.shape[1])
    ax, ay = anchors
    for _ in range(max_iter):
        if not active.size:
            break
        with np.errstate(over="ignore", invalid="ignore"):
            step = solve(evaluate(robot, x[:, active], (ax[:, active], ay[:, active]), lengths[:, active])[1], 0.0, None)
        moved = x[:, active] - step
        blown = ~np.all(np.isfinite(moved), axis=0)
        x[:, active[~blown]] = moved[:, ~blown]
        iterations[active] += 1
        small = np.all(np.abs(step) <= STEP_TOL, axis=0)
        stationary[active[small]] = True
        active = active[~(small | blown)]
    return x, iterations, stationary


def verdicts(robot: Robot, x, cost, normal, stationary, lo, hi, residual_tol: float, *, bounded: bool):
    """Verdict codes and RMS residuals from final iterates (3, N) of valid samples, with their
    squared residuals and normal equations (as `evaluate` returns them).

    CONVERGED: stationary, RMS residual <= residual_tol, Jacobian of full rank. SINGULAR
    overrides everything: the lengths do not pin the pose down. LEFT_WORKSPACE: a bounded
    solve stuck on the bounds with a residual, or an unbounded one that ended outside them.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        residual = np.sqrt(cost / 4.0)
        singular = ~(smallest_scaled_eigenvalue(normal, robot.platform_radius) >= SINGULAR_TOL)
        matched = stationary & (residual <= residual_tol)
    verdict = np.full(x.shape[1], NOT_CONVERGED, dtype=np.int8)
    verdict[matched] = CONVERGED
    if bounded:
        verdict[stationary & ~matched & np.any((x <= lo) | (x >= hi), axis=0)] = LEFT_WORKSPACE
    else:
        verdict[np.any((x < lo) | (x > hi), axis=0)] = LEFT_WORKSPACE
    verdict[singular] = SINGULAR
    return verdict, residual


def evaluate(robot: Robot, poses, anchors, lengths):
    """Squared residual ||l(k) - l_measured||^2 (N,) and the normal equations (9, N): J^T J's
    upper triangle a, b, c, d, e, f and the gradient J^T r, at poses (3, N)."""
    model, jx, jy, jp = length_jacobian(*robot.cable_vectors(poses, anchors))
    r = model - lengths
    return _dot(r, r), np.stack([*_gram(jx, jy, jp), _dot(jx, r), _dot(jy, r), _dot(jp, r)])


def cost_floor(lengths: np.ndarray) -> np.ndarray:
    """Squared residual below which the lengths (4, N) are matched to rounding error."""
    return 4.0 * (ROUNDING * np.max(lengths, axis=0)) ** 2


def free_variables(x, lo, hi, gradient):
    """(3, N) masks, 0 where a variable sits on a bound and descent would push it out: those
    are held fixed, so the step solves the reduced problem (projected Newton)."""
    g = np.stack(gradient)
    return np.where(((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0)), 0.0, 1.0)


def solve(normal, lam, free) -> np.ndarray:
    """Step d of (J^T J + lam diag(J^T J)) d = J^T r over the free variables (all when `free`
    is None), by a closed-form 3x3 solve, (3, N)."""
    a, b, c, d, e, f, g0, g1, g2 = normal
    damp = 1.0 + lam
    a, d, f = a * damp, d * damp, f * damp
    if free is not None:
        fx, fy, fp = free
        b, c, e = b * fx * fy, c * fx * fp, e * fy * fp
        g0, g1, g2 = g0 * fx, g1 * fy, g2 * fp
    ca, cb, cc = d * f - e * e, c * e - b * f, b * e - c * d
    cd, ce, cf = a * f - c * c, b * c - a * e, a * d - b * b
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        inv_det = 1.0 / (a * ca + b * cb + c * cc)
        return np.stack(
            [
                (ca * g0 + cb * g1 + cc * g2) * inv_det,
                (cb * g0 + cd * g1 + ce * g2) * inv_det,
                (cc * g0 + ce * g1 + cf * g2) * inv_det,
            ]
        )


def smallest_scaled_eigenvalue(normal, radius: float) -> np.ndarray:
    """Smallest eigenvalue of J^T J with the phi column in metres of platform radius, so all
    three columns are dimensionless; its square root is J's smallest singular value."""
    a, b, c, d, e, f = normal[:6]
    return symmetric3_min_eigenvalue(a, b, c / radius, d, e / radius, f / radius**2)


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
    return _dot(jx, jx), _dot(jx, jy), _dot(jx, jp), _dot(jy, jy), _dot(jy, jp), _dot(jp, jp)


def _dot(u, v):
    """Per-sample dot products over the cables of two (4, N) arrays."""
    return np.einsum("ij,ij->j", u, v)
