"""The sensors' noise model, and what it says about a solved pose.

Four cable lengths fix three pose coordinates, so a least-squares solution leaves one degree of
freedom in the residual: at a stationary point r = l(k) - l_measured lies along the unit null
vector n of J^T (J = dl/dk, 4 x 3). With sensor noise of covariance S (4 x 4, in length space:
the winch encoders' own noise plus the anchor positions' and inclinations' noise carried
through the geometry), n^T r is normal with variance n^T S n, so

    T = (n^T r)^2 / (n^T S n)  ~  chi-square with 1 degree of freedom

is the acceptance test at a stated false-alarm rate, and the (unweighted) least-squares pose has
covariance A S A^T with A = (J^T J)^-1 J^T, to first order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist
from typing import TYPE_CHECKING

import numpy as np

from cablesquad.errors import UserError

if TYPE_CHECKING:
    from kinematics.lm_scalar import Geometry
    from kinematics.robot import Robot

FALSE_ALARM = 1e-4  # probability that a correct pose is refused: about one sample in 100 s at 100 Hz
TIMING_S = 5e-4  # how well a log's streams are aligned in time; about 0.3 ms was measured on loopback


@dataclass(frozen=True)
class NoiseModel:
    """One standard deviation of each sensor's reading: cable length and anchor position (m),
    stay cable inclination (rad), and of the alignment in time of a log's streams (s, used where
    readings are interpolated onto a common timeline); plus the acceptance test's false-alarm rate."""

    length_m: float
    anchor_m: float
    inclination_rad: float
    timing_s: float = TIMING_S
    false_alarm: float = FALSE_ALARM

    def __post_init__(self) -> None:
        for name in ("length_m", "anchor_m", "inclination_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise UserError(f"noise model: {name} must be a positive finite number, got {value}")
        if not (math.isfinite(self.timing_s) and self.timing_s >= 0):
            raise UserError(f"noise model: timing_s must be a finite number >= 0, got {self.timing_s}")
        if not (0 < self.false_alarm < 0.5):
            raise UserError(f"noise model: false_alarm must lie in (0, 0.5), got {self.false_alarm}")

    @property
    def threshold(self) -> float:
        """The largest T accepted: the chi-square(1) quantile at 1 - false_alarm."""
        return NormalDist().inv_cdf(1.0 - self.false_alarm / 2.0) ** 2

    def input_std(self) -> np.ndarray:
        """One standard deviation of each estimator input (10,), in the order of `kinematics.names.INPUTS`:
        four lengths, four anchor positions (m), two inclinations (rad)."""
        return np.array([self.length_m] * 4 + [self.anchor_m] * 4 + [self.inclination_rad] * 2)

    def with_changes(self, **changes: float | None) -> NoiseModel:
        """A copy with the given fields replaced (command-line overrides); None keeps a field."""
        values = {k: getattr(self, k) for k in ("length_m", "anchor_m", "inclination_rad", "timing_s", "false_alarm")}
        return NoiseModel(**(values | {k: v for k, v in changes.items() if v is not None}))


def resolution_noise(ticks_per_m: float, microdegree: float = 1e-6) -> tuple[float, float]:
    """The quantisation noise (1 sigma) of an encoder with `ticks_per_m` and of an inclinometer
    reporting whole micro-degrees: one step over sqrt(12)."""
    return 1.0 / (abs(ticks_per_m) * math.sqrt(12.0)), math.radians(microdegree) / math.sqrt(12.0)


def assess(
    robot: Robot, poses: np.ndarray, lengths: np.ndarray, configs: np.ndarray, noise: NoiseModel, spread: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """T (N,), the pose covariance (N, 3, 3) and the tension factor (N,; <= 0 outside the
    wrench-closure workspace, from the same null vector) of solved `poses` (N, 3) for measured `lengths`
    (N, 4) at `configs` (N, 6). `spread` (N, 10) is a further standard deviation of each input
    (l1..l4, u1..u4 in m, alpha, beta in rad) on top of the noise model, e.g. from interpolating
    a reading in time. NaN poses give T = inf and a NaN covariance."""
    poses = np.asarray(poses, dtype=float)
    configs = np.asarray(configs, dtype=float)
    vx, vy, rbx, rby = robot.cable_vectors(poses.T, robot.anchor_xy(configs))
    with np.errstate(invalid="ignore", divide="ignore"):
        model = np.sqrt(vx * vx + vy * vy)
        jx, jy, jp = -vx / model, -vy / model, (rby * vx - rbx * vy) / model
        theta = configs[:, 4:6].T[robot.angle_column]
        cos_t, sin_t = np.cos(theta), np.sin(theta)
        du = (-vx * cos_t + vy * sin_t) / model
        dtheta = configs[:, :4].T * (vx * sin_t + vy * cos_t) / model
    sigma_l, sigma_u = np.full((4, len(poses)), noise.length_m), np.full((4, len(poses)), noise.anchor_m)
    sigma_angle = np.full((2, len(poses)), noise.inclination_rad)
    if spread is not None:
        spread = np.asarray(spread, dtype=float).T
        sigma_l, sigma_u = np.hypot(sigma_l, spread[:4]), np.hypot(sigma_u, spread[4:8])
        sigma_angle = np.hypot(sigma_angle, spread[8:10])
    diagonal = sigma_l**2 + (du * sigma_u) ** 2
    stays = [np.where((robot.angle_column == column)[:, None], dtheta * sigma_angle[column], 0.0) for column in (0, 1)]
    n = _null_vectors(jx, jy, jp)
    residual = model - np.asarray(lengths, dtype=float).T
    with np.errstate(invalid="ignore", divide="ignore"):
        variance = np.sum(n * n * diagonal, axis=0) + sum(np.sum(n * g, axis=0) ** 2 for g in stays)
        statistic = np.sum(n * residual, axis=0) ** 2 / variance
    normal = _symmetric(jx, jy, jp, 1.0)  # J^T J
    middle = _symmetric(jx, jy, jp, diagonal)  # J^T diag(S) J
    for g in stays:
        jg = (np.sum(jx * g, axis=0), np.sum(jy * g, axis=0), np.sum(jp * g, axis=0))
        middle += np.stack([jg[a] * jg[b] for a, b in UPPER])
    with np.errstate(invalid="ignore", divide="ignore"):
        covariance = _full(_sandwich(_inverse_upper(normal), middle))
    with np.errstate(invalid="ignore", divide="ignore"):
        largest, smallest = np.max(n, axis=0), np.min(n, axis=0)
        tension = np.where(-smallest > largest, largest / smallest, smallest / largest)
    return np.where(np.isfinite(statistic), statistic, np.inf), covariance, tension


def _null_vectors(jx: np.ndarray, jy: np.ndarray, jp: np.ndarray) -> np.ndarray:
    """The unit vector n (4, N) with J^T n = 0, from the signed 3 x 3 minors of J^T."""
    minors = []
    for i in range(4):
        a, b, c = (k for k in range(4) if k != i)
        det = (
            jx[a] * (jy[b] * jp[c] - jy[c] * jp[b])
            - jx[b] * (jy[a] * jp[c] - jy[c] * jp[a])
            + jx[c] * (jy[a] * jp[b] - jy[b] * jp[a])
        )
        minors.append(det if i % 2 == 0 else -det)
    n = np.stack(minors)
    with np.errstate(invalid="ignore", divide="ignore"):
        return n / np.sqrt(np.sum(n * n, axis=0))


UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # a, b, c, d, e, f of a symmetric 3 x 3 matrix


def _symmetric(jx: np.ndarray, jy: np.ndarray, jp: np.ndarray, weight: np.ndarray | float) -> np.ndarray:
    """The upper triangle (6, N) of J^T W J for per-cable weights W (4, N) or a scalar."""
    rows = (jx, jy, jp)
    return np.stack([np.sum(rows[a] * weight * rows[b], axis=0) for a, b in UPPER])


def _inverse_upper(m: np.ndarray) -> np.ndarray:
    """The upper triangle (6, N) of the inverses of symmetric 3 x 3 matrices given by theirs,
    by cofactors (NaN or inf where singular)."""
    a, b, c, d, e, f = m
    ca, cb, cc = d * f - e * e, c * e - b * f, b * e - c * d
    cd, ce, cf = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * ca + b * cb + c * cc
    return np.stack([ca, cb, cc, cd, ce, cf]) / det


def _sandwich(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    """The upper triangle (6, N) of A M A for symmetric A and M given by theirs (6, N), entry by
    entry (batched 3 x 3 matmul is several times slower at this size)."""
    full_a, full_m = _entries(a), _entries(m)
    left = [[sum(full_a[i][k] * full_m[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    return np.stack([sum(left[i][k] * full_a[k][j] for k in range(3)) for i, j in UPPER])


def _entries(upper: np.ndarray) -> list[list[np.ndarray]]:
    a, b, c, d, e, f = upper
    return [[a, b, c], [b, d, e], [c, e, f]]


def _full(upper: np.ndarray) -> np.ndarray:
    """Symmetric matrices (N, 3, 3) from their upper triangles (6, N)."""
    a, b, c, d, e, f = upper
    return np.stack([np.stack([a, b, c], -1), np.stack([b, d, e], -1), np.stack([c, e, f], -1)], -2)


def assess_one(
    geometry: Geometry, q: list[float], pose: list[float], noise: NoiseModel, spread: list[float] | None = None
) -> tuple[float, list[list[float]], float]:
    """Scalar twin of `assess` for one sample (the control loop's path, where numpy's per-call
    cost would dominate): T, the 3 x 3 pose covariance and the tension factor, in plain floats."""
    x, y, phi = pose
    cos_p, sin_p = math.cos(phi), math.sin(phi)
    trig = ((math.cos(q[4]), math.sin(q[4])), (math.cos(q[5]), math.sin(q[5])))
    length_var, anchor_var, inclination_var = noise.length_m**2, noise.anchor_m**2, noise.inclination_rad**2
    sa = [inclination_var, inclination_var]
    if spread is not None:
        sa = [inclination_var + spread[8] * spread[8], inclination_var + spread[9] * spread[9]]
    j, res, diag, grad = [], [], [], []
    a = b = c = d = e = f = 0.0  # J^T J
    pa = pb = pc = pd = pe = pf = 0.0  # J^T diag(S) J
    tilt = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]  # per stay cable column: J^T g, g the lengths' derivative by its inclination
    for i in range(4):
        ax, ay, bx, by, measured = geometry.cables[i]
        column = geometry.columns[i]
        rbx = cos_p * bx - sin_p * by
        rby = sin_p * bx + cos_p * by
        vx, vy = ax - x - rbx, ay - y - rby
        length = math.sqrt(vx * vx + vy * vy)
        cos_t, sin_t = trig[column]
        jx, jy, jp = -vx / length, -vy / length, (rby * vx - rbx * vy) / length
        du = (-vx * cos_t + vy * sin_t) / length
        gi = q[i] * (vx * sin_t + vy * cos_t) / length
        w = length_var + du * du * anchor_var
        if spread is not None:
            w += spread[i] * spread[i] + du * du * spread[4 + i] * spread[4 + i]
        t = tilt[column]
        t[0], t[1], t[2] = t[0] + jx * gi, t[1] + jy * gi, t[2] + jp * gi
        j.append((jx, jy, jp))
        res.append(length - measured)
        diag.append(w)
        grad.append(gi)
        a, b, c, d, e, f = a + jx * jx, b + jx * jy, c + jx * jp, d + jy * jy, e + jy * jp, f + jp * jp
        pa, pb, pc = pa + w * jx * jx, pb + w * jx * jy, pc + w * jx * jp
        pd, pe, pf = pd + w * jy * jy, pe + w * jy * jp, pf + w * jp * jp
    n = _null_vector_one(j)
    variance = n[0] * n[0] * diag[0] + n[1] * n[1] * diag[1] + n[2] * n[2] * diag[2] + n[3] * n[3] * diag[3]
    along = [0.0, 0.0]  # n . g per column
    for i in range(4):
        along[geometry.columns[i]] += n[i] * grad[i]
    for (g0, g1, g2), ng, s2 in zip(tilt, along, sa):
        variance += s2 * ng * ng
        pa, pb, pc = pa + s2 * g0 * g0, pb + s2 * g0 * g1, pc + s2 * g0 * g2
        pd, pe, pf = pd + s2 * g1 * g1, pe + s2 * g1 * g2, pf + s2 * g2 * g2
    nr = n[0] * res[0] + n[1] * res[1] + n[2] * res[2] + n[3] * res[3]
    statistic = nr * nr / variance if variance > 0.0 else math.inf
    covariance = _sandwich_one(_inverse3_one(((a, b, c), (b, d, e), (c, e, f))), (pa, pb, pc, pd, pe, pf))
    largest, smallest = max(n), min(n)
    tension = (largest / smallest if -smallest > largest else smallest / largest) if largest or smallest else math.nan
    return statistic if math.isfinite(statistic) else math.inf, covariance, tension


def _sandwich_one(inverse: list[list[float]], m: tuple[float, ...]) -> list[list[float]]:
    """Scalar twin of `_sandwich`: A M A for symmetric A (3 x 3) and M (upper triangle), unrolled."""
    (a0, a1, a2), (_, a4, a5), (_, _, a8) = inverse
    m0, m1, m2, m4, m5, m8 = m
    l00, l01, l02 = a0 * m0 + a1 * m1 + a2 * m2, a0 * m1 + a1 * m4 + a2 * m5, a0 * m2 + a1 * m5 + a2 * m8
    l10, l11, l12 = a1 * m0 + a4 * m1 + a5 * m2, a1 * m1 + a4 * m4 + a5 * m5, a1 * m2 + a4 * m5 + a5 * m8
    l20, l21, l22 = a2 * m0 + a5 * m1 + a8 * m2, a2 * m1 + a5 * m4 + a8 * m5, a2 * m2 + a5 * m5 + a8 * m8
    c00, c01, c02 = l00 * a0 + l01 * a1 + l02 * a2, l00 * a1 + l01 * a4 + l02 * a5, l00 * a2 + l01 * a5 + l02 * a8
    c11, c12 = l10 * a1 + l11 * a4 + l12 * a5, l10 * a2 + l11 * a5 + l12 * a8
    c22 = l20 * a2 + l21 * a5 + l22 * a8
    return [[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]]


def _null_vector_one(j: list[tuple[float, float, float]]) -> list[float]:
    """Scalar twin of `_null_vectors`: the unit n (4,) with J^T n = 0, from the signed 3 x 3 minors of J
    (each expanded along its x column over the 2 x 2 minors of the y and phi columns)."""
    (x0, y0, p0), (x1, y1, p1), (x2, y2, p2), (x3, y3, p3) = j
    m01, m02, m03 = y0 * p1 - y1 * p0, y0 * p2 - y2 * p0, y0 * p3 - y3 * p0
    m12, m13, m23 = y1 * p2 - y2 * p1, y1 * p3 - y3 * p1, y2 * p3 - y3 * p2
    n0 = x1 * m23 - x2 * m13 + x3 * m12
    n1 = -(x0 * m23 - x2 * m03 + x3 * m02)
    n2 = x0 * m13 - x1 * m03 + x3 * m01
    n3 = -(x0 * m12 - x1 * m02 + x2 * m01)
    norm = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
    return [n0 / norm, n1 / norm, n2 / norm, n3 / norm] if norm > 0.0 else [math.nan] * 4


def _inverse3_one(m: tuple[tuple[float, float, float], ...]) -> list[list[float]]:
    """Scalar twin of `_inverse_upper`, for a full 3 x 3 matrix."""
    (a, b, c), (_, d, e), (_, _, f) = m
    ca, cb, cc = d * f - e * e, c * e - b * f, b * e - c * d
    cd, ce, cf = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * ca + b * cb + c * cc
    if det == 0.0:
        return [[math.nan] * 3 for _ in range(3)]
    return [[ca / det, cb / det, cc / det], [cb / det, cd / det, ce / det], [cc / det, ce / det, cf / det]]
