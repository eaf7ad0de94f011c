"""`--json` on the commands that print a result, run as a script or a cron job runs them (real subprocesses): stdout
is exactly one JSON document, holding what the command wrote; progress and warnings stay on stderr."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from kinematics.robot import Robot
from recorder.reader import read_log
from testkit.quick_model import champion_registry
from tests.conftest import PAPER_YAML
from tests.pipeline.helpers import write_recipe
from tests.recorder.test_damaged_logs import write_log
from tests.training.helpers import add_quick_version

BIN = Path(sys.executable).parent


def run_json(command: str, *args: object) -> object:
    """`command ARGS --json` in a subprocess; exit 0 and its stdout parsed as one JSON document."""
    done = subprocess.run([str(BIN / command), *map(str, args), "--json"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_kinematics_check_prints_the_verdict_on_the_file():
    robot = Robot.from_yaml(PAPER_YAML)
    checked = run_json("kinematics", "check", PAPER_YAML)
    assert checked == {"ok": True, "path": str(PAPER_YAML), "name": robot.config.name, "content_hash": robot.content_hash}


def test_pipeline_build_dataset_prints_the_manifest_and_list_the_versions(tmp_path):
    store = tmp_path / "store"
    recipe = write_recipe(tmp_path, configurations__count=8, poses__per_configuration=10)
    built = run_json("pipeline", "build-dataset", recipe, "--store", store, "--workers", "1")
    folder = Path(built.pop("path"))
    assert built.pop("new") is True
    assert folder == store / built["id"]
    assert built == json.loads((folder / "manifest.json").read_text())
    assert built["rows"] == sum(sum(counts.values()) for counts in built["counts"].values()) > 0
    listed = run_json("pipeline", "list", "--store", store)
    assert listed == [
        {
            "id": built["id"],
            "recipe": "small",
            "rows": built["rows"],
            "sources": sorted(built["counts"]),
            "inputs": len(built["inputs"]),
        }
    ]


def test_training_promote_names_new_and_previous_champion_and_list_agrees(tmp_path):
    registry = tmp_path / "models"
    first, second = add_quick_version(registry, 1), add_quick_version(registry, 2)
    card_path = registry / second / "card.json"
    card = json.loads(card_path.read_text())
    card["config"], card["metrics"] = {"name": "quick"}, {"validation": {"r2": 0.5, "cascade_convergence": 0.75}}
    card_path.write_text(json.dumps(card))
    (registry / "aliases.json").write_text(json.dumps({"champion": first}))
    promoted = run_json("training", "promote", second, "--registry", registry)
    assert promoted == {"champion": second, "previous": first}
    assert json.loads((registry / "aliases.json").read_text()) == {"champion": second}
    listed = {entry["version"]: entry for entry in run_json("training", "list", "--registry", registry)}
    assert listed[second] == {
        "version": second,
        "alias": "champion",
        "created": card["created"],
        "dataset": card["dataset"]["id"],
        "config": "quick",
        "val_r2": 0.5,
        "cascade_convergence": 0.75,
    }
    assert listed[first]["alias"] is None and "config.name" in listed[first]["malformed"]


def test_recorder_recover_prints_kept_and_lost_counts_and_the_output(tmp_path):
    log = write_log(tmp_path / "run.mcap")
    recovered = run_json("recorder", "recover", log)
    out = Path(recovered["path"])
    assert out == log.with_suffix(".recovered.mcap") and out.is_file()
    assert recovered == {"log": str(log), "state": "complete", "kept": 200, "lost": 0, "complete": True, "path": str(out)}
    assert len(read_log(out).reference_times) == 100


@pytest.fixture(scope="module")
def registry(tmp_path_factory) -> Path:
    """A registry whose champion is a small network trained in seconds."""
    return champion_registry(tmp_path_factory.mktemp("json-models") / "models", Robot.from_yaml(PAPER_YAML))


def test_replay_run_prints_the_summary_of_one_log_or_of_each_log_of_a_folder(registry, tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    good = write_log(logs / "a_good.mcap")
    (logs / "b_broken.mcap").write_bytes(b"not a log at all")
    one = run_json("replay", "run", good, "--registry", registry, "--out", tmp_path / "one")
    paths = {label: Path(path) for label, path in one.pop("paths").items()}
    assert paths["summary"] == (tmp_path / "one" / "summary.json").resolve()
    assert all(path.is_file() for path in paths.values())
    assert one == json.loads(paths["summary"].read_text()) and one["samples"] == 100
    many = run_json("replay", "run", logs, "--registry", registry, "--out", tmp_path / "many")
    assert [entry["log"] for entry in many] == [str(good), str(logs / "b_broken.mcap")]
    assert many[0] == json.loads((tmp_path / "many" / "a_good" / "summary.json").read_text())
    assert "not an MCAP log" in many[1]["skipped"] and set(many[1]) == {"log", "skipped"}
