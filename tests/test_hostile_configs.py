"""Configs and recipes with wrong types and huge numbers: refused with the file and key before
anything is allocated or written (a typo must not ask for terabytes)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from kinematics.yamlconfig import ConfigError
from pipeline.recipe import load_recipe
from tests.pipeline.helpers import write_recipe
from tests.training.helpers import write_train_config
from training.config import load_train_config

BIN = Path(sys.executable).parent


@pytest.mark.parametrize(
    "change, words",
    [
        ({"configurations__count": 10**12}, "configurations.count: expected at most 1,000,000"),
        ({"poses__per_configuration": 10**9}, "poses.per_configuration: expected at most 50,000,000"),
        ({"configurations__count": 1_000_000, "poses__per_configuration": 1_000}, "1,000,000,000 samples"),
        ({"poses": {"kind": "grid", "step_m": 1e-9, "step_deg": 0.5, "min_tension_factor": 0.0, "min_cable_m": 0.0}}, "step_m"),
        (
            {"poses": {"kind": "grid", "step_m": 0.005, "step_deg": 1e-6, "min_tension_factor": 0.0, "min_cable_m": 0.0}},
            "step_deg",
        ),
        ({"configurations__count": "many"}, "expected a finite number, got 'many'"),
        ({"configurations__count": [1, 2]}, "configurations.count"),
        ({"seed": 1e400}, "seed"),
    ],
)
def test_recipes_asking_for_too_much_or_the_wrong_type_are_refused(tmp_path, change, words):
    with pytest.raises(ConfigError) as refused:
        load_recipe(write_recipe(tmp_path, **change))
    assert words in str(refused.value)


@pytest.mark.parametrize(
    "change, words",
    [
        ({"model__hidden": [65536, 65536]}, f"{11 * 65536 + 65537 * 65536 + 65537 * 3:,} parameters, at most 10,000,000"),
        ({"optim__batch_size": 10**12}, "optim.batch_size: expected at most"),
        ({"trainer__max_epochs": 10**15}, "trainer.max_epochs: expected at most"),
        ({"trainer__devices": 10**6}, "trainer.devices: expected at most 1,024"),
        ({"optim__lr": "fast"}, "optim.lr: expected a finite number"),
        ({"model__hidden": "wide"}, "expected a list of integers"),
    ],
)
def test_training_configs_asking_for_too_much_or_the_wrong_type_are_refused(tmp_path, change, words):
    with pytest.raises(ConfigError) as refused:
        load_train_config(write_train_config(tmp_path, **change))
    assert words in str(refused.value)


def test_the_cli_says_which_key_and_writes_nothing(tmp_path):
    recipe = write_recipe(tmp_path, configurations__count=10**12)
    done = subprocess.run(
        [str(BIN / "pipeline"), "build-dataset", str(recipe), "--store", str(tmp_path / "store")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 1 and "configurations.count" in done.stderr and "Traceback" not in done.stderr, done.stderr
    assert not (tmp_path / "store").exists()
    assert yaml.safe_load(recipe.read_text())["configurations"]["count"] == 10**12
