"""Dataset recipes (`configs/dataset/*.yaml`): which robot, which configurations, how poses are
sampled inside the workspace, how the samples are split, and the seed."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

from kinematics.robot import Robot
from kinematics.yamlconfig import ConfigError, Section, load_yaml

SPLITS = ("train", "val", "test")
MAX_SAMPLES = 50_000_000  # synthetic samples a build may make (about 6 GB of columns); also caps each count
MAX_CONFIGURATIONS = 1_000_000
MIN_GRID_STEP_M = 0.001
MIN_GRID_STEP_DEG = 0.1


@dataclass(frozen=True)
class Configurations:
    """`nominal`: the robot's nominal configuration only; `random`: `count` configurations with
    each u_i offset uniformly within `u_offset_m` of nominal and alpha, beta uniform in range."""

    kind: str
    count: int = 1
    u_offset_m: tuple[float, float] = (0.0, 0.0)
    alpha_deg: tuple[float, float] = (0.0, 0.0)
    beta_deg: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class Poses:
    """`grid`: every pose of the step lattice inside the workspace (`limit` > 0 draws that many
    of them); `random`: `per_configuration` uniform poses inside each configuration's workspace."""

    kind: str
    min_tension_factor: float
    min_cable_m: float
    step_m: float = 0.0
    step_deg: float = 0.0
    limit: int = 0
    per_configuration: int = 0


@dataclass(frozen=True)
class Split:
    """Fractions for train, val, test; `group` says what may not straddle splits."""

    fractions: tuple[float, float, float]
    group: str


@dataclass(frozen=True)
class Recipe:
    name: str
    robot_path: Path
    seed: int
    configurations: Configurations
    poses: Poses
    split: Split

    def content(self) -> dict:
        """What identifies the recipe's output (the robot by its content hash, not its path)."""
        data = asdict(self)
        data["robot_path"] = None
        data["robot_hash"] = self.robot().content_hash
        return data

    @property
    def content_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.content(), sort_keys=True).encode()).hexdigest()

    def robot(self) -> Robot:
        return Robot.from_yaml(self.robot_path)


def load_recipe(path: str | Path) -> Recipe:
    """Read and validate a recipe; the robot path is relative to the recipe file."""
    path = Path(path)
    root = load_yaml(path)
    root.check_keys({"name", "robot", "seed", "configurations", "poses", "split"})
    robot_path = (path.parent / root.string("robot")).resolve()
    if not robot_path.is_file():
        raise root.error("robot", f"no robot file at {robot_path}")
    seed = root.number("seed")
    if seed != int(seed) or seed < 0:
        raise root.error("seed", f"expected a non-negative integer, got {seed}")
    recipe = Recipe(root.string("name"), robot_path, int(seed), _configurations(root.section("configurations")),
                    _poses(root.section("poses")), _split(root.section("split")))
    if recipe.configurations.kind == "random" and recipe.poses.kind == "random":
        total = recipe.configurations.count * recipe.poses.per_configuration
        if total > MAX_SAMPLES:
            raise root.error("poses", f"configurations.count x poses.per_configuration is {total:,} samples, "
                                      f"at most {MAX_SAMPLES:,} fit in one build")
    recipe.robot()
    return recipe


def _configurations(section: Section) -> Configurations:
    kind = section.choice("kind", ("nominal", "random"))
    if kind == "nominal":
        section.check_keys({"kind"})
        return Configurations(kind)
    section.check_keys({"kind", "count", "u_offset_m", "alpha_deg", "beta_deg"})
    u = tuple(section.array("u_offset_m", (2,)).tolist())
    if u[0] > u[1]:
        raise section.error("u_offset_m", f"expected [min, max] with min <= max, got {list(u)}")
    return Configurations(kind, section.count("count", maximum=MAX_CONFIGURATIONS), u,
                          section.interval("alpha_deg", low=0.0, high=90.0), section.interval("beta_deg", low=0.0, high=90.0))


def _poses(section: Section) -> Poses:
    kind = section.choice("kind", ("grid", "random"))
    common = {"kind", "min_tension_factor", "min_cable_m"}
    if kind == "grid":
        section.check_keys(common | {"step_m", "step_deg"}, {"limit"})
        extra = {"step_m": _at_least(section, "step_m", MIN_GRID_STEP_M),
                 "step_deg": _at_least(section, "step_deg", MIN_GRID_STEP_DEG),
                 "limit": section.count("limit", maximum=MAX_SAMPLES) if section.has("limit") else 0}
    else:
        section.check_keys(common | {"per_configuration"})
        extra = {"per_configuration": section.count("per_configuration", maximum=MAX_SAMPLES)}
    tf = section.number("min_tension_factor")
    if not 0.0 <= tf < 1.0:
        raise section.error("min_tension_factor", f"expected a value in [0, 1), got {tf}")
    cable = section.number("min_cable_m")
    if cable < 0:
        raise section.error("min_cable_m", f"expected a non-negative length, got {cable}")
    return Poses(kind, tf, cable, **extra)


def _at_least(section: Section, key: str, smallest: float) -> float:
    value = section.number(key, positive=True)
    if value < smallest:
        raise section.error(key, f"expected at least {smallest} (a finer grid holds more poses than a build can), got {value}")
    return value


def _split(section: Section) -> Split:
    section.check_keys({"fractions", "group"})
    fractions = section.array("fractions", (3,))
    if (fractions < 0).any() or abs(fractions.sum() - 1.0) > 1e-9:
        raise section.error("fractions", f"expected three non-negative fractions summing to 1, got {fractions.tolist()}")
    return Split(tuple(fractions.tolist()), section.choice("group", ("sample", "configuration")))


__all__ = ["ConfigError", "Recipe", "SPLITS", "load_recipe"]
