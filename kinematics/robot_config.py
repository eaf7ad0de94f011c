"""The robot description (`configs/robot/*.yaml`): geometry, limits, encoder calibration.

Lengths are metres and angles degrees in the file (keys say `_m` and `_deg`); the loaded
config keeps the file's units, and `Robot` converts angles to radians once.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from kinematics import yamlconfig as cfg
from kinematics.noise import TIMING_S
from kinematics.yamlconfig import ConfigError, Section, load_yaml

STAY_CABLES = ("alpha", "beta")
ANCHORS = (1, 2, 3, 4)
MIN_ATTACHMENT_SPACING_M = 1e-3
# What a squad on two neighbouring stay cables of a bridge can span, in metres: bounds 15 to 40
# times the published robot's, which a file written in centimetres or millimetres still exceeds.
MAX_BASE_M = 10.0  # each stay cable's base point from the origin of {g}
MAX_PLATFORM_M = 2.0  # each attachment point from the platform's origin
MAX_CABLE_M = 100.0  # the longest driving cable, and the longest anchor travel
MAX_CABLE_SLACK = 10.0  # the longest cable at most this many times the longest the geometry can need
REACH_GRID = 33  # samples of each of u and the inclination when bounding how close two anchors can come
UNITS = "lengths are metres: is the file in centimetres or millimetres?"


def _known_anchors(anchors: tuple[int, ...]) -> str | None:
    if not anchors or any(a not in ANCHORS for a in anchors):
        return f"expected anchor numbers from {list(ANCHORS)}, got {list(anchors)}"
    return None


@dataclass(frozen=True)
class StayCable:
    """One stay cable: its base point in {g} and the anchors that ride it."""

    base_m: tuple[float, float] = cfg.array((2,))
    anchors: tuple[int, ...] = cfg.int_list(check=_known_anchors)


def _nonzero(scales: tuple[float, ...]) -> str | None:
    return None if all(scales) else f"expected non-zero scales, got {list(scales)}"


@dataclass(frozen=True)
class EncoderScale:
    """Ticks-to-metres calibration of one kind of encoder, per anchor 1..4."""

    ticks_per_m: tuple[float, float, float, float] = cfg.array((4,), check=_nonzero)
    offset_ticks: tuple[float, float, float, float] = cfg.array((4,))


@dataclass(frozen=True)
class Encoders:
    winch: EncoderScale = cfg.section(EncoderScale)
    wheel: EncoderScale = cfg.section(EncoderScale)
    inclinometer_offset_deg: tuple[float, float] = cfg.array((2,))


@dataclass(frozen=True)
class Nominal:
    """A reference configuration (u1..u4, alpha, beta), e.g. the published one."""

    u_m: tuple[float, float, float, float] = cfg.array((4,))
    alpha_deg: float = cfg.number()
    beta_deg: float = cfg.number()


@dataclass(frozen=True)
class Noise:
    """One standard deviation of each sensor's reading (what the estimator's acceptance test
    and the pose covariance rest on)."""

    length_mm: float = cfg.number(positive=True)
    anchor_mm: float = cfg.number(positive=True)
    inclination_deg: float = cfg.number(positive=True)
    timing_ms: float = cfg.number(minimum=0.0, default=TIMING_S * 1e3)


def _each_anchor_once(cables: dict[str, StayCable]) -> str | None:
    seen = sorted(a for cable in cables.values() for a in cable.anchors)
    if seen != list(ANCHORS):
        return f"each of the anchors {list(ANCHORS)} must ride exactly one stay cable, got {seen}"
    return None


def _holds_the_platform(points: tuple[tuple[float, float], ...]) -> str | None:
    """Why B_1..B_4 cannot hold the platform (coincident or collinear points); None where they can."""
    array = np.asarray(points, dtype=float)
    for i in range(4):
        for j in range(i + 1, 4):
            if np.linalg.norm(array[i] - array[j]) < MIN_ATTACHMENT_SPACING_M:
                return (
                    f"B_{i + 1} and B_{j + 1} coincide (closer than {MIN_ATTACHMENT_SPACING_M} m); "
                    "expected four distinct attachment points"
                )
    spread = np.linalg.svd(array - array.mean(axis=0), compute_uv=False)
    if spread[1] < MIN_ATTACHMENT_SPACING_M * 1e-3 * max(spread[0], 1.0):
        return "attachment points are collinear; the platform's rotation could not be controlled"
    return None


@dataclass(frozen=True)
class RobotConfig:
    """A robot file, one field per key; the limits are kept flat (`key` names them in the file)."""

    name: str = cfg.string()
    stay_cables: dict[str, StayCable] = cfg.sections(StayCable, STAY_CABLES, check=_each_anchor_once)
    attachments_m: tuple[tuple[float, float], ...] = cfg.array((4, 2), check=_holds_the_platform)
    cable_length_m: tuple[float, float] = cfg.interval(low=0.0)
    u_m: tuple[float, float] = cfg.interval(low=0.0, key="configuration_limits.u_m")
    alpha_deg: tuple[float, float] = cfg.interval(low=0.0, high=90.0, key="configuration_limits.alpha_deg")
    beta_deg: tuple[float, float] = cfg.interval(low=0.0, high=90.0, key="configuration_limits.beta_deg")
    phi_deg: tuple[float, float] = cfg.interval(low=-180.0, high=180.0, key="pose_limits.phi_deg")
    platform_mass_kg: float = cfg.number(positive=True)
    encoders: Encoders = cfg.section(Encoders)
    nominal: Nominal | None = cfg.section(Nominal, default=None)
    noise: Noise | None = cfg.section(Noise, default=None)  # None: the encoders' quantisation (Robot.noise)

    def content(self) -> dict:
        """Everything that affects kinematics and calibration (the name does not, nor the noise
        model: a network trained for a robot serves it whatever its sensors' noise)."""
        data = asdict(self)
        del data["name"], data["noise"]
        return data

    @property
    def content_hash(self) -> str:
        """sha256 of the canonical JSON of `content()`: independent of YAML layout and key order."""
        text = json.dumps(self.content(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


def load_robot_config(path: str | Path) -> RobotConfig:
    """Read and validate a robot YAML file."""
    return parse_robot_config(load_yaml(path))


def parse_robot_config(root: Section) -> RobotConfig:
    config = cfg.read(RobotConfig, root)
    _check_sizes(root, config)
    _check_reach(root, config)
    if config.nominal is not None:
        _check_nominal(root.section("nominal"), config.nominal, config)
    return config


def _check_nominal(section: Section, nominal: Nominal, config: RobotConfig) -> None:
    """The nominal configuration must lie within the configuration limits."""
    u, (lo, hi) = nominal.u_m, config.u_m
    if min(u) < lo or max(u) > hi:
        raise section.error("u_m", f"expected values within configuration_limits.u_m {[lo, hi]}, got {list(u)}")
    for key, (lo, hi) in (("alpha_deg", config.alpha_deg), ("beta_deg", config.beta_deg)):
        angle = getattr(nominal, key)
        if not lo <= angle <= hi:
            raise section.error(key, f"expected a value within configuration_limits.{key} [{lo}, {hi}], got {angle}")


def _check_sizes(root: Section, config: RobotConfig) -> None:
    """Refuse lengths beyond what a squad on a bridge's stay cables spans, naming each one (a
    file in centimetres or millimetres has them all 100 or 1000 times too large)."""
    found = [(key, size, bound, what) for key, size, bound, what in _sizes(config) if size > bound]
    if found:
        key, size, bound, what = found[0]
        also = f" (also too large: {', '.join(k for k, *_ in found[1:])})" if len(found) > 1 else ""
        raise root.error(
            key, f"{what} is {size:g} m, more than the {bound:g} m a squad on a bridge's stay cables spans{also}; {UNITS}"
        )


def _sizes(config: RobotConfig) -> list[tuple[str, float, float, str]]:
    """(key, length in metres, its bound, what it is) of each length of the file that has a bound."""
    sizes = [
        (f"stay_cables.{name}.base_m", float(np.hypot(*cable.base_m)), MAX_BASE_M, "the base point's distance from the origin")
        for name, cable in config.stay_cables.items()
    ]
    farthest = float(np.max(np.hypot(*np.asarray(config.attachments_m).T)))
    return [
        *sizes,
        ("attachments_m", farthest, MAX_PLATFORM_M, "the farthest attachment point's distance from the platform's origin"),
        ("cable_length_m", config.cable_length_m[1], MAX_CABLE_M, "the longest cable"),
        ("configuration_limits.u_m", config.u_m[1], MAX_CABLE_M, "the longest anchor travel"),
    ]


def _check_reach(root: Section, config: RobotConfig) -> None:
    """The cable length limits must fit the geometry: some configuration within the limits lets
    the cables reach the platform from both stay cables, and no cable is far longer than any the
    geometry can need."""
    low, high = config.cable_length_m
    longest = _longest_cable_m(config)
    need = f"the longest cable the geometry can need ({longest:.3g} m: the anchors' extent over configuration_limits and the platform)"
    if low >= longest:
        raise root.error("cable_length_m", f"the shortest cable {low:g} m is no shorter than {need}")
    if high > MAX_CABLE_SLACK * longest:
        raise root.error("cable_length_m", f"the longest cable {high:g} m is more than {MAX_CABLE_SLACK:g} times {need}; {UNITS}")
    gap, span = _anchor_gap_m(config), 2 * high + _closest_attachments_m(config)
    if gap > span:
        raise root.error(
            "cable_length_m",
            f"cables of at most {high:g} m cannot hold the platform: over configuration_limits the anchors of the two stay "
            f"cables stay at least {gap:.3g} m apart, and two cables and the platform span at most {span:.3g} m; "
            "check stay_cables.*.base_m, the limits and the units (metres)",
        )


def _inclination_deg(config: RobotConfig, name: str) -> tuple[float, float]:
    return config.alpha_deg if name == "alpha" else config.beta_deg


def _anchor_region(config: RobotConfig, name: str, samples: int) -> np.ndarray:
    """Positions A(u, theta) of an anchor on stay cable `name` over a grid of the configuration
    limits, (samples**2, 2); with 2 samples, the corners, which bound the region (on [0, 90] deg
    both coordinates are monotonic in u and theta)."""
    low, high = np.radians(_inclination_deg(config, name))
    u, theta = np.meshgrid(np.linspace(*config.u_m, samples), np.linspace(low, high, samples))
    x, y = config.stay_cables[name].base_m
    return np.stack([x - u * np.cos(theta), y + u * np.sin(theta)], axis=-1).reshape(-1, 2)


def _longest_cable_m(config: RobotConfig) -> float:
    """An upper bound on any cable length within the pose bounds: the diagonal of the anchors'
    bounding box grown by twice the platform radius (the pose bounds' margin and the platform)."""
    corners = np.concatenate([_anchor_region(config, name, 2) for name in STAY_CABLES])
    radius = float(np.max(np.hypot(*np.asarray(config.attachments_m).T)))
    width, height = np.ptp(corners, axis=0) + 4 * radius
    return float(np.hypot(width, height))


def _anchor_gap_m(config: RobotConfig) -> float:
    """A lower bound on how close an anchor on the alpha stay cable can come to one on the beta
    stay cable over the configuration limits: the exact distance to beta's region from a grid over
    alpha's, less the grid's spacing (a distance moves no faster than the point)."""
    closest = float(np.min(_distance_to_region(config, "beta", _anchor_region(config, "alpha", REACH_GRID))))
    return max(0.0, closest - _grid_spacing_m(config, "alpha"))


def _grid_spacing_m(config: RobotConfig, name: str) -> float:
    """How far a point of a stay cable's anchor region can be from the nearest grid point."""
    (u_lo, u_hi), (lo, hi) = config.u_m, _inclination_deg(config, name)
    return ((u_hi - u_lo) + u_hi * np.radians(hi - lo)) / (2 * (REACH_GRID - 1))


def _distance_to_region(config: RobotConfig, name: str, points: np.ndarray) -> np.ndarray:
    """Distance of each point (N, 2) to the anchor region of stay cable `name` (an annular sector):
    radial where the point lies within its inclinations, else to the nearer of its two edges."""
    v = points - np.asarray(config.stay_cables[name].base_m)
    (u_lo, u_hi), (lo, hi) = config.u_m, np.radians(_inclination_deg(config, name))
    r = np.hypot(v[:, 0], v[:, 1])
    angle = np.arctan2(v[:, 1], -v[:, 0])
    radial = np.maximum(np.maximum(u_lo - r, r - u_hi), 0.0)
    edges = np.minimum(_distance_to_edge(v, lo, u_lo, u_hi), _distance_to_edge(v, hi, u_lo, u_hi))
    return np.where((angle >= lo) & (angle <= hi), radial, edges)


def _distance_to_edge(v: np.ndarray, theta: float, u_lo: float, u_hi: float) -> np.ndarray:
    """Distance of each vector from a base point (N, 2) to the segment u (-cos theta, sin theta), u in [u_lo, u_hi]."""
    direction = np.array([-np.cos(theta), np.sin(theta)])
    nearest = np.clip(v @ direction, u_lo, u_hi)[:, None] * direction
    return np.hypot(*(v - nearest).T)


def _closest_attachments_m(config: RobotConfig) -> float:
    """The shortest distance between attachment points of cables from different stay cables."""
    points = np.asarray(config.attachments_m)
    alpha, beta = (np.asarray(config.stay_cables[name].anchors) - 1 for name in STAY_CABLES)
    return float(np.min(np.linalg.norm(points[alpha][:, None] - points[beta][None], axis=-1)))


__all__ = ["ConfigError", "RobotConfig", "load_robot_config", "parse_robot_config"]
