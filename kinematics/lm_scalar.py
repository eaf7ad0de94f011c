"""Scalar twin of `kinematics.lm.levenberg_marquardt` for one sample, in plain floats.

At N = 1 numpy's per-call overhead dominates, and the control loop solves one sample per
tick, so this runs the same iteration and verdict rules with `math` (tests hold the two equal).
"""

from __future__ import annotations

import math

from kinematics.lm import (
    CONVERGED,
    EPS,
    INVALID_INPUT,
    LAMBDA_MAX,
    LAMBDA_START,
    LEFT_WORKSPACE,
    NOT_CONVERGED,
    ROUNDING,
    SINGULAR,
    SINGULAR_TOL,
    STEP_TOL,
)
from kinematics.robot import Robot


def levenberg_marquardt_one(
    robot: Robot, lengths, config, initial, residual_tol: float, max_iter: int, geometry: Geometry | None = None
):
    """One sample, arrays (4,), (6,), (3,): returns (final iterate [x, y, phi], RMS residual, iterations, verdict code).
    `geometry` is the sample's `Geometry` where the caller has it already."""
    l, q, x = lengths.tolist(), config.tolist(), initial.tolist()
    if not valid_inputs(robot, l, q, x):
        return [math.nan, math.nan, math.nan], math.nan, 0, INVALID_INPUT
    return iterate(robot, geometry or Geometry(robot, q, l), x, residual_tol, max_iter)


def valid_inputs(robot: Robot, lengths: list[float], config: list[float], start: list[float]) -> bool:
    """Whether a start is finite and the lengths and configuration within the robot's accepted ranges."""
    finite = start[0] - start[0] == 0.0 and start[1] - start[1] == 0.0 and start[2] - start[2] == 0.0  # NaN and inf fail
    lmin, lmax = robot.accepted_lengths
    l0, l1, l2, l3 = lengths
    in_limits = lmin <= l0 <= lmax and lmin <= l1 <= lmax and lmin <= l2 <= lmax and lmin <= l3 <= lmax
    return finite and in_limits and valid_config(robot, config)


def iterate(robot: Robot, geometry: Geometry, x: list[float], residual_tol: float, max_iter: int):
    """LM from the start `x` on one sample's valid inputs: as `levenberg_marquardt_one` returns."""
    lo, hi = geometry.lo, geometry.hi
    (x_lo, y_lo, p_lo), (x_hi, y_hi, p_hi) = lo, hi
    x = [min(max(x[0], x_lo), x_hi), min(max(x[1], y_lo), y_hi), min(max(x[2], p_lo), p_hi)]
    cost, normal = geometry.normal_equations(x)
    floor = 4.0 * (ROUNDING * max(geometry.lengths)) ** 2
    lam = LAMBDA_START
    stationary = False
    iterations = 0
    while iterations < max_iter:
        iterations += 1
        x0, x1, x2 = x
        inside = x_lo < x0 < x_hi and y_lo < x1 < y_hi and p_lo < x2 < p_hi
        s0, s1, s2 = solve(normal, lam, ALL_FREE if inside else free_variables(x, lo, hi, normal[6:]))
        if s0 - s0 == 0.0 and s1 - s1 == 0.0 and s2 - s2 == 0.0:  # all finite
            c0, c1, c2 = x0 - s0, x1 - s1, x2 - s2
            if not (x_lo < c0 < x_hi and y_lo < c1 < y_hi and p_lo < c2 < p_hi):
                c0, c1, c2 = min(max(c0, x_lo), x_hi), min(max(c1, y_lo), y_hi), min(max(c2, p_lo), p_hi)
            candidate = [c0, c1, c2]
            cost_c, normal_c = geometry.normal_equations(candidate)
            better = cost_c < cost
            small = abs(c0 - x0) <= STEP_TOL and abs(c1 - x1) <= STEP_TOL and abs(c2 - x2) <= STEP_TOL
        else:
            better = small = False
            cost_c = math.inf
        done = (small and (not better or lam <= 1.0)) or min(cost_c, cost) <= floor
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
    s = 1.0 / robot.platform_radius
    if not min_eigenvalue(a, b, c * s, d, e * s, f * s * s) >= SINGULAR_TOL:
        verdict = SINGULAR
    elif stationary and residual <= residual_tol:
        verdict = CONVERGED
    elif stationary and on_bound(x, lo, hi):
        verdict = LEFT_WORKSPACE
    else:
        verdict = NOT_CONVERGED
    return x, residual, iterations, verdict


ALL_FREE = (1.0, 1.0, 1.0)


def on_bound(x, lo, hi) -> bool:
    """Whether any coordinate is on or beyond its bound."""
    return not (lo[0] < x[0] < hi[0] and lo[1] < x[1] < hi[1] and lo[2] < x[2] < hi[2])


def free_variables(x, lo, hi, gradient):
    """Scalar twin of `kinematics.lm.free_variables`."""
    return [0.0 if (v <= p and g > 0) or (v >= u and g < 0) else 1.0 for v, p, u, g in zip(x, lo, hi, gradient)]


def solve(normal, lam, free):
    """Scalar twin of `kinematics.lm.solve`."""
    a, b, c, d, e, f, g0, g1, g2 = normal
    fx, fy, fp = free
    damp = 1.0 + lam
    a, d, f = a * damp, d * damp, f * damp
    b, c, e = b * fx * fy, c * fx * fp, e * fy * fp
    g0, g1, g2 = g0 * fx, g1 * fy, g2 * fp
    ca, cb, cc = d * f - e * e, c * e - b * f, b * e - c * d
    cd, ce, cf = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * ca + b * cb + c * cc
    if det == 0.0 or not math.isfinite(det):
        return (math.nan, math.nan, math.nan)
    return ((ca * g0 + cb * g1 + cc * g2) / det, (cb * g0 + cd * g1 + ce * g2) / det, (cc * g0 + ce * g1 + cf * g2) / det)


def min_eigenvalue(a, b, c, d, e, f) -> float:
    """Scalar twin of `kinematics.lm.symmetric3_min_eigenvalue`."""
    q = (a + d + f) / 3.0
    p1 = b * b + c * c + e * e
    p = math.sqrt(((a - q) ** 2 + (d - q) ** 2 + (f - q) ** 2 + 2.0 * p1) / 6.0)
    if not p > 0:
        return q
    ba, bd, bf, bb, bc, be = (a - q) / p, (d - q) / p, (f - q) / p, b / p, c / p, e / p
    half_det = (ba * (bd * bf - be * be) - bb * (bb * bf - be * bc) + bc * (bb * be - bd * bc)) / 2.0
    return q + 2.0 * p * math.cos(math.acos(min(max(half_det, -1.0), 1.0)) / 3.0 + 2.0 * math.pi / 3.0)


def valid_config(robot: Robot, q: list[float]) -> bool:
    """Scalar twin of `Robot.valid_configurations` (NaN fails every comparison)."""
    (ulo, uhi), (alo, ahi), (blo, bhi) = robot.accepted_u, robot.accepted_alpha, robot.accepted_beta
    u0, u1, u2, u3, alpha, beta = q
    in_u = ulo <= u0 <= uhi and ulo <= u1 <= uhi and ulo <= u2 <= uhi and ulo <= u3 <= uhi
    return in_u and alo <= alpha <= ahi and blo <= beta <= bhi


class Geometry:
    """One sample's anchors, attachments, measured lengths and pose bounds, in plain floats."""

    def __init__(self, robot: Robot, q: list[float], lengths: list[float]) -> None:
        trig = ((math.cos(q[4]), math.sin(q[4])), (math.cos(q[5]), math.sin(q[5])))
        xs, ys = [], []
        for (sx, sy), column, u in zip(robot.base_list, robot.angle_column_list, q):
            cos_t, sin_t = trig[column]
            xs.append(sx - u * cos_t)
            ys.append(sy + u * sin_t)
        self.cables = [(ax, ay, bx, by, m) for ax, ay, (bx, by), m in zip(xs, ys, robot.attachments_list, lengths)]
        self.columns = robot.angle_column_list
        self.lengths = lengths
        r = robot.platform_radius
        self.lo = [min(xs) - r, min(ys) - r, robot.phi_limits[0]]
        self.hi = [max(xs) + r, max(ys) + r, robot.phi_limits[1]]

    def normal_equations(self, pose):
        """Squared residual and (J^T J upper triangle a, b, c, d, e, f; J^T r) at `pose`."""
        x, y, phi = pose
        cos_p, sin_p = math.cos(phi), math.sin(phi)
        sqrt = math.sqrt
        a = b = c = d = e = f = g0 = g1 = g2 = cost = 0.0
        for ax, ay, bx, by, measured in self.cables:
            rbx = cos_p * bx - sin_p * by
            rby = sin_p * bx + cos_p * by
            vx = ax - x - rbx
            vy = ay - y - rby
            length = sqrt(vx * vx + vy * vy)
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
