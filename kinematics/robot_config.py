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


__all__ = ["ConfigError", "RobotConfig", "load_robot_config", "parse_robot_config"]
