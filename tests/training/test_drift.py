"""`training drift`: a real small model trained on a narrow recipe, and real logs recorded inside and outside its
training ranges (anchors 3 and 4 climbed 0.4 m past them), on two bridges; bad input refused in one line."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import yaml
from matplotlib.image import imread

from kinematics.paper import published_trajectory
from kinematics.robot import Robot
from pipeline.recipe import load_recipe
from pipeline.store import BuildOptions, Store
from recorder.simulate import CLEAN, Truth
from testkit.fieldlog import write_truth_log
from tests.conftest import PAPER_YAML
from tests.pipeline.helpers import write_recipe
from tests.training.helpers import training, write_train_config

NARROW_U_M = 0.05  # the recipe's anchors lie within this of the published configuration
CLIMB_M = 0.4  # how far anchors 3 and 4 of the outside log are above it


def _truth(robot: Robot, climb: np.ndarray, seconds: float = 3.0) -> Truth:
    """A small loop around the middle of the published trajectory, the anchors at the published configuration plus
    `climb` (m, per anchor)."""
    t = np.arange(0.0, seconds + 1e-9, 0.01)
    poses = np.tile(published_trajectory(3)[1], (len(t), 1))
    poses[:, 0] += 0.02 * np.sin(2 * np.pi * t / seconds)
    poses[:, 1] += 0.015 * np.cos(2 * np.pi * t / seconds)
    configs = np.tile(robot.nominal_configuration(), (len(t), 1))
    configs[:, :4] += climb
    return Truth(t, poses, configs)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A registry whose champion was trained on a narrow recipe; logs on bridge B7 inside it, on B8 outside."""
    folder = tmp_path_factory.mktemp("drift")
    narrow = {
        "configurations__u_offset_m": [-NARROW_U_M, NARROW_U_M],
        "configurations__alpha_deg": [32.0, 34.0],
        "configurations__beta_deg": [44.0, 46.0],
    }
    recipe = write_recipe(folder, "narrow", configurations__count=20, poses__per_configuration=100, **narrow)
    manifest, _ = Store(folder / "store").build(load_recipe(recipe), BuildOptions())
    common = ["--store", folder / "store", "--registry", folder / "models"]
    fit = training("fit", "--dataset", manifest["id"], "--config", write_train_config(folder, trainer__max_epochs=10), "--promote",
                   "--logs", folder / "lightning", "--no-progress", *common)  # fmt: skip
    assert fit.returncode == 0, fit.stderr
    robot = Robot.from_yaml(PAPER_YAML)
    climbed = np.array([0.0, 0.0, CLIMB_M, CLIMB_M])
    for where in ("all", "inside", "outside"):
        (folder / where).mkdir()
    for name, climb, bridge, cables, seed in [
        ("inside-a", np.zeros(4), "B7", "C12,C13", 1),
        ("inside-b", np.zeros(4), "B7", "C12,C13", 2),
        ("outside", climbed, "B8", "C3,C4", 3),
    ]:
        where = "inside" if name.startswith("inside") else "outside"
        truth = _truth(robot, climb)
        write_truth_log(folder / "all" / f"{name}.mcap", PAPER_YAML, truth, seed=seed, imperfections=CLEAN,
                        bridge_id=bridge, cable_ids=cables)  # fmt: skip
        (folder / where / f"{name}.mcap").symlink_to(folder / "all" / f"{name}.mcap")
    return {"folder": folder, "common": common, "robot": robot}


def _drift(setup, logs, *extra):
    return training("drift", "--logs", setup["folder"] / logs, *setup["common"], *extra)


def test_logs_inside_the_training_ranges_are_inside(setup):
    done = _drift(setup, "inside", "--json")
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert report["outside"] == 0.0 and all(c["outside"] == 0.0 for c in report["columns"].values())
    assert report["verdict"].startswith("Every new sample lies within the training range of every input.")
    assert report["joint"]["beyond"] == 0.0  # the published configuration is the middle of the recipe's
    assert list(report["groups"]) == ["bridge B7, cables C12,C13"] and report["logs"] == 2
    assert report["ranges_from"].startswith("the model card's envelope")


def test_a_card_without_an_envelope_gets_the_ranges_of_its_dataset_s_train_split(setup, tmp_path):
    registry = tmp_path / "models"
    shutil.copytree(setup["folder"] / "models", registry)
    (card_path,) = registry.glob("*/card.json")
    card = json.loads(card_path.read_text())
    card_path.write_text(json.dumps({k: v for k, v in card.items() if k != "envelope"}))  # as cards were written before
    common = ["--store", setup["folder"] / "store", "--registry", registry]
    older = json.loads(training("drift", "--logs", setup["folder"] / "all", *common, "--json").stdout)
    newer = json.loads(_drift(setup, "all", "--json").stdout)
    assert older["ranges_from"].startswith(f"the train split of dataset {card['dataset']['id'][:16]} (the card")
    assert older["columns"] == newer["columns"]  # the card's envelope is that split's range


def test_anchors_past_the_training_ranges_are_named_with_how_far(setup):
    figure = setup["folder"] / "drift.png"
    done = _drift(setup, "all", "--json", "--figure", figure)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    groups = report["groups"]
    inside, outside = groups["bridge B7, cables C12,C13"], groups["bridge B8, cables C3,C4"]
    assert inside["samples"] + outside["samples"] == report["samples"]
    share = outside["samples"] / report["samples"]
    columns = report["columns"]
    for name in ("u3", "u4"):  # every sample of the climbed log and none of the others, to the sample
        assert columns[name]["outside"] == pytest.approx(share, abs=0.5 / report["samples"])
        assert columns[name]["above"] == columns[name]["outside"]
        # the training maximum lies within NARROW_U_M above the published u, the log CLIMB_M above it, +- a few ticks
        assert CLIMB_M - NARROW_U_M - 1e-4 <= columns[name]["past_above"] <= CLIMB_M + 1e-4
    for name in ("u1", "u2", "alpha", "beta"):
        assert columns[name]["outside"] == 0.0
    assert (outside["outside"], inside["outside"]) == (1.0, 0.0)
    assert {"u3", "u4"} <= set(outside["outside_columns"]) and "u1" not in outside["outside_columns"]
    assert outside["beyond_joint"] == 1.0 and inside["beyond_joint"] == 0.0
    # the network extrapolates: off by several times more there than inside or on its own held-out data
    trained = max(inside["network_position_rms_mm"], report["benchmark"]["network_position_rms_mm"])
    assert outside["network_position_rms_mm"] > 3 * trained
    verdict = report["verdict"]
    assert verdict.startswith(f"{share:.0%} of the new samples lie outside the training envelope: ")
    assert "anchors 3 and 4 climbed 0.3" in verdict or "anchors 3 and 4 climbed 0.4" in verdict
    assert "anchor 1" not in verdict and "inclination" not in verdict
    assert "Most of them on bridge B8, cables C3,C4 (100% of its" in verdict
    assert imread(figure).shape == (450, 1500, 4)


def test_the_text_report_is_the_markdown_section(setup):
    done = _drift(setup, "all")
    assert done.returncode == 0, done.stderr
    report = json.loads(_drift(setup, "all", "--json").stdout)
    share = f"{report['outside']:.0%}"
    lines = done.stdout.splitlines()
    assert lines[0] == "## Drift and coverage" and lines[2] == report["verdict"]
    assert lines[2].startswith(f"{share} of the new samples lie outside")
    assert any(line.startswith("| u3 | ") and line.endswith(f" | {share} |") for line in lines)
    assert any(line.startswith("| bridge B8, cables C3,C4 | 1 | ") for line in lines)


def test_a_log_of_another_robot_is_refused(setup, tmp_path):
    other = yaml.safe_load(PAPER_YAML.read_text())
    other.update(name="other-squad", platform_mass_kg=other["platform_mass_kg"] * 2)
    (tmp_path / "other.yaml").write_text(yaml.safe_dump(other))
    (tmp_path / "logs").mkdir()
    log = write_truth_log(tmp_path / "logs" / "other.mcap", tmp_path / "other.yaml",
                          _truth(setup["robot"], np.zeros(4), 1.0), imperfections=CLEAN)  # fmt: skip
    done = training("drift", "--logs", tmp_path / "logs", *setup["common"])
    assert done.returncode == 1 and "Traceback" not in done.stderr and len(done.stderr.splitlines()) == 1
    assert done.stderr.startswith(f"Error: {log}: a log of robot 'other-squad' (config ")
    assert "not of 'paper-table3'" in done.stderr


def test_an_empty_folder_and_a_folder_without_usable_logs_are_refused(setup, tmp_path):
    (tmp_path / "empty").mkdir()
    done = training("drift", "--logs", tmp_path / "empty", *setup["common"])
    assert (done.returncode, done.stderr.strip()) == (1, f"Error: no logs (*.mcap) in {tmp_path / 'empty'}")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "short.mcap").write_bytes(b"\x89MCAP0\r\n")
    done = training("drift", "--logs", tmp_path / "junk", *setup["common"])
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert done.stderr.startswith(f"Error: no usable samples in {tmp_path / 'junk'}: {tmp_path / 'junk' / 'short.mcap'}: ")
