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
from tests.conftest import PAPER_YAML
from tests.pipeline.helpers import write_recipe
from tests.training.helpers import write_train_config
from training.config import load_train_config

BIN = Path(sys.executable).parent
PAPER_U = "  u_m: [0.0, 0.74, 1.641, 0.883]"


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


def alias_bomb() -> str:
    """The paper robot with `nominal.u_m` a 1.9 kB "billion laughs": nine levels of nine aliases, 9**9 numbers."""
    levels = ["&l0 [1, 1, 1, 1, 1, 1, 1, 1, 1]"] + [f"&l{i} [{', '.join([f'*l{i - 1}'] * 9)}]" for i in range(1, 9)]
    return PAPER_YAML.read_text().replace(PAPER_U, f"  u_m: [{', '.join(levels)}]")


def in_centimetres() -> str:
    """The paper robot written in centimetres: base points 12.5 and 23, cables up to 300."""
    data = yaml.safe_load(PAPER_YAML.read_text())
    for cable in data["stay_cables"].values():
        cable["base_m"] = [v * 100 for v in cable["base_m"]]
    data["attachments_m"] = [[v * 100 for v in point] for point in data["attachments_m"]]
    data["cable_length_m"] = [v * 100 for v in data["cable_length_m"]]
    data["configuration_limits"]["u_m"] = [v * 100 for v in data["configuration_limits"]["u_m"]]
    data["nominal"]["u_m"] = [v * 100 for v in data["nominal"]["u_m"]]
    return yaml.safe_dump(data)


HOSTILE_ROBOTS = {
    "alias bomb": (alias_bomb, "nominal.u_m[1][0]: line 34: alias *l0 refused"),
    "50 MB name": (lambda: "name: " + "x" * 50_000_000 + "\n", "<top level>: file larger than 65,536 bytes"),
    "duplicate key": (lambda: PAPER_YAML.read_text() + "\nname: other\n", "name: line 38: duplicate key (first given on line 4)"),
    "nested duplicate": (
        lambda: PAPER_YAML.read_text().replace("  beta_deg: 45.0", "  beta_deg: 45.0\n  alpha_deg: 30.0"),
        "nominal.alpha_deg: line 37: duplicate key (first given on line 35)",
    ),
    "ragged list": (
        lambda: PAPER_YAML.read_text().replace("phi_deg: [-90.0, 90.0]", "phi_deg: [[1, 2], [3]]"),
        "pose_limits.phi_deg: expected 2 finite numbers (shape (2,)), got a ragged list",
    ),
    "centimetres": (in_centimetres, "stay_cables.alpha.base_m: the base point's distance from the origin is 23 m"),
}


def refused_in_one_line(done: subprocess.CompletedProcess, path: Path, words: str) -> None:
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr
    assert done.stderr.startswith(f"Error: {path}: {words}") and done.stderr.count("\n") == 1, done.stderr


@pytest.mark.parametrize("case", HOSTILE_ROBOTS)
def test_kinematics_check_refuses_a_hostile_robot_file_in_seconds(tmp_path, case):
    make, words = HOSTILE_ROBOTS[case]
    path = tmp_path / "robot.yaml"
    path.write_text(make())
    before = path.read_bytes()
    done = subprocess.run([str(BIN / "kinematics"), "check", str(path)], capture_output=True, text=True, timeout=10)
    refused_in_one_line(done, path, words)
    assert path.read_bytes() == before


def test_the_recorder_refuses_a_hostile_robot_file_before_it_listens_or_writes(tmp_path):
    path = tmp_path / "robot.yaml"
    path.write_text(alias_bomb())
    command = [str(BIN / "recorder"), "record", "--robot", str(path), "--out", str(tmp_path / "logs"), "--duration", "1"]
    done = subprocess.run([*command, "--udp-port", "0", "--no-status"], capture_output=True, text=True, timeout=30)
    refused_in_one_line(done, path, HOSTILE_ROBOTS["alias bomb"][1])
    assert not (tmp_path / "logs").exists()


def test_a_recipe_with_a_duplicate_key_or_a_robot_in_centimetres_builds_nothing(tmp_path):
    recipe = write_recipe(tmp_path)
    recipe.write_text(recipe.read_text() + "seed: 1\n")
    build = [str(BIN / "pipeline"), "build-dataset", "--store", str(tmp_path / "store")]
    done = subprocess.run([*build, str(recipe)], capture_output=True, text=True, timeout=60)
    refused_in_one_line(done, recipe, "seed: line ")
    robot = tmp_path / "cm.yaml"
    robot.write_text(in_centimetres())
    done = subprocess.run([*build, str(write_recipe(tmp_path, robot=str(robot)))], capture_output=True, text=True, timeout=60)
    refused_in_one_line(done, robot, "stay_cables.alpha.base_m: ")
    assert not (tmp_path / "store").exists()


def test_training_refuses_a_config_with_an_alias_before_it_writes(tmp_path):
    config = write_train_config(tmp_path)
    config.write_text(config.read_text().replace("devices: 1", "devices: &one 1").replace("num_nodes: 1", "num_nodes: *one"))
    command = [str(BIN / "training"), "fit", "--dataset", "none", "--config", str(config), "--registry", str(tmp_path / "models")]
    done = subprocess.run([*command, "--logs", str(tmp_path / "logs")], capture_output=True, text=True, timeout=60)
    refused_in_one_line(done, config, "trainer.num_nodes: line ")
    assert not (tmp_path / "models").exists() and not (tmp_path / "logs").exists()
