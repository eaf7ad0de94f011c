"""Calibration: the robot file's geometry and encoder constants fitted to samples with reference poses.

The fit is a maximum a posteriori estimate: each parameter has a prior around the drawing (the
robot file) with a stated tolerance, the samples' residuals are weighted by their noise (the
sensors' noise model, or the printed digits of a text file), and what the data do not determine
stays at its prior instead of running off. A multi-start over the base points (the drawing may
be off by a metre there) finds the global fit. The fit is accepted only when its residuals are
consistent with the noise: a chi-square test at FALSE_ALARM.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass

import numpy as np
import yaml
from scipy.optimize import least_squares
from scipy.stats import chi2

from cablesquad.errors import UserError
from kinematics.robot import Robot
from kinematics.robot_config import EncoderScale, RobotConfig

GROUPS = {
    "base": ("alpha base x", "alpha base y", "beta base x", "beta base y"),
    "attachments": tuple(f"B{i} {c}" for i in range(1, 5) for c in "xy"),
    "offsets": tuple(f"l{i} offset" for i in range(1, 5)),
    "scales": tuple(f"l{i} scale" for i in range(1, 5)),
    "inclinometers": ("alpha inclinometer", "beta inclinometer"),
}
NAMES = tuple(itertools.chain(*GROUPS.values()))
GROUP_OF = [group for group, names in GROUPS.items() for _ in names]
# The drawing's tolerance (one standard deviation of the prior) and the resolution that matters, per group, in the
# parameter's own unit: m for geometry and offsets, the ratio of the true to the drawn metres per tick, rad.
PRIOR_STD = {"base": 1.0, "attachments": 0.1, "offsets": 0.005, "scales": 0.01, "inclinometers": math.radians(1.0)}
RESOLUTION = {"base": 1e-3, "attachments": 1e-3, "offsets": 1e-3, "scales": 1e-4, "inclinometers": math.radians(0.01)}
UNITS = {"base": "m", "attachments": "m", "offsets": "m", "scales": "", "inclinometers": "rad"}
FALSE_ALARM = 1e-3  # a correct calibration is refused this rarely
STARTS_M = (-0.7, 0.7)  # per base point coordinate: the multi-start grid around the drawing (the drawing is tried first)
PLAUSIBLE = 5.0  # the fit stays within this many prior standard deviations of the drawing: beyond lies no robot
SCREEN_ROWS = 200  # the multi-start screens each start on at most this many samples
SCREEN_EVALUATIONS = 30  # and this many evaluations
CORRELATED = 0.9  # a parameter left undetermined is explained by those it correlates with beyond this
ROUNDING = 64.0 * np.finfo(float).eps  # relative length error the geometry's rounding leaves
INPUT_COLUMNS = 13  # l1..l4, u1..u4, alpha, beta, x, y, phi
CHUNK = 1024  # samples whose residuals and Jacobian (or noise) are formed at once: the fit holds a chunk's, not the log's


@dataclass(frozen=True)
class Calibration:
    """The fitted robot, each parameter's drawing, value, posterior and prior standard deviation, the
    per-sample RMS residuals (m) before and after, and the acceptance test: T (the noise-weighted
    squared residual) against its chi-square threshold for `dof` degrees of freedom."""

    robot: RobotConfig
    drawing: np.ndarray
    parameters: np.ndarray
    std: np.ndarray
    prior_std: np.ndarray
    free: np.ndarray
    correlation: np.ndarray
    residual_before: np.ndarray
    residual_after: np.ndarray
    weighted_after: np.ndarray  # (N,) the noise-weighted squared residual per sample
    statistic: float
    dof: int
    threshold: float

    @property
    def accepted(self) -> bool:
        return self.statistic <= self.threshold

    @property
    def poorly_determined(self) -> list[str]:
        """Freed parameters whose posterior standard deviation exceeds the resolution that matters."""
        return [n for n, s, g, f in zip(NAMES, self.std, GROUP_OF, self.free) if f and not s <= RESOLUTION[g]]

    @property
    def at_prior(self) -> list[str]:
        """Freed parameters the data hardly informed: their posterior is at least half as wide as the prior."""
        return [n for n, s, p, f in zip(NAMES, self.std, self.prior_std, self.free) if f and s >= 0.5 * p]

    @property
    def moved(self) -> list[str]:
        """Parameters the data moved away from the drawing by more than three standard deviations."""
        return [n for n, d, v, s in zip(NAMES, self.drawing, self.parameters, self.std) if abs(v - d) > 3 * s]

    def partners(self, name: str) -> list[str]:
        """The parameters `name` is correlated with beyond CORRELATED: what the data cannot tell it from."""
        k = NAMES.index(name)
        return [n for j, n in enumerate(NAMES) if j != k and abs(self.correlation[k, j]) >= CORRELATED]


def parameters(config: RobotConfig) -> np.ndarray:
    """The 22 calibrated values of a config: base points, attachments, length offsets (m), scale ratios (1 for the
    file's own ticks per metre) and inclinometer offset corrections (0 for the file's own)."""
    offsets = [o / t for o, t in zip(config.encoders.winch.offset_ticks, config.encoders.winch.ticks_per_m)]
    return np.array(
        [
            *config.stay_cables["alpha"].base_m,
            *config.stay_cables["beta"].base_m,
            *np.ravel(config.attachments_m),
            *offsets,
            1.0,
            1.0,
            1.0,
            1.0,
            0.0,
            0.0,
        ]
    )


def with_parameters(config: RobotConfig, theta: np.ndarray) -> RobotConfig:
    """`config` with the values of `theta` in place: a scale ratio k makes ticks per metre t / k, an
    inclinometer correction d (rad) adds d to the offset."""
    cables = {
        name: dataclasses.replace(config.stay_cables[name], base_m=tuple(map(float, theta[2 * k : 2 * k + 2])))
        for k, name in enumerate(("alpha", "beta"))
    }
    ticks_per_m = [t / k for t, k in zip(config.encoders.winch.ticks_per_m, theta[16:20])]
    winch = EncoderScale(tuple(map(float, ticks_per_m)), tuple(float(d * t) for d, t in zip(theta[12:16], ticks_per_m)))
    inclinometers = tuple(float(o + math.degrees(d)) for o, d in zip(config.encoders.inclinometer_offset_deg, theta[20:22]))
    return dataclasses.replace(
        config,
        stay_cables=cables,
        attachments_m=tuple(tuple(map(float, p)) for p in theta[4:12].reshape(4, 2)),
        encoders=dataclasses.replace(config.encoders, winch=winch, inclinometer_offset_deg=inclinometers),
    )


def residuals(config: RobotConfig, theta: np.ndarray, q, lengths, poses) -> np.ndarray:
    """Model minus measurement per sample and cable (N, 4). Measured values are the recorded ones
    (converted with `config`'s constants); the model reads them with those in `theta`."""
    raw = lengths + parameters(config)[12:16]  # back to what the encoder read, in the file's metres
    return misfit(Robot(config).angle_column, theta, q, poses, raw)


def misfit(columns: np.ndarray, theta: np.ndarray, q: np.ndarray, poses: np.ndarray, raw: np.ndarray) -> np.ndarray:
    """The lengths the robot `theta` describes minus the encoders' readings `raw` (file metres) read with its
    scales and offsets, (N, 4): what the fit drives to the noise."""
    return model_lengths(columns, theta, q, poses) - (raw * theta[16:20] - theta[12:16])


def model_lengths(columns: np.ndarray, theta: np.ndarray, q: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """`Robot.inverse` (N, 4) of the robot `theta` describes, computed from `theta` directly (the fit
    evaluates it thousands of times); `columns` says which stay cable (0 alpha, 1 beta) each cable rides."""
    return _geometry(columns, theta, q, poses)[0]


def model_jacobian(columns: np.ndarray, theta: np.ndarray, q: np.ndarray, poses: np.ndarray, raw: np.ndarray) -> np.ndarray:
    """d misfit / d theta (N, 4, 22) of the misfit `model_lengths - (raw * scale - offset)`, analytically."""
    lengths, vx, vy, c, s, u, angles = _geometry(columns, theta, q, poses)
    ux, uy = (vx / lengths.T).T, (vy / lengths.T).T  # (N, 4): the unit cable vectors
    n = len(q)
    jac = np.zeros((n, 4, len(NAMES)))
    for cable, stay in enumerate(columns):
        jac[:, cable, 2 * stay], jac[:, cable, 2 * stay + 1] = ux[:, cable], uy[:, cable]
        jac[:, cable, 4 + 2 * cable] = -(c * ux[:, cable] + s * uy[:, cable])
        jac[:, cable, 5 + 2 * cable] = -(-s * ux[:, cable] + c * uy[:, cable])
        jac[:, cable, 12 + cable] = 1.0
        jac[:, cable, 16 + cable] = -raw[:, cable]
        along = u[cable] * (np.sin(angles[cable]) * ux[:, cable] + np.cos(angles[cable]) * uy[:, cable])
        jac[:, cable, 20 + stay] = -along
    return jac


def _geometry(columns: np.ndarray, theta: np.ndarray, q: np.ndarray, poses: np.ndarray):
    """Lengths (N, 4), cable vectors vx, vy (4, N), cos and sin of phi (N,), travels and inclinations (4, N)."""
    base = theta[0:4].reshape(2, 2)[columns]
    attachments = theta[4:12].reshape(4, 2)
    angles = (q[:, 4:6] - theta[20:22]).T[columns]
    u = q[:, :4].T
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    bx, by = attachments[:, :1], attachments[:, 1:]
    vx = base[:, :1] - u * np.cos(angles) - poses[:, 0] - (bx * c - by * s)
    vy = base[:, 1:] + u * np.sin(angles) - poses[:, 1] - (bx * s + by * c)
    return np.sqrt(vx * vx + vy * vy).T, vx, vy, c, s, u, angles


def residual_noise(config: RobotConfig, q, lengths, poses, input_std: np.ndarray) -> np.ndarray:
    """The standard deviation (N, 4) of each residual from the inputs' noise (N, 13) or (13,), carried
    through the geometry to first order (central differences), with the geometry's rounding as a floor;
    CHUNK samples at a time, so that the differences' temporaries are a chunk's."""
    robot = Robot(config)
    std = np.broadcast_to(np.asarray(input_std, dtype=float), (len(q), INPUT_COLUMNS))
    parts = [np.empty((0, 4))]
    for first in range(0, len(q), CHUNK):
        rows = slice(first, first + CHUNK)
        parts.append(_residual_noise(robot, q[rows], lengths[rows], poses[rows], std[rows]))
    return np.concatenate(parts)


def _residual_noise(robot: Robot, q, lengths, poses, std: np.ndarray) -> np.ndarray:
    variance = std[:, 0:4] ** 2 + (ROUNDING * np.abs(lengths)) ** 2
    inputs = np.column_stack([q, poses])
    for k in range(9):
        step = np.zeros(9)
        step[k] = 1e-6
        plus, minus = inputs + step, inputs - step
        slope = (robot.inverse(plus[:, 6:], plus[:, :6]) - robot.inverse(minus[:, 6:], minus[:, :6])) / 2e-6
        column = 4 + k  # u1..u4, alpha, beta, x, y, phi
        variance += (slope * std[:, column : column + 1]) ** 2
    return np.sqrt(variance)


def calibrate(
    config: RobotConfig,
    q: np.ndarray,
    lengths: np.ndarray,
    poses: np.ndarray,
    input_std: np.ndarray,
    groups: tuple[str, ...] = tuple(GROUPS),
    priors: dict[str, float] | None = None,
) -> Calibration:
    """The MAP fit of the parameters in `groups` (the rest held at `config`'s values) to samples
    (q (N, 6), recorded lengths (N, 4), reference poses (N, 3)) whose inputs have the standard
    deviations `input_std` ((N, 13) or (13,), SI, in the paper's column order). `priors` replaces
    some groups' tolerances (PRIOR_STD, in the parameters' units)."""
    if len(poses) < 8:
        raise UserError(f"calibration needs at least 8 samples with reference poses, got {len(poses)}")
    unknown = sorted(set(groups) - set(GROUPS))
    if unknown or not groups:
        raise UserError(f"calibration groups: choose from {', '.join(GROUPS)}, got {', '.join(unknown) or 'none'}")
    tolerance = PRIOR_STD | check_priors(priors or {})
    drawing = parameters(config)
    prior = np.array([tolerance[g] for g in GROUP_OF])
    free = np.array([g in groups for g in GROUP_OF])
    sigma = residual_noise(config, q, lengths, poses, input_std)

    columns = Robot(config).angle_column
    raw = lengths + drawing[12:16]

    lo, hi = drawing[free] - PLAUSIBLE * prior[free], drawing[free] + PLAUSIBLE * prior[free]

    def theta_of(x: np.ndarray) -> np.ndarray:
        theta = drawing.copy()
        theta[free] = x
        return theta

    def whitened(x: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The whitened misfit of `rows` (4 per sample) and its Jacobian in the freed values."""
        theta = theta_of(x)
        off = misfit(columns, theta, q[rows], poses[rows], raw[rows]) / sigma[rows]
        jac = model_jacobian(columns, theta, q[rows], poses[rows], raw[rows])[:, :, free] / sigma[rows][:, :, None]
        return off.ravel(), jac.reshape(-1, int(free.sum()))

    def compressed(x: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The fit's residuals and Jacobian at x (the misfit of `rows` and the prior terms) compressed to
        len(x) + 1 rows (`folded` chunk by chunk, then `unfolded`): scipy's trust-region steps and costs use
        them only through J^T J, J^T r and |r|, so they are the full problem's, while the memory is a chunk's."""
        triangle = np.column_stack([np.diag(1.0 / prior[free]), (x - drawing[free]) / prior[free]])
        for first in range(0, len(rows), CHUNK):
            triangle = folded(triangle, *whitened(x, rows[first : first + CHUNK]))
        return unfolded(triangle)

    def objective(rows: np.ndarray):
        """The compressed residuals and their Jacobian on `rows`, as functions of the freed values; scipy asks
        for the Jacobian at the point whose residuals it has just taken, so one compression serves both."""
        last: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

        def at(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            key = x.tobytes()
            if key not in last:
                last.clear()
                last[key] = compressed(x, rows)
            return last[key]

        return (lambda x: at(x)[0]), (lambda x: at(x)[1])

    def fit(start: np.ndarray, rows: np.ndarray, max_nfev: int | None = None):
        fun, jac = objective(rows)
        options = {"x_scale": prior[free], "max_nfev": max_nfev, "xtol": 1e-15, "ftol": 1e-15}
        return least_squares(fun, np.clip(start, lo, hi), jac=jac, bounds=(lo, hi), method="trf", **options)

    everything = np.arange(len(q))
    best = fit(drawing[free], everything)
    threshold = _threshold(sigma.size, int(free.sum()))
    if 2.0 * best.cost > threshold and "base" in groups:
        starts = _global_starts(free, q, lambda shift, rows: fit(drawing[free] + shift, rows, SCREEN_EVALUATIONS))
        best = min([best, *(fit(x, everything) for x in starts)], key=lambda f: f.cost)
    theta = theta_of(best.x)
    triangle = compressed(best.x, everything)[1][:-1]  # R, with R^T R = J^T J + the priors' precision
    covariance = np.zeros((len(NAMES), len(NAMES)))
    covariance[np.ix_(free, free)] = np.linalg.inv(triangle.T @ triangle)
    std = np.sqrt(np.diag(covariance))
    with np.errstate(invalid="ignore", divide="ignore"):
        correlation = np.nan_to_num(covariance / np.outer(std, std))
    after = residuals(config, theta, q, lengths, poses)
    weighted = np.sum((after / sigma) ** 2, axis=1)
    dof = max(sigma.size - int(free.sum()), 1)
    return Calibration(
        with_parameters(config, theta),
        drawing,
        theta,
        std,
        prior,
        free,
        correlation,
        np.sqrt(np.mean(residuals(config, drawing, q, lengths, poses) ** 2, axis=1)),
        np.sqrt(np.mean(after**2, axis=1)),
        weighted,
        float(weighted.sum()),
        dof,
        threshold,
    )


def folded(triangle: np.ndarray, residuals: np.ndarray, jacobian: np.ndarray) -> np.ndarray:
    """The triangle R of the QR of [J | r] (n + 1 columns) with more rows of `residuals` (m,) and `jacobian`
    (m, n) stacked under the rows it stands for."""
    return np.linalg.qr(np.vstack([triangle, np.column_stack([jacobian, residuals])]), mode="r")


def unfolded(triangle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The compressed residuals r~ = [Q^T r; |r - Q Q^T r|] (n + 1,) and Jacobian J~ = [R; 0] (n + 1, n) of a
    `folded` triangle: J~^T J~ = J^T J, J~^T r~ = J^T r and |r~| = |r|."""
    n = triangle.shape[1] - 1
    return np.append(triangle[:n, n], abs(triangle[n, n])), np.vstack([triangle[:n, :n], np.zeros((1, n))])


def check_priors(priors: dict[str, float]) -> dict[str, float]:
    """`priors` (group: standard deviation in the parameters' units), refused when a group is unknown or a
    tolerance is not a positive finite number."""
    for group, std in priors.items():
        if group not in GROUPS:
            raise UserError(f"calibration prior: unknown group {group!r}; choose from {', '.join(GROUPS)}")
        if not (math.isfinite(std) and std > 0):
            raise UserError(f"calibration prior of {group}: the tolerance must be a positive finite number, got {std}")
    return priors


def _threshold(residuals_n: int, free_n: int) -> float:
    """The largest accepted noise-weighted squared residual: the chi-square quantile at 1 - FALSE_ALARM."""
    return float(chi2.ppf(1.0 - FALSE_ALARM, max(residuals_n - free_n, 1)))


def _global_starts(free: np.ndarray, q: np.ndarray, screen) -> list[np.ndarray]:
    """Starts for the global fit: every base point moved over STARTS_M in x and y from the drawing, each
    screened by `screen(shift, rows)`, a short fit on a subsample; the end points of the best few."""
    rows = np.linspace(0, len(q) - 1, min(len(q), SCREEN_ROWS)).astype(int)
    base = np.flatnonzero(free[:4])
    found = []
    for offsets in itertools.product(STARTS_M, repeat=len(base)):
        shift = np.zeros(int(free.sum()))
        shift[: len(base)] = offsets
        result = screen(shift, rows)
        found.append((result.cost, result.x))
    found.sort(key=lambda item: item[0])
    return [x for _, x in found[:3]]


def robot_yaml(config: RobotConfig, provenance: list[str] | None = None) -> str:
    """A robot file for `config` (the same keys as configs/robot/*.yaml), with `provenance` as leading comments."""
    data = {
        "name": config.name,
        "stay_cables": {name: {"base_m": list(c.base_m), "anchors": list(c.anchors)} for name, c in config.stay_cables.items()},
        "attachments_m": [list(p) for p in config.attachments_m],
        "cable_length_m": list(config.cable_length_m),
        "configuration_limits": {"u_m": list(config.u_m), "alpha_deg": list(config.alpha_deg), "beta_deg": list(config.beta_deg)},
        "pose_limits": {"phi_deg": list(config.phi_deg)},
        "platform_mass_kg": config.platform_mass_kg,
        "encoders": {
            "winch": {
                "ticks_per_m": list(config.encoders.winch.ticks_per_m),
                "offset_ticks": list(config.encoders.winch.offset_ticks),
            },
            "wheel": {
                "ticks_per_m": list(config.encoders.wheel.ticks_per_m),
                "offset_ticks": list(config.encoders.wheel.offset_ticks),
            },
            "inclinometer_offset_deg": list(config.encoders.inclinometer_offset_deg),
        },
    }
    if config.nominal is not None:
        data["nominal"] = {
            "u_m": list(config.nominal.u_m),
            "alpha_deg": config.nominal.alpha_deg,
            "beta_deg": config.nominal.beta_deg,
        }
    if config.noise is not None:
        data["noise"] = dataclasses.asdict(config.noise)
    header = "".join(f"# {line}\n" for line in provenance or [])
    return header + yaml.safe_dump(data, sort_keys=False)


__all__ = ["GROUPS", "NAMES", "Calibration", "calibrate", "robot_yaml"]
