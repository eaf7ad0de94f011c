"""A small training config and the `training` command in a subprocess, for the tests that train."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import yaml

BIN = Path(sys.executable).parent
SMALL_TRAIN = {
    "name": "small",
    "seed": 0,
    "model": {"hidden": [32, 32], "activation": "silu", "normalisation": "standard", "bias_init": 0.1},
    "optim": {"lr": 5e-3, "weight_decay": 0.0, "batch_size": 256, "loss": "mse", "schedule": "onecycle"},
    "trainer": {
        "max_epochs": 20,
        "max_minutes": 0,
        "accelerator": "cpu",
        "devices": 1,
        "num_nodes": 1,
        "strategy": "auto",
        "logger": "csv",
    },
}


def write_train_config(folder: Path, name: str = "small", **changes) -> Path:
    """SMALL_TRAIN with `section__field=value` changes."""
    config = {k: dict(v) if isinstance(v, dict) else v for k, v in SMALL_TRAIN.items()}
    for key, value in changes.items():
        section, _, field = key.partition("__")
        config[section][field] = value
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def training(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """The `training` console command in a subprocess."""
    return subprocess.run([str(BIN / "training"), *map(str, args)], capture_output=True, text=True, timeout=timeout)


def add_quick_version(registry: Path, seed: int) -> str:
    """A real network trained in a second (testkit.quick_model) written into `registry` under its version, without
    the training package: for tests that need versions to move aliases between."""
    from kinematics.robot import Robot
    from testkit import quick_model
    from tests.conftest import PAPER_YAML

    robot = Robot.from_yaml(PAPER_YAML)
    state = quick_model.train(robot, hidden=(16,), samples=2000, steps=200, batch=256, seed=seed)
    folder = quick_model.write_artifact(registry / f"new-{seed}", state, "tanh", robot)
    version = json.loads((folder / "card.json").read_text())["version"]
    folder.rename(registry / version)
    return version
