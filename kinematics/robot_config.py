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

from kinematics.yamlconfig import ConfigError, Section, load_yaml

STAY_CABLES = ("alpha", "beta")
ANCHORS = (1, 2, 3, 4)
MIN_ATTACHMENT_SPACING_M = 1e-3


@dataclass(frozen=True)
class StayCable:
    """One stay cable: its base point in {g} and the anchors that ride it."""

    base_m: tuple[float, float]
    anchors: tuple[int, ...]


@dataclass(frozen=True)
class EncoderScale:
    """Ticks-to-metres calibration of one kind of encoder, per anchor 1..4."""

    ticks_per_m: tuple[float, float, float, float]
    offset_ticks: tuple[float, float, float, float]


@dataclass(frozen=True)
class Encoders:
    winch: EncoderScale
    wheel: EncoderScale
    inclinometer_offset_deg: tuple[float, float]


@dataclass(frozen=True)
class Nominal:
    """A reference configuration (u1..u4, alpha, beta), e.g. the published one."""

    u_m: tuple[float, float, float, float]
    alpha_deg: float
    beta_deg: float


@dataclass(frozen=True)
class RobotConfig:
    name: str
    stay_cables: dict[str, StayCable]
    attachments_m: tuple[tuple[float, float], ...]
    cable_length_m: tuple[float, float]
    u_m: tuple[float, float]
    alpha_deg: tuple[float, float]
    beta_deg: tuple[float, float]
    phi_deg: tuple[float, float]
    platform_mass_kg: float
    encoders: Encoders
    nominal: Nominal | None

    def content(self) -> dict:
        """Everything that affects kinematics and calibration (the name does not)."""
        data = asdict(self)
        del data["name"]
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
    root.check_keys(
        {"name", "stay_cables", "attachments_m", "cable_length_m", "configuration_limits",
         "pose_limits", "platform_mass_kg", "encoders"},
        {"nominal"},
    )
    limits = root.section("configuration_limits")
    limits.check_keys({"u_m", "alpha_deg", "beta_deg"})
    poses = root.section("pose_limits")
    poses.check_keys({"phi_deg"})
    u_lim = limits.interval("u_m", low=0.0)
    alpha_lim = limits.interval("alpha_deg", low=0.0, high=90.0)
    beta_lim = limits.interval("beta_deg", low=0.0, high=90.0)
    config = RobotConfig(
        name=root.string("name"),
        stay_cables=_stay_cables(root.section("stay_cables")),
        attachments_m=_attachments(root),
        cable_length_m=root.interval("cable_length_m", low=0.0),
        u_m=u_lim,
        alpha_deg=alpha_lim,
        beta_deg=beta_lim,
        phi_deg=poses.interval("phi_deg", low=-180.0, high=180.0),
        platform_mass_kg=root.number("platform_mass_kg", positive=True),
        encoders=_encoders(root.section("encoders")),
        nominal=_nominal(root.section("nominal"), u_lim, alpha_lim, beta_lim) if root.has("nominal") else None,
    )
    return config


def _stay_cables(section: Section) -> dict[str, StayCable]:
    section.check_keys(set(STAY_CABLES))
    cables = {}
    seen: list[int] = []
    for name in STAY_CABLES:
        cable = section.section(name)
        cable.check_keys({"base_m", "anchors"})
        anchors = cable.int_list("anchors")
        if not anchors or any(a not in ANCHORS for a in anchors):
            raise cable.error("anchors", f"expected anchor numbers from {list(ANCHORS)}, got {anchors}")
        seen += anchors
        cables[name] = StayCable(tuple(cable.array("base_m", (2,)).tolist()), tuple(anchors))
    if sorted(seen) != list(ANCHORS):
        raise section.error("", f"each of the anchors {list(ANCHORS)} must ride exactly one stay cable, got {sorted(seen)}")
    return cables


def _attachments(root: Section) -> tuple[tuple[float, float], ...]:
    """B_1..B_4; refuse layouts that cannot hold the platform: coincident or collinear points."""
    points = root.array("attachments_m", (4, 2))
    for i in range(4):
        for j in range(i + 1, 4):
            if np.linalg.norm(points[i] - points[j]) < MIN_ATTACHMENT_SPACING_M:
                raise root.error(
                    "attachments_m",
                    f"B_{i + 1} and B_{j + 1} coincide (closer than {MIN_ATTACHMENT_SPACING_M} m); "
                    "expected four distinct attachment points",
                )
    centred = points - points.mean(axis=0)
    spread = np.linalg.svd(centred, compute_uv=False)
    if spread[1] < MIN_ATTACHMENT_SPACING_M * 1e-3 * max(spread[0], 1.0):
        raise root.error("attachments_m", "attachment points are collinear; the platform's rotation could not be controlled")
    return tuple(tuple(p) for p in points.tolist())


def _scale(section: Section) -> EncoderScale:
    section.check_keys({"ticks_per_m", "offset_ticks"})
    ticks = section.array("ticks_per_m", (4,))
    if np.any(ticks == 0):
        raise section.error("ticks_per_m", f"expected non-zero scales, got {ticks.tolist()}")
    return EncoderScale(tuple(ticks.tolist()), tuple(section.array("offset_ticks", (4,)).tolist()))


def _encoders(section: Section) -> Encoders:
    section.check_keys({"winch", "wheel", "inclinometer_offset_deg"})
    return Encoders(
        winch=_scale(section.section("winch")),
        wheel=_scale(section.section("wheel")),
        inclinometer_offset_deg=tuple(section.array("inclinometer_offset_deg", (2,)).tolist()),
    )


def _nominal(section: Section, u_lim, alpha_lim, beta_lim) -> Nominal:
    section.check_keys({"u_m", "alpha_deg", "beta_deg"})
    u = section.array("u_m", (4,))
    if np.any(u < u_lim[0]) or np.any(u > u_lim[1]):
        raise section.error("u_m", f"expected values within configuration_limits.u_m {list(u_lim)}, got {u.tolist()}")
    angles = {}
    for key, (lo, hi) in (("alpha_deg", alpha_lim), ("beta_deg", beta_lim)):
        angles[key] = section.number(key)
        if not lo <= angles[key] <= hi:
            raise section.error(key, f"expected a value within configuration_limits.{key} [{lo}, {hi}], got {angles[key]}")
    return Nominal(tuple(u.tolist()), angles["alpha_deg"], angles["beta_deg"])


__all__ = ["ConfigError", "RobotConfig", "load_robot_config", "parse_robot_config"]
