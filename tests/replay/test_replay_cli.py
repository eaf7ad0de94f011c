"""`replay run`, `replay evaluate` and `replay paper-experiment` as a crew runs them: real logs
recorded over loopback, a model trained by `training fit`, outputs read back."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from mcap.reader import make_reader
from scipy.optimize import least_squares

from kinematics.fk import Verdict
from kinematics.robot import Robot
from recorder.log_format import POSE_FRAME, TOPIC_ESTIMATED, TOPIC_NETWORK, TOPIC_REFERENCE, TOPIC_TF_STATIC
from tests.conftest import PAPER_YAML
from tests.pipeline.helpers import record_run
from tests.replay.test_outputs import POSE_TOPICS, assert_frames_connected, assert_scene_is_the_kinematics, read_back
from tests.replay.test_view import Recording
from tests.training.helpers import training

BIN = Path(sys.executable).parent


def replay(*args) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "replay"), *map(str, args)], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def model(trained, tmp_path_factory) -> dict:
    """The trained test model, promoted to champion in a registry of this module's own."""
    registry = tmp_path_factory.mktemp("replay-models") / "models"
    shutil.copytree(trained["registry"], registry)
    (registry / "aliases.json").write_text(json.dumps({"champion": trained["version"]}))
    return trained | {"registry": registry}


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("replay-logs")
    return {
        "tracked": record_run(folder / "a", "walk", 3.0, 21),
        "untracked": record_run(folder / "b", "line", 1.5, 22, tracker=False),
    }


# The logs' simulated encoders have one tick (10 um) of noise (tests/pipeline/helpers.record_run);
# the replay is told so, as a crew states its sensors' noise in the robot file.
SIMULATED_NOISE = ("--length-noise-mm", "0.01", "--anchor-noise-mm", "0.01")


@pytest.fixture(scope="module")
def tracked(model, logs, tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("replayed") / "out"
    done = replay("run", logs["tracked"], "--registry", model["registry"], "--out", out, "--baseline", *SIMULATED_NOISE)
    assert done.returncode == 0, done.stderr
    return {
        "out": out,
        "done": done,
        "summary": json.loads((out / "summary.json").read_text()),
        "samples": pq.read_table(out / "samples.parquet").to_pandas(),
    }


def test_run_writes_every_output(tracked):
    out, summary, samples = tracked["out"], tracked["summary"], tracked["samples"]
    assert sorted(p.name for p in out.iterdir()) == [
        "errors.png",
        "estimates.mcap",
        "replay.rrd",
        "samples.parquet",
        "summary.json",
    ]
    assert (out / "errors.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert summary["samples"] == len(samples) > 50 and summary["has_reference"]
    assert summary["verdicts"]["converged"] == int((samples["verdict"] == "converged").sum())
    assert "network" in tracked["done"].stdout and "cascade" in tracked["done"].stdout
    assert str(out / "replay.rrd") in tracked["done"].stderr


def test_cascade_matches_the_least_squares_solution_of_the_measured_lengths(tracked):
    """Every sample with valid input converges, to the exact least-squares pose of its noisy
    lengths (scipy from the reference pose as start), not merely near the reference."""
    samples, robot = tracked["samples"], Robot.from_yaml(PAPER_YAML)
    valid = samples["verdict"] != "invalid_input"
    assert valid.mean() > 0.9 and (samples.loc[valid, "verdict"] == "converged").all()
    q = samples[["l1", "l2", "l3", "l4", "u1", "u2", "u3", "u4", "alpha", "beta"]].to_numpy()
    reference = samples[["reference_x", "reference_y", "reference_phi"]].to_numpy()
    cascade = samples[["cascade_x", "cascade_y", "cascade_phi"]].to_numpy()
    for k in np.flatnonzero(valid.to_numpy()):
        exact = least_squares(
            lambda pose: robot.inverse(pose[None], q[k, 4:])[0] - q[k, :4], reference[k], xtol=1e-15, ftol=1e-15, gtol=1e-15
        ).x
        np.testing.assert_allclose(cascade[k], exact, atol=1e-6)


def test_estimates_mcap_overlays_the_reference(tracked):
    samples = tracked["samples"]
    by_topic, schemas = read_back(tracked["out"] / "estimates.mcap")
    converged = samples[samples["verdict"] == "converged"]
    estimated = by_topic[TOPIC_ESTIMATED]
    assert len(estimated) == len(converged)
    np.testing.assert_array_equal([m.pose.position.x for m in estimated], converged["cascade_x"])
    phi = [2 * np.arctan2(m.pose.orientation.z, m.pose.orientation.w) for m in estimated]
    np.testing.assert_allclose(phi, converged["cascade_phi"], atol=1e-12)
    assert len(by_topic[TOPIC_REFERENCE]) == len(samples)
    assert len(by_topic[TOPIC_NETWORK]) == int(np.isfinite(samples["network_x"]).sum())
    assert {m.header.frame_id for topic in POSE_TOPICS.values() for m in by_topic[topic]} == {POSE_FRAME}
    assert_frames_connected(by_topic, schemas)


def test_estimates_mcap_carries_the_scene_of_the_replayed_log(tracked):
    """The markers of a real replay against the kinematics at its samples' configurations and poses (samples.parquet)."""
    samples = tracked["samples"]
    by_topic, _ = read_back(tracked["out"] / "estimates.mcap")
    q = samples[["l1", "l2", "l3", "l4", "u1", "u2", "u3", "u4", "alpha", "beta"]].to_numpy()
    poses = {name: samples[[f"{name}_x", f"{name}_y", f"{name}_phi"]].to_numpy() for name in ("reference", "network", "cascade")}
    assert_scene_is_the_kinematics(by_topic, Robot.from_yaml(PAPER_YAML), q, poses)


def test_the_field_log_places_the_trackers_frame(logs):
    """`recorder record` starts each file with /tf_static, which puts the tracker's frame (the reference poses'
    frame_id) at squad_base, so Foxglove shows the field log's reference in the replay's frame."""
    by_topic, schemas = read_back(logs["tracked"])
    (static,) = by_topic[TOPIC_TF_STATIC]
    with open(logs["tracked"], "rb") as f:
        assert next(make_reader(f).iter_messages(log_time_order=False))[1].topic == TOPIC_TF_STATIC
    assert schemas[TOPIC_TF_STATIC] == "tf2_msgs/msg/TFMessage"
    assert [(t.header.frame_id, t.child_frame_id) for t in static.transforms] == [(POSE_FRAME, "tracker")]
    assert {m.header.frame_id for m in by_topic[TOPIC_REFERENCE]} == {"tracker"}


def test_recording_shows_reference_network_cascade_and_the_baseline_asked_for(tracked):
    recording = Recording(tracked["out"] / "replay.rrd")
    for name in ("reference", "network", "cascade", "baseline"):
        assert f"/scene/{name}/platform" in recording.entities
    assert {"/series/residual_um", "/series/position_error_mm/baseline", "/audit/worst_moments"} <= recording.entities


def test_a_stream_replay_gives_the_batch_replays_verdicts_and_poses(model, logs, tracked, tmp_path):
    """`--solve stream` (one sample at a time with warm starts, as the control loop runs them)
    against the default batch: the same verdict on every sample and the same poses to the
    refinement's rounding (the policy's path-equality test measured 3e-10 m at most)."""
    out = tmp_path / "stream"
    done = replay("run", logs["tracked"], "--registry", model["registry"], "--out", out, "--solve", "stream", *SIMULATED_NOISE)
    assert done.returncode == 0, done.stderr
    stream, batch = pq.read_table(out / "samples.parquet").to_pandas(), tracked["samples"]
    assert tracked["summary"]["solve"] == "batch" and json.loads((out / "summary.json").read_text())["solve"] == "stream"
    assert (stream["verdict"] == batch["verdict"]).all()
    assert (stream["start"] == "warm").mean() > 0.5 and (batch["start"] == "network").all()
    for axis in ("x", "y", "phi"):
        gap = np.abs(stream[f"cascade_{axis}"] - batch[f"cascade_{axis}"])
        assert gap.max() < 1e-8 and (np.isnan(stream[f"cascade_{axis}"]) == np.isnan(batch[f"cascade_{axis}"])).all()
    refused = replay("run", logs["tracked"], "--registry", model["registry"], "--out", tmp_path / "no", "--no-warm-start")
    assert refused.returncode == 1 and "--solve stream" in refused.stderr and "Traceback" not in refused.stderr


def test_log_without_reference_is_labelled(model, logs, tmp_path):
    done = replay("run", logs["untracked"], "--registry", model["registry"], "--out", tmp_path / "out", *SIMULATED_NOISE)
    assert done.returncode == 0, done.stderr
    assert "no reference pose in this log" in done.stdout
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert not summary["has_reference"] and "cascade" not in summary and summary["cascade_convergence"] > 0.9
    recording = Recording(tmp_path / "out" / "replay.rrd")
    assert not any("reference" in e or "error" in e for e in recording.entities)


def test_log_with_a_damaged_tail_is_replayed_with_a_warning(model, logs, tmp_path):
    data = logs["tracked"].read_bytes()
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(data[: int(len(data) * 0.6)])
    done = replay("run", damaged, "--registry", model["registry"], "--out", tmp_path / "out", *SIMULATED_NOISE)
    assert done.returncode == 0, done.stderr
    assert "not closed properly" in done.stderr
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["samples"] > 0 and summary["warnings"]


def test_model_for_another_robot_is_refused(model, logs, tmp_path):
    registry = tmp_path / "models"
    shutil.copytree(model["registry"], registry)
    card_path = registry / model["version"] / "card.json"
    card = json.loads(card_path.read_text())
    card["robot"]["content_hash"] = "0" * 64
    card_path.write_text(json.dumps(card))
    done = replay("run", logs["tracked"], "--registry", registry, "--out", tmp_path / "out")
    assert done.returncode == 1 and "trained for robot" in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "out").exists()


def test_log_of_another_robot_is_refused(model, tmp_path):
    other = yaml.safe_load(PAPER_YAML.read_text())
    other["platform_mass_kg"] *= 2
    (tmp_path / "other.yaml").write_text(yaml.safe_dump(other))
    log = record_run(tmp_path / "logs", "line", 0.5, 23, simulated_robot=PAPER_YAML)
    done = replay("run", log, "--registry", model["registry"], "--robot", tmp_path / "other.yaml", "--out", tmp_path / "out")
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert "trained for robot" in done.stderr  # the model is checked first; the log check below
    assert not (tmp_path / "out").exists()
    from replay.run import ReplayError, open_log

    with pytest.raises(ReplayError, match=r"recorded with robot config .* but the robot given is 'paper-table3'"):
        open_log(log, Robot.from_yaml(tmp_path / "other.yaml"))


def test_evaluate_on_a_dataset_and_on_paper_text(model, tmp_path):
    from pipeline.store import Store

    on_split = replay(
        "evaluate",
        "--data",
        model["dataset"],
        "--split",
        "validation",
        "--store",
        model["store"],
        "--registry",
        model["registry"],
        "--json",
    )
    assert on_split.returncode == 0, on_split.stderr
    report = json.loads(on_split.stdout)
    card = json.loads((model["registry"] / model["version"] / "card.json").read_text())
    assert report == card["metrics"]["validation"]  # one evaluation, one report: the card's, to the last bit
    by_training = training(
        "evaluate",
        model["version"],
        "--dataset",
        model["dataset"],
        "--split",
        "validation",
        "--json",
        "--store",
        model["store"],
        "--registry",
        model["registry"],
    )
    assert by_training.returncode == 0, by_training.stderr
    assert json.loads(by_training.stdout) == report
    text = tmp_path / "validation.txt"
    Store(model["store"]).export(model["dataset"], "paper-txt", text, "validation")
    out = tmp_path / "evaluated"
    on_text = replay("evaluate", "--data", text, "--registry", model["registry"], "--out", out)
    assert on_text.returncode == 0, on_text.stderr
    assert "cascade" in on_text.stdout
    assert sorted(p.name for p in out.iterdir()) == ["errors.png", "samples.parquet", "summary.json"]
    written = pq.read_table(out / "samples.parquet").to_pandas()
    assert json.loads((out / "summary.json").read_text())["samples"] == len(written) == report["samples"]
    assert all(column in on_text.stdout for column in ("SMAE", "verdicts", "suspect cables"))
    converged = written["verdict"] == "converged"
    assert converged.all() and np.all(np.isfinite(written.loc[converged, ["cov_xx", "cov_yy", "cov_phiphi"]].to_numpy()))


def test_paper_experiment_reports_table_4(model, tmp_path):
    done = replay(
        "paper-experiment",
        "--registry",
        model["registry"],
        "--dataset",
        model["dataset"],
        "--store",
        model["store"],
        "--out",
        tmp_path / "paper",
    )
    assert done.returncode == 0, done.stderr
    results = json.loads((tmp_path / "paper" / "results.json").read_text())["results"]
    trajectory = results["published trajectory (50 points)"]
    assert trajectory["evaluation"]["samples"] == trajectory["baseline"]["samples"] == 50
    assert trajectory["right_root"]["cascade"] == trajectory["evaluation"]["cascade_verdicts"]["converged"]
    card = json.loads((model["registry"] / model["version"] / "card.json").read_text())
    (validation,) = (table for name, table in results.items() if name.startswith("validation split"))
    assert validation["evaluation"] == card["metrics"]["validation"]
    report = (tmp_path / "paper" / "report.md").read_text()
    assert "1.43 +- 1.88" in report.replace("+1.43", "1.43") and "validation split" in report
    assert "| validation split" in report and "| suspect cables |" in report  # the shared report, in Markdown
    assert (tmp_path / "paper" / "trajectory.png").read_bytes()[:4] == b"\x89PNG"


def test_paper_experiment_reports_the_trajectory_inside_and_outside_the_wcw_apart(model, tmp_path):
    """The split is the tension factor's at the published configuration (computed here: 37 inside, 13 outside), and
    each group is the same solve's rows: the network's all-50 mean error is the groups' means weighted by size."""
    from kinematics.paper import published_trajectory

    robot = Robot.from_yaml(PAPER_YAML)
    inside = int(np.sum(robot.tension_factor(published_trajectory(), robot.nominal_configuration()) > 0))
    assert (inside, 50 - inside) == (37, 13)  # the published trajectory leaves the WCW at both ends
    done = replay("paper-experiment", "--registry", model["registry"], "--out", tmp_path / "paper")
    assert done.returncode == 0, done.stderr
    results = json.loads((tmp_path / "paper" / "results.json").read_text())["results"]
    every = results["published trajectory (50 points)"]
    groups = {
        "inside": results[f"published trajectory, inside the WCW ({inside} points)"],
        "outside": results[f"published trajectory, outside the WCW ({50 - inside} points)"],
    }
    assert len(results) == 3 and [g["evaluation"]["samples"] for g in groups.values()] == [inside, 50 - inside]
    assert sum(g["baseline"]["converged"] for g in groups.values()) == every["baseline"]["converged"]
    assert (
        sum(g["evaluation"]["cascade_verdicts"]["converged"] for g in groups.values())
        == every["evaluation"]["cascade_verdicts"]["converged"]
    )
    for axis in ("x", "y", "phi"):
        weighted = sum(g["evaluation"]["samples"] * g["evaluation"]["axes"][axis]["error_mean"] for g in groups.values()) / 50
        assert weighted == pytest.approx(every["evaluation"]["axes"][axis]["error_mean"], rel=1e-9, abs=1e-12)
    report = (tmp_path / "paper" / "report.md").read_text()
    for name in results:
        assert f"## {name}" in report and f"| {name} | network |" in report
        assert name in done.stdout  # each group's table 4 is printed too
    assert report.count("+1.43 +- 1.88 / -2.72 +- 4.05 / +2.32 +- 2.51") == 3  # the published all-50 numbers, per group


def test_untrusted_poses_are_never_filled_in(tracked):
    samples = tracked["samples"]
    untrusted = samples["verdict"] != "converged"
    assert samples.loc[untrusted, ["cascade_x", "cascade_y", "cascade_phi"]].isna().all().all()
    assert set(samples["verdict"]) <= {v.name.lower() for v in Verdict}


BACKWARDS = range(20, 30)  # samples whose source clock was set back 2.5 s, then put right


def _faulty_log(
    path: Path,
    robot: Robot,
    *,
    drop: str = "",
    nan_in: str = "",
    bad: float = float("nan"),
    nan_reference: int = 0,
    backwards: bool = False,
) -> Path:
    """A log written directly with the log format: the published trajectory at the nominal
    configuration, 10 Hz, with one joint stream missing, NaNs (or `bad`) in one, NaN reference
    poses, or stamps that go 2.5 s back in time for the samples in BACKWARDS."""
    from kinematics.paper import published_trajectory
    from recorder.log_format import JOINT_NAMES, TOPIC_JOINTS, pose_message, stamp
    from recorder.mcap_log import LogWriter, run_metadata

    poses = published_trajectory(40)
    config = robot.nominal_configuration()
    q = np.column_stack([robot.inverse(poses, config), np.tile(config, (len(poses), 1))])
    start = 1_800_000_000_000_000_000
    writer = LogWriter(path, PAPER_YAML.read_bytes(), run_metadata(robot_config_hash=robot.content_hash), start)
    for k, (row, pose) in enumerate(zip(q, poses)):
        t = start + k * 100_000_000 - (2_500_000_000 if backwards and k in BACKWARDS else 0)
        names = [n for n in JOINT_NAMES if n != drop]
        values = [bad if n == nan_in and k % 4 == 1 else float(row[JOINT_NAMES.index(n)]) for n in names]
        writer.write(
            TOPIC_JOINTS,
            {"header": {"stamp": stamp(t), "frame_id": "test"}, "name": names, "position": values, "velocity": [], "effort": []},
            t,
            t,
        )
        reference = np.full(3, np.nan) if k < nan_reference else pose
        writer.write(TOPIC_REFERENCE, pose_message(t, "tracker", *reference.tolist()), t, t)
    writer.close(run_metadata())
    return path


@pytest.mark.parametrize(
    "fault, expected",
    [
        ({"drop": "alpha"}, "no measurements of alpha"),
        ({"nan_in": "l2"}, "non-finite values of l2"),
        ({"nan_in": "beta", "bad": float("inf")}, "non-finite values of beta"),
        ({"nan_reference": 5}, "5 non-finite reference poses"),
        ({"backwards": True}, f"time goes backwards in l1: {len(BACKWARDS)} samples stamped up to 2.400 s before"),
    ],
)
def test_faulty_logs_are_reported_and_the_rest_replayed(model, tmp_path, fault, expected):
    robot = Robot.from_yaml(PAPER_YAML)
    log = _faulty_log(tmp_path / "faulty.mcap", robot, **fault)
    done = replay("run", log, "--registry", model["registry"], "--out", tmp_path / "out", "--residual-tol-mm", "1e-6")
    assert done.returncode == 0, done.stderr
    assert expected in done.stderr.replace("\n", " ")
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert any(expected in w for w in summary["warnings"])
    samples = pq.read_table(tmp_path / "out" / "samples.parquet").to_pandas()
    invalid = samples["verdict"] == "invalid_input"
    if "drop" in fault:
        assert invalid.all()
    elif "nan_in" in fault:
        assert 0 < invalid.sum() < len(samples) and (samples.loc[~invalid, "verdict"] == "converged").all()
    elif "backwards" in fault:
        assert len(samples) == 40 - len(BACKWARDS) and (samples["verdict"] == "converged").all()
        assert np.all(np.diff(samples["time_ns"]) > 0)
        assert f"time goes backwards in reference: {len(BACKWARDS)} samples" in done.stderr.replace("\n", " ")
    else:
        assert summary["cascade"] is not None and np.isfinite(summary["cascade"]["x"]["error_max"])
