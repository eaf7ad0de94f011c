"""Small recipes and recorded field logs for the pipeline tests."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import yaml

from kinematics.robot import Robot
from recorder.simulate import CLEAN, DEFAULT_RATES, Imperfections, Kind, make_truth, schedule
from tests.conftest import PAPER_YAML
from tests.recorder.helpers import record


def write_recipe(folder: Path, name: str = "small", **changes) -> Path:
    """A recipe small enough for a test: random configurations around the published one."""
    recipe = {
        "name": name, "robot": str(PAPER_YAML), "seed": 0,
        "configurations": {"kind": "random", "count": 40, "u_offset_m": [-0.25, 0.25], "alpha_deg": [28.0, 38.0],
                           "beta_deg": [40.0, 50.0]},
        "poses": {"kind": "random", "per_configuration": 25, "min_tension_factor": 0.05, "min_cable_m": 0.05},
        "split": {"fractions": [0.8, 0.1, 0.1], "group": "configuration"},
    }
    for key, value in changes.items():
        section, _, field = key.partition("__")
        if field:
            recipe[section][field] = value
        else:
            recipe[section] = value
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(recipe))
    return path


def record_run(folder: Path, trajectory: str, seconds: float, seed: int, tracker: bool = True,
               simulated_robot: Path = PAPER_YAML) -> Path:
    """A run recorded with the drawing's robot file, played by `simulated_robot` (the real one)
    with clean clocks and links and one tick of encoder noise."""
    robot = Robot.from_yaml(simulated_robot)
    rates = {**DEFAULT_RATES, Kind.TRACKER: DEFAULT_RATES[Kind.TRACKER] if tracker else 0.0}
    imperfect = Imperfections(**{**vars(CLEAN), "noise_ticks": 1.0})
    frames = schedule(robot, make_truth(robot, trajectory, seconds, seed), imperfect, rates, seed, time.time_ns())
    return record(folder, frames)[0]


@pytest.fixture(scope="session")
def field_logs(tmp_path_factory) -> dict[str, Path]:
    """Three short clean runs: two with the reference tracker, one without."""
    folder = tmp_path_factory.mktemp("logs")
    return {
        "walk": record_run(folder / "a", "walk", 2.0, 1),
        "zigzag": record_run(folder / "b", "zigzag", 2.0, 2),
        "untracked": record_run(folder / "c", "line", 1.0, 3, tracker=False),
    }
