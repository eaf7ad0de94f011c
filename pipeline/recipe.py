"""Dataset recipes (`configs/dataset/*.yaml`): which robot, which configurations, how poses are
sampled inside the workspace, how the samples are split, and the seed."""

from __future__ import annotations

import enum
import functools
import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kinematics import yamlconfig as cfg
from kinematics.robot import Robot
from kinematics.yamlconfig import ConfigError, Section, load_yaml

MAX_SAMPLES = 50_000_000  # synthetic samples a build may make (about 6 GB of columns); also caps each count
MAX_CONFIGURATIONS = 1_000_000
MIN_GRID_STEP_M = 0.001
MIN_GRID_STEP_DEG = 0.1
CONFIGURATION_KINDS = ("nominal", "random")
POSE_KINDS = ("grid", "random")
WRENCH_CLOSURE, CABLE_LIMITS = REGIONS = ("wrench-closure", "cable-limits")
DEFAULT_REGION = ((WRENCH_CLOSURE, 1.0),)  # left out of a recipe's content, so recipes without `region` keep their ids
SHARE_SUM_TOLERANCE = 1e-9
FINER = "(a finer grid holds more poses than a build can)"


class Stream(enum.IntEnum):
    """The random streams drawn from a recipe's seed, as `np.random.default_rng([seed, stream, ...])`. The numbers are
    part of every dataset id (the same inputs give the same id): never renumber one."""

    CONFIGURATIONS = 1  # random configurations
    CONFIGURATION_SPLITS = 2  # configurations into splits (split group `configuration`)
    RANDOM_POSES = 3  # poses of one random shard, and their splits (with the shard index)
    GRID = 4  # the grid poses kept under `limit`, and their splits
    FIELD = 5  # field samples kept under `max_field`, and the split of each log
    PAPER_TEXT = 6  # the splits of paper text samples


@dataclass(frozen=True)
class Configurations:
    """`nominal`: the robot's nominal configuration only; `random`: `count` configurations with
    each u_i offset uniformly within `u_offset_m` of nominal and alpha, beta uniform in range."""

    kind: str = cfg.choice(*CONFIGURATION_KINDS)
    count: int = cfg.count(maximum=MAX_CONFIGURATIONS)
    u_offset_m: tuple[float, float] = cfg.interval(strict=False)
    alpha_deg: tuple[float, float] = cfg.interval(low=0.0, high=90.0)
    beta_deg: tuple[float, float] = cfg.interval(low=0.0, high=90.0)


NOMINAL_ONLY = {"count": 1, "u_offset_m": (0.0, 0.0), "alpha_deg": (0.0, 0.0), "beta_deg": (0.0, 0.0)}


def _configurations(section: Section) -> Configurations:
    """`nominal` takes no key but its kind."""
    if section.choice("kind", CONFIGURATION_KINDS) == "nominal":
        return cfg.read(Configurations, section, given=NOMINAL_ONLY)
    return cfg.read(Configurations, section)


@dataclass(frozen=True, kw_only=True)
class Poses:
    """`grid`: every pose of the step lattice inside the region (`limit` > 0 draws that many
    of them); `random`: `per_configuration` uniform poses inside each configuration's region.
    `region`: (name, share) pairs in REGIONS order, shares summing to 1 (docs/dataset-format.md)."""

    kind: str = cfg.choice(*POSE_KINDS)
    min_tension_factor: float = cfg.number(minimum=0.0, below=1.0)
    min_cable_m: float = cfg.number(minimum=0.0, expected="a non-negative length")
    step_m: float = cfg.number(positive=True, minimum=MIN_GRID_STEP_M, expected=f"at least {MIN_GRID_STEP_M} {FINER}")
    step_deg: float = cfg.number(positive=True, minimum=MIN_GRID_STEP_DEG, expected=f"at least {MIN_GRID_STEP_DEG} {FINER}")
    limit: int = cfg.count(maximum=MAX_SAMPLES, default=0)
    per_configuration: int = cfg.count(maximum=MAX_SAMPLES)
    region: tuple[tuple[str, float], ...] = DEFAULT_REGION

    @property
    def shares(self) -> np.ndarray:
        """The region's shares, in the order of `region`."""
        return np.array([share for _, share in self.region])


NOT_OF_KIND: dict[str, dict[str, Any]] = {
    "grid": {"per_configuration": 0},
    "random": {"step_m": 0.0, "step_deg": 0.0, "limit": 0},
}
REGION_EXPECTED = f"a region ({', '.join(REGIONS)}) or a mapping of regions to shares summing to 1"


def _poses(section: Section) -> Poses:
    """Each kind takes its own keys; the others' fields are 0. `region` is a name or a mapping, a
    shape the field kinds do not read, so it is read here and handed to the rest as given."""
    kind = section.choice("kind", POSE_KINDS)
    region = _region(section) if section.has("region") else DEFAULT_REGION
    rest = Section({k: v for k, v in section.data.items() if k != "region"}, section.source, section.path)
    poses = cfg.read(Poses, rest, given=NOT_OF_KIND[kind] | {"region": region})
    if kind == "grid" and len(region) > 1 and not poses.limit:
        raise section.error("limit", "a grid that mixes regions draws `limit` poses by their shares: give limit > 0")
    return poses


def _region(section: Section) -> tuple[tuple[str, float], ...]:
    """`region: cable-limits` or `region: {wrench-closure: 0.7, cable-limits: 0.3}`, as (name, share)
    pairs in REGIONS order without the zero shares."""
    value = section.data["region"]
    if isinstance(value, str):
        return ((section.choice("region", REGIONS), 1.0),)
    if not isinstance(value, dict) or not value:
        raise section.error(
            "region", f"expected {REGION_EXPECTED}, got {'an empty mapping' if value == {} else type(value).__name__}"
        )
    mix = section.section("region")
    mix.check_keys(set(), set(REGIONS))
    shares = {name: mix.number(name) for name in REGIONS if mix.has(name)}
    for name, share in shares.items():
        if not 0.0 <= share <= 1.0:
            raise mix.error(name, f"expected a share in [0, 1], got {share}")
    if abs(sum(shares.values()) - 1.0) > SHARE_SUM_TOLERANCE:
        raise section.error("region", f"expected shares summing to 1, got {sum(shares.values()):g} ({shares})")
    return tuple((name, share) for name, share in shares.items() if share > 0)


def _fractions(fractions: tuple[float, float, float]) -> str | None:
    values = np.asarray(fractions)
    if (values < 0).any() or abs(values.sum() - 1.0) > 1e-9:
        return f"expected three non-negative fractions summing to 1, got {list(fractions)}"
    return None


@dataclass(frozen=True)
class Split:
    """Fractions for train, validation, test; `group` says what may not straddle splits."""

    fractions: tuple[float, float, float] = cfg.array((3,), check=_fractions)
    group: str = cfg.choice("sample", "configuration")


def _robot_file(path: Path) -> str | None:
    return None if path.is_file() else f"no robot file at {path}"


@dataclass(frozen=True)
class Recipe:
    name: str = cfg.string()
    robot_path: Path = cfg.config_file("robot", key="robot", check=_robot_file)
    seed: int = cfg.count(minimum=0, expected="a non-negative integer")
    configurations: Configurations = cfg.section(Configurations, reader=_configurations)
    poses: Poses = cfg.section(Poses, reader=_poses)
    split: Split = cfg.section(Split)

    def content(self) -> dict:
        """What identifies the recipe's output (the robot by its content hash, not its path)."""
        data = asdict(self)
        data["robot_path"] = None
        if self.poses.region == DEFAULT_REGION:
            del data["poses"]["region"]
        data["robot_hash"] = self.robot().content_hash
        return data

    @property
    def content_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.content(), sort_keys=True).encode()).hexdigest()

    def robot(self) -> Robot:
        """The recipe's robot, read and validated once per recipe however many build steps ask for it."""
        return self._robot

    @functools.cached_property
    def _robot(self) -> Robot:
        return Robot.from_yaml(self.robot_path)


def load_recipe(path: str | Path) -> Recipe:
    """Read and validate a recipe; the robot path is relative to the recipe file."""
    root = load_yaml(path)
    recipe = cfg.read(Recipe, root)
    if recipe.configurations.kind == "random" and recipe.poses.kind == "random":
        total = recipe.configurations.count * recipe.poses.per_configuration
        if total > MAX_SAMPLES:
            raise root.error(
                "poses",
                f"configurations.count x poses.per_configuration is {total:,} samples, at most {MAX_SAMPLES:,} fit in one build",
            )
    _check_travel(root, recipe)
    return recipe


def _check_travel(root: Section, recipe: Recipe) -> None:
    """An anchor offset range wider than the anchors can travel is a unit mistake (cm for m), not a
    recipe: building it would pile the configurations up at the limits."""
    low, high = recipe.robot().u_limits
    offsets = recipe.configurations.u_offset_m
    if offsets[1] - offsets[0] > high - low:
        raise root.error(
            "configurations",
            f"u_offset_m {list(offsets)} spans {offsets[1] - offsets[0]:g} m, more than the {high - low:g} m an anchor of "
            f"this robot can travel ({low:g} to {high:g} m): is it in centimetres?",
        )


__all__ = ["ConfigError", "Recipe", "Stream", "load_recipe"]
