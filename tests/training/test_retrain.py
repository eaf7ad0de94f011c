"""`training retrain`: nothing new, bootstrap, challenger against champion (its gates and its shadow replay), the
config's policy refused when out of range, the lock, and a run killed halfway, each with real logs, real fits and a
real registry."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from cablesquad.errors import UserError
from kinematics.cascade import CascadeEstimator
from kinematics.fk import Verdict
from kinematics.network import PoseNetwork
from kinematics.robot import Robot
from replay.run import replay_log
from tests.conftest import PAPER_YAML
from tests.pipeline.helpers import record_run, write_recipe
from tests.pipeline.test_sources_hostile import foreign_mcap
from tests.replay.test_view import Recording
from tests.training.helpers import BIN, training, write_train_config
from training.history import HISTORY, read_history
from training.registry import WritableRegistry
from training.retrain import load_retrain_config


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    """A retraining config watching an empty log folder, with small recipes and a small net."""
    folder = tmp_path_factory.mktemp("retrain")
    (folder / "field").mkdir()
    narrow = {
        "configurations__u_offset_m": [-0.05, 0.05],
        "configurations__alpha_deg": [32.0, 34.0],
        "configurations__beta_deg": [44.0, 46.0],
    }
    config = {
        "name": "test",
        "logs": "field",
        "robot": str(PAPER_YAML),
        "start": "fine-tune",
        "recipe": write_recipe(folder, "mix", configurations__count=20, poses__per_configuration=100, **narrow).name,
        "train": write_train_config(folder, trainer__max_epochs=30).name,
        "benchmark": {"recipe": write_recipe(folder, "bench", seed=7, configurations__count=10, **narrow).name, "split": "test"},
        "field_residual_tol_mm": 1.0,  # the simulated encoders' tick of noise is more than the robot file's noise model states
        "gates": {"r2_tolerance": 0.5, "error_margin_mm": 100.0, "convergence_margin": 0.5},
    }
    (folder / "nightly.yaml").write_text(yaml.safe_dump(config))
    return folder


def _retrain(job):
    return training(
        "retrain",
        "--config",
        job / "nightly.yaml",
        "--store",
        job / "store",
        "--registry",
        job / "models",
        "--logs",
        job / "logs",
        timeout=600,
    )


def _state(job) -> tuple[list[str], dict]:
    registry = WritableRegistry(job / "models")
    return sorted(c["version"] for c in registry.versions()), registry.aliases()


def _history(job) -> bytes:
    return (job / "models" / HISTORY).read_bytes()


def test_retraining_lifecycle(job):
    nothing = _retrain(job)
    assert nothing.returncode == 0
    assert nothing.stdout.strip() == (
        f"nothing new: no logs in {job / 'field'} and no champion yet; `training retrain --bootstrap` trains a first one"
    )

    record_run(job / "field" / "day1", "walk", 2.0, 11)
    first = _retrain(job)
    assert first.returncode == 0, first.stderr
    assert "promoted (1 new logs)" in first.stdout
    versions, aliases = _state(job)
    assert len(versions) == 1 and aliases["champion"] == versions[0]
    report = json.loads(next((job / "models" / "reports").glob("*.json")).read_text())
    assert report["start"] == "scratch" and report["gates"]["cascade_convergence_100"]["passed"]
    assert "r2_not_worse" not in report["gates"]  # no champion to compare against yet
    assert report["drift"] is None  # nor training data the new logs could drift from
    assert report["shadow"] is None and "## Shadow replay\n\nNo champion: nothing to replay the new logs against.\n" in (
        next((job / "models" / "reports").glob("*.md")).read_text()
    )
    (move,) = read_history(job / "models").moves
    assert (move["version"], move["previous"], move["command"]) == (versions[0], None, "training retrain (config test)")
    assert move["gates"] == report["gates"]

    again = _retrain(job)
    assert again.returncode == 0 and again.stdout.startswith("nothing new: 1 logs")

    record_run(job / "field" / "day2", "zigzag", 2.0, 12)
    foreign = foreign_mcap(job / "field" / "day2" / "foreign.mcap")
    second = _retrain(job)
    assert second.returncode == 0, second.stderr
    assert f"warning: skipped {foreign}: " in second.stderr and "1 skipped)" in second.stdout
    reports = sorted((job / "models" / "reports").glob("*.json"))
    report = json.loads(reports[-1].read_text())
    assert list(report["skipped_logs"]) == [str(foreign)] and "no run metadata" in report["skipped_logs"][str(foreign)]
    assert len(report["new_logs"]) == 1 and f"`{foreign}`: " in reports[-1].with_suffix(".md").read_text()
    assert report["start"] == "fine-tune" and report["champion_before"] == aliases["champion"]
    assert report["evaluation"]["benchmark"]["champion"]["samples"] == report["evaluation"]["benchmark"]["challenger"]["samples"]
    paired = {"network_error_ci_benchmark", "convergence_ci_benchmark"}  # and on held-out field samples where there are
    paired |= {"iterations_ci_benchmark", "fallback_ci_benchmark"}  # the cascade's cost
    assert {"no_nans", "cascade_convergence_100", "r2_not_worse"} | paired <= set(report["gates"])
    ci = report["gates"]["network_error_ci_benchmark"]["ci"]
    assert ci["low"] <= ci["mean"] <= ci["high"] and ci["samples"] == report["evaluation"]["benchmark"]["champion"]["samples"]
    cost = report["gates"]["iterations_ci_benchmark"]
    bench = report["evaluation"]["benchmark"]
    assert cost["means"] == {label: bench[label]["cascade_cost"]["iterations_mean"] for label in ("challenger", "champion")}
    assert cost["threshold"] == pytest.approx(0.1 * cost["means"]["champion"])  # the default margin: 10% of the champion's
    failed = [name for name, gate in report["gates"].items() if not gate["passed"]]
    assert report["decided_by"] == (failed[0] if failed else "every gate passed") and report["promoted"] == (not failed)
    assert f"\nDecided by: {report['decided_by']}" in reports[-1].with_suffix(".md").read_text()
    assert (reports[-1].with_suffix(".md")).read_text().startswith("# Retraining run test")
    drift = report["drift"]  # the new log against the champion's training data, beside the gates
    assert drift["model"] == aliases["champion"] and drift["samples"] == report["evaluation"]["new logs"]["champion"]["samples"]
    assert list(drift["groups"]) == ["bridge and cables not recorded"] and drift["verdict"]
    assert f"## Drift and coverage\n\n{drift['verdict']}\n" in reports[-1].with_suffix(".md").read_text()
    assert (reports[-1].parent / drift["figure"]).stat().st_size > 0
    assert_shadow_is_each_model_s_replay(job, report, reports[-1])
    versions, after = _state(job)
    assert len(versions) == 2
    assert after["champion"] == (report["challenger"] if report["promoted"] else aliases["champion"])
    assert read_history(job / "models").last("champion")["version"] == after["champion"]


def assert_shadow_is_each_model_s_replay(job: Path, report: dict, path: Path) -> None:
    """The report's shadow table is each model's own `replay_log` of the new log, and its recording holds both."""
    shadow, robot = report["shadow"], Robot.from_yaml(PAPER_YAML)
    assert shadow["models"] == {"champion": report["champion_before"], "challenger": report["challenger"]}
    assert list(shadow["logs"]) == report["new_logs"] and not shadow["failed"] and not shadow["left_out"]
    (log,) = report["new_logs"]
    for label, version in shadow["models"].items():
        estimator = CascadeEstimator(robot, PoseNetwork(job / "models" / version), residual_tol=1e-3)  # the config's 1 mm
        result = replay_log(Path(log), robot, estimator).result
        row = shadow["logs"][log][label]
        assert row["samples"] == len(result) and row["verdicts"]["converged"] == np.sum(result.verdict == Verdict.CONVERGED)
        assert row["iterations_median"] == np.median(result.iterations)
        error = np.hypot(*(result.network[:, :2] - result.reference[:, :2]).T) * 1e3
        error = error[np.isfinite(error)]  # where the log has a reference pose
        assert row["network"]["position_rms_mm"] == pytest.approx(np.sqrt(np.mean(error**2)), rel=1e-12)
        assert f"| {Path(log).name} | {label} | {len(result):,} | {row['converged']:.2%} |" in path.with_suffix(".md").read_text()
    recording = Recording(path.parent / shadow["recording"])
    assert (
        shadow["recording"] == f"{path.stem}-shadow.rrd"
        and f"Recording: `{shadow['recording']}`" in path.with_suffix(".md").read_text()
    )
    for name in ("reference", "champion", "challenger"):
        assert len(recording.temporal[f"/scene/{name}/platform"]) == shadow["logs"][log]["champion"]["samples"]


def test_the_config_s_policy_is_refused_out_of_range(job, tmp_path):
    config = yaml.safe_load((job / "nightly.yaml").read_text())
    for section, key, value, expected in (
        ("gates", "iterations_margin", -0.1, "expected a non-negative number, got -0.1"),
        ("gates", "fallback_margin", 1.5, "expected a value in [0, 1), got 1.5"),
        ("shadow", "max_logs", 2.5, "expected 0 (no shadow replay) or more, got 2.5"),
    ):
        path = tmp_path / f"{key}.yaml"
        path.write_text(yaml.safe_dump(config | {section: config.get(section, {}) | {key: value}}))
        with pytest.raises(UserError) as refused:
            load_retrain_config(path)
        assert str(refused.value) == f"{path}: {section}.{key}: {expected}"
    refused = training("retrain", "--config", path, "--store", tmp_path / "store", "--registry", tmp_path / "models")
    assert refused.returncode == 1 and refused.stderr == f"Error: {path}: shadow.max_logs: {expected}\n"  # one line


def nightly_with_logs(job: Path, folder: Path) -> Path:
    """A copy of the job's nightly config, beside `folder` (made, empty), that reads its logs from there."""
    config = yaml.safe_load((job / "nightly.yaml").read_text())
    config.update(logs=str(folder), recipe=str(job / config["recipe"]), train=str(job / config["train"]))
    config["benchmark"]["recipe"] = str(job / config["benchmark"]["recipe"])
    path = folder.parent / "nightly.yaml"
    path.write_text(yaml.safe_dump(config))
    folder.mkdir()
    return path


def test_a_folder_of_unusable_logs_is_skipped_with_a_warning_each_or_refused_when_strict(job, tmp_path):
    nightly = nightly_with_logs(job, tmp_path / "bad")
    bad = [foreign_mcap(tmp_path / "bad" / "a-foreign.mcap"), tmp_path / "bad" / "b-short.mcap"]
    bad[1].write_bytes(b"\x89MCAP0\r\n")
    command = ["retrain", "--config", nightly, "--store", tmp_path / "store", "--registry", tmp_path / "models"]
    skipped = training(*command, "--logs", tmp_path / "lightning")
    assert skipped.returncode == 0, skipped.stderr
    assert skipped.stdout.strip() == f"nothing new usable: 2 new logs in {tmp_path / 'bad'}, all skipped"
    assert [": ".join(line.split(": ")[:2]) for line in skipped.stderr.splitlines()] == [f"warning: skipped {p}" for p in bad]
    refused = training(*command, "--logs", tmp_path / "lightning", "--strict")
    assert refused.returncode == 1 and refused.stderr.startswith(f"Error: {bad[0]}: ") and len(refused.stderr.splitlines()) == 1
    assert not (tmp_path / "store").exists() and not list((tmp_path / "models").glob("*/card.json"))


def test_a_second_run_refuses_while_one_holds_the_registry(job):
    with WritableRegistry(job / "models").locked():
        busy = _retrain(job)
    assert busy.returncode == 1 and "in use by another run" in busy.stderr


def test_a_run_killed_halfway_leaves_the_registry_as_it_was(job):
    before, history = _state(job), _history(job)
    record_run(job / "field" / "day3", "line", 2.0, 13)
    process = subprocess.Popen(
        [
            str(BIN / "training"),
            "retrain",
            "--config",
            job / "nightly.yaml",
            "--store",
            job / "store",
            "--registry",
            job / "models",
            "--logs",
            job / "logs",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    logged = set((job / "logs").rglob("*"))
    deadline = time.monotonic() + 120
    while set((job / "logs").rglob("*")) == logged and time.monotonic() < deadline:
        time.sleep(0.01)  # Lightning writes its first log file: training has started (a fast machine trains in a second)
    assert process.poll() is None, "the run finished before it could be killed"
    process.send_signal(signal.SIGKILL)
    process.communicate(timeout=30)
    assert _state(job) == before and _history(job) == history
    (job / "models" / ".staging-left-by-a-crash").mkdir()
    finished = _retrain(job)
    assert finished.returncode == 0, finished.stderr
    assert not list((job / "models").glob(".staging-*"))


def test_bootstrap_gives_an_empty_registry_a_first_champion_and_a_rejected_run_is_not_repeated(job, tmp_path):
    nightly = nightly_with_logs(job, tmp_path / "none")
    command = ["retrain", "--config", nightly, "--store", job / "store", "--registry", tmp_path / "models"]
    first = training(*command, "--logs", tmp_path / "lightning", "--bootstrap", timeout=600)
    assert first.returncode == 0, first.stderr
    assert first.stdout.startswith("challenger ") and "promoted (0 new logs)" in first.stdout
    (path,) = (tmp_path / "models" / "reports").glob("*.json")
    report = json.loads(path.read_text())
    assert report["bootstrap"] and report["champion_before"] is None and list(report["evaluation"]) == ["benchmark"]
    assert set(report["gates"]) == {"no_nans", "cascade_convergence_100"}
    assert "a first champion: gated against the benchmark alone" in path.with_suffix(".md").read_text()
    (move,) = read_history(tmp_path / "models").moves
    assert move["version"] == report["challenger"] and move["gates"] == report["gates"]
    again = training(*command, "--bootstrap")
    assert again.returncode == 1 and again.stderr.strip() == (
        f"Error: {tmp_path / 'models'} has a champion ({report['challenger']}); --bootstrap is for a registry without one"
    )
    # The same run, had its challenger been rejected: a second one would train the same challenger again.
    path.write_text(json.dumps(report | {"promoted": False}))
    (tmp_path / "models" / "aliases.json").write_text("{}")
    repeated = training(*command, "--bootstrap")
    assert repeated.returncode == 0 and repeated.stdout.strip() == (
        f"nothing new: the last run ({path.with_suffix('.md')}) trained on these same logs and configs, and its "
        f"challenger {report['challenger']} was not promoted"
    )
