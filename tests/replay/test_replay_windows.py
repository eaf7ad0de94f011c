"""Replay in time windows (`replay run --window-s`): a log read and synchronised a window at a time gives, to the bit,
the samples of the whole log at once, with window edges mid-motion and inside a lost burst of encoder frames; estimated
and written a window at a time, it gives the outputs of one window over the whole log: the same verdicts, suspect
cables and inputs, network guesses within float32 rounding, and poses that differ only where a window's solve took the
other of the policy's two equivalent paths (vectorised, or one start at a time: kinematics/policy.py SCALAR_BELOW)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rerun.chunk import RrdReader

from kinematics.cascade import CascadeEstimator
from kinematics.network import PoseNetwork
from kinematics.registry import ModelRegistry
from kinematics.robot import Robot
from recorder.log_format import JOINT_NAMES, TOPIC_JOINTS, TOPIC_REFERENCE, pose_message, stamp
from recorder.mcap_log import LogWriter, run_metadata
from recorder.reader import alignment_spread, read_log, synchronise
from recorder.simulate import Imperfections
from recorder.windows import WindowedLog
from replay.run import replay_log, stream_faults
from testkit.fieldlog import write_field_log
from testkit.quick_model import champion_registry
from tests.conftest import PAPER_YAML
from tests.kinematics.test_suspect_cable import readings, walk
from tests.replay.test_replay_cli import _faulty_log
from tests.replay.test_view import Recording, _with_path, views

BIN = Path(sys.executable).parent
MAX_GAP_S, TIMING_S = 0.25, 0.0005
WHOLE_S = 3600.0  # longer than any log here: one window


@pytest.fixture(scope="module")
def field_log(tmp_path_factory) -> Path:
    """20 s of a walk with every radio imperfection (losses, bursts, reordering, duplicates, clock offsets)."""
    return write_field_log(tmp_path_factory.mktemp("windows") / "walk.mcap", PAPER_YAML, 20.0, imperfections=Imperfections())


def burst_window_s(log: Path) -> float:
    """A window of about 2 s one of whose edges falls in the middle of the longest gap in l1 (a lost burst)."""
    t = read_log(log).joints["l1"][0]
    k = int(np.argmax(np.diff(t)))
    assert t[k + 1] - t[k] > 0.1e9, "the log has no lost burst"
    middle_s = ((t[k] + t[k + 1]) / 2 - np.unique(read_log(log).reference_times)[0]) / 1e9
    return middle_s / max(round(middle_s / 2.0), 1)


def whole_log(log: Path) -> dict[str, np.ndarray]:
    """The samples as synchronising the whole log at once gives them."""
    streams = read_log(log)
    times = np.unique(streams.reference_times)
    q, valid = synchronise(streams, times, MAX_GAP_S)
    _, first = np.unique(streams.reference_times, return_index=True)
    spread = alignment_spread(streams, times, TIMING_S)
    return {"times": times, "q": q, "valid": valid, "spread": spread, "reference": streams.reference_poses[first]}


def windowed(log: Path, window_s: float) -> tuple[dict[str, np.ndarray], WindowedLog, int]:
    """The samples as synchronised `window_s` at a time, the log, and the number of windows."""
    opened = WindowedLog(log)
    windows = list(opened.windows(window_s, MAX_GAP_S, TIMING_S))
    parts = {part: np.concatenate([getattr(w, part) for w in windows]) for part in ("times", "q", "valid", "spread", "reference")}
    return parts, opened, len(windows)


def test_windows_synchronise_a_field_log_as_the_whole_log_does_across_a_lost_burst(field_log):
    window_s = burst_window_s(field_log)
    whole = whole_log(field_log)
    parts, _, count = windowed(field_log, window_s)
    assert count >= 9
    for part, values in whole.items():
        assert np.array_equal(parts[part], values, equal_nan=True), part
    assert not np.allclose(whole["q"][1:], whole["q"][:-1], equal_nan=True)  # in motion at every edge


@pytest.mark.parametrize(
    "fault",
    [{"backwards": True}, {"nan_in": "l2"}, {"nan_in": "beta", "bad": float("inf")}, {"drop": "alpha"}, {"nan_reference": 5}],
)
def test_windows_of_a_faulty_log_give_its_samples_and_its_faults(tmp_path, fault):
    log = _faulty_log(tmp_path / "faulty.mcap", Robot.from_yaml(PAPER_YAML), **fault)
    streams = read_log(log)
    parts, opened, count = windowed(log, 0.35)
    assert count > 5
    for part, values in whole_log(log).items():
        assert np.array_equal(parts[part], values, equal_nan=True), part
    tally = opened.tally
    assert tally.backwards == streams.backwards
    kept = {name: len(t) for name, (t, _) in streams.joints.items()}
    assert tally.readings == kept | {"reference": len(streams.reference_times)}
    assert tally.non_finite == {name: int(np.sum(~np.isfinite(v))) for name, (_, v) in streams.joints.items()}
    assert tally.bad_reference == int(np.sum(~np.all(np.isfinite(streams.reference_poses), axis=1)))
    assert stream_faults(tally), "each fault is reported"


def replay(*args) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "replay"), *map(str, args)], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def registry(tmp_path_factory) -> Path:
    return champion_registry(tmp_path_factory.mktemp("models") / "models", Robot.from_yaml(PAPER_YAML))


# Two solves of one sample that took the policy's two paths stop within LM's step tolerance (1e-12) of each other,
# orders of magnitude inside the pose's own standard deviation (micrometres here): poses agree to POSE_TOL of it, the
# statistics computed from them (errors and standard deviations in mm and deg, T, residuals) to the same.
POSE_TOL = 1e-3  # of the pose's standard deviation
ABS_M, ABS_MM = 1e-8, 1e-5  # m (poses, residuals), mm and deg (the summary's statistics)
EXACT = ["time_ns", "l1", "l2", "l3", "l4", "u1", "u2", "u3", "u4", "alpha", "beta", "verdict", "start", "stage"]
EXACT += ["suspect_cable", "reference_x", "reference_y", "reference_phi"]
# The network's float32 guesses of a window and of the whole log come from matrix products of other shapes, and BLAS
# picks its kernel, and so its order of summation, by shape (on AVX-512 machines small batches take another one): sums
# of up to 64 float32 products then differ by up to 64 * 2**-24 (4e-6) of their terms' size, of order 1 m or rad here.
GUESSES, GUESS_TOL = ["network_x", "network_y", "network_phi"], 1e-5
TIMINGS = {"solve_us", "iterations"}  # wall clock; LM's steps, which differ between its two paths


def assert_samples_agree(small: pd.DataFrame, whole: pd.DataFrame) -> None:
    """Every sample's inputs and verdicts to the bit, its guesses within float32 rounding; poses, covariances, T and
    residuals within tolerance."""
    assert list(small.columns) == list(whole.columns) and len(small) == len(whole)
    assert small[EXACT].equals(whole[EXACT])
    np.testing.assert_allclose(small[GUESSES], whole[GUESSES], rtol=0, atol=GUESS_TOL)
    std = np.sqrt(whole[["cov_xx", "cov_yy", "cov_phiphi"]].to_numpy())
    for axis, sigma in zip(("x", "y", "phi"), std.T):
        difference = np.abs(small[f"cascade_{axis}"] - whole[f"cascade_{axis}"])
        assert np.array_equal(np.isnan(difference), np.isnan(whole[f"cascade_{axis}"]))
        assert np.nanmax(difference / sigma) <= POSE_TOL
    for column in set(whole.columns) - set(EXACT) - set(GUESSES) - TIMINGS - {"cascade_x", "cascade_y", "cascade_phi"}:
        np.testing.assert_allclose(small[column], whole[column], rtol=1e-6, atol=ABS_M, err_msg=column)


def assert_close(small, whole, path: str = "", tol: float = ABS_MM) -> None:
    """Nested dicts and lists equal, their floats within `tol` (and a millionth)."""
    if isinstance(whole, dict):
        assert small.keys() == whole.keys(), path
        for key in whole:
            assert_close(small[key], whole[key], f"{path}/{key}", tol)
    elif isinstance(whole, list | tuple):
        assert len(small) == len(whole), path
        for k, (a, b) in enumerate(zip(small, whole)):
            assert_close(a, b, f"{path}[{k}]", tol)
    elif isinstance(whole, float):
        assert small == pytest.approx(whole, rel=1e-6, abs=tol), path
    else:
        assert small == whole, path


def mcap_contents(path: Path) -> tuple[dict[str, list], list]:
    """Each topic's (log time, decoded message as nested lists) in file order, and the file's metadata."""
    topics: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            topics.setdefault(channel.topic, []).append((message.log_time, _plain(decoded)))
        metadata = [(m.name, m.metadata) for m in reader.iter_metadata()]
    return topics, metadata


def _plain(value):
    """A decoded ROS 2 message as nested lists of its fields' values."""
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if hasattr(value, "__slots__"):
        return [_plain(getattr(value, name)) for name in value.__slots__]
    return float(value) if isinstance(value, float) else value


def recording_contents(path: Path) -> tuple[dict, dict, list]:
    """A recording's static rows, temporal rows (by entity and sample, the solver's series left out) and the
    overview's bounds in the last blueprint sent (a replay in windows sends it again where later windows widen it)."""
    rec = Recording(path)
    rec.static["/__properties"].pop("RecordingInfo:start_time")  # when it was written
    temporal = {entity: rows for entity, rows in rec.temporal.items() if entity.split("/")[-1] not in SOLVER_SERIES}
    reader = RrdReader(path)
    last = max(reader.blueprints(), key=lambda store: max(_row_ids(reader, store)))  # row ids grow with time
    rec.blueprint = [row for chunk in reader.stream(store=last).to_chunks() for row in _with_path(chunk)]
    (bounds,) = [v["VisualBounds2D:range"][0] for v in views(rec).values() if v["origin"] == "/"]
    return dict(rec.static), temporal, [bounds["x_range"], bounds["y_range"]]


def _row_ids(reader: RrdReader, store) -> list[bytes]:
    return [
        row
        for chunk in reader.stream(store=store).to_chunks()
        for row in chunk.to_record_batch()["rerun.controls.RowId"].to_pylist()
    ]


SOLVER_SERIES = {"solve_time_us", "iterations"}  # as TIMINGS
SCENE_TOL = 1e-6  # m: float32 coordinates of about a metre step by 1.2e-7


def _tolerance(entity: str) -> float:
    """ABS_M in the entity's unit: metres in the scene, micrometres or millidegrees, else mm or deg (and T); the
    network's guesses and errors within GUESS_TOL (m or rad: in mm it bounds the degrees too)."""
    if "/network" in entity:
        return GUESS_TOL * (1e3 if entity.startswith("/series") else 1.0)
    if not entity.startswith("/series"):
        return SCENE_TOL
    return ABS_M * 1e6 if entity.endswith(("_um", "_mdeg")) or "_um/" in entity else ABS_MM


def assert_recordings_agree(small: Path, whole: Path) -> None:
    (small_static, small_rows, small_bounds), (static, rows, bounds) = recording_contents(small), recording_contents(whole)
    assert small_static.keys() == static.keys() and small_rows.keys() == rows.keys()
    for entity, values in static.items():
        if entity != "/audit/worst_moments":
            assert_close(_floats(small_static[entity]), _floats(values), entity, SCENE_TOL)
    for entity, samples in rows.items():
        assert small_rows[entity].keys() == samples.keys(), entity
        assert_close(_floats(small_rows[entity]), _floats(samples), entity, _tolerance(entity))
    small_moments, moments = (_moments(s["/audit/worst_moments"]["TextDocument:text"][0]) for s in (small_static, static))
    assert_close(small_moments, moments, "worst moments")
    assert_close(small_bounds, bounds, "bounds", SCENE_TOL)


def _floats(value):
    """A recording's rows as plain values (a component's rows are lists of numbers, strings and nested lists; times as
    seconds)."""
    if isinstance(value, dict):
        return {k: _floats(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_floats(v) for v in value]
    return value.total_seconds() if hasattr(value, "total_seconds") else value


def _moments(text: str) -> list:
    """The worst moments' rows, their values as numbers."""
    rows = [[cell.strip() for cell in line.strip("|").split("|")] for line in text.splitlines() if line.startswith("| ")]
    return [
        [what, when, sample, float(value.split()[0]) if value.endswith("mm") else value] for what, when, sample, value in rows
    ]


def test_a_replay_in_small_windows_writes_the_outputs_of_a_whole_log_replay(field_log, registry, tmp_path):
    """Window edges every 2 s, one in a lost burst of encoder frames; with the baseline, whose random starts go on
    drawing from one generator across the edges."""
    outs = {}
    for window_s in (burst_window_s(field_log), WHOLE_S):
        outs[window_s] = tmp_path / f"out{window_s:.3f}"
        args = ("--registry", registry, "--out", outs[window_s], "--window-s", window_s, "--baseline")
        done = replay("run", field_log, *args)
        assert done.returncode == 0, done.stderr
    small, whole = outs.values()
    samples = [pq.read_table(out / "samples.parquet").to_pandas() for out in (small, whole)]
    assert len(samples[1]) > 300 and (samples[1]["verdict"] != "converged").any()
    assert_samples_agree(*samples)
    summaries = [json.loads((out / "summary.json").read_text()) for out in (small, whole)]
    for report in summaries:
        report.pop("latency_us")
    assert_close(*summaries)
    (small_topics, small_metadata), (topics, metadata) = (mcap_contents(out / "estimates.mcap") for out in (small, whole))
    assert small_metadata == metadata and small_topics.keys() == topics.keys()
    for topic, messages in topics.items():
        assert [t for t, _ in small_topics[topic]] == [t for t, _ in messages], topic
        assert_close([m for _, m in small_topics[topic]], [m for _, m in messages], topic)
    assert_recordings_agree(small / "replay.rrd", whole / "replay.rrd")
    refused = replay("run", field_log, "--registry", registry, "--window-s", "0")
    assert refused.returncode == 2 and "--window-s" in refused.stderr and "Traceback" not in refused.stderr


SLIPS = (100, 150, 230)  # samples from which winch encoder 3 reads 20 mm long, each for GLITCH samples
GLITCH = 4
EDGE_S = 0.5  # window edges fall on samples 50, 100, 150, ...: a glitch's first sample opens a window


@pytest.fixture(scope="module")
def slipping_log(tmp_path_factory) -> Path:
    """A 3 s walk at 100 Hz (tracker and encoders together) with the robot file's noise, whose third winch encoder
    reads 20 mm long three times for GLITCH samples, written with the log format."""
    robot = Robot.from_yaml(PAPER_YAML)
    _, poses = walk(robot, 300)
    q = readings(robot, poses, robot.noise, 9)
    for first in SLIPS:
        q[first : first + GLITCH, 2] += 20e-3
    path = tmp_path_factory.mktemp("slipping") / "slipping.mcap"
    start = 1_800_000_000_000_000_000
    writer = LogWriter(path, PAPER_YAML.read_bytes(), run_metadata(robot_config_hash=robot.content_hash), start)
    for k, (row, pose) in enumerate(zip(q, poses)):
        t = start + k * 10_000_000
        joints = {"name": list(JOINT_NAMES), "position": row.tolist(), "velocity": [], "effort": []}
        writer.write(TOPIC_JOINTS, {"header": {"stamp": stamp(t), "frame_id": "test"}, **joints}, t, t)
        writer.write(TOPIC_REFERENCE, pose_message(t, "tracker", *pose.tolist()), t, t)
    writer.close(run_metadata())
    return path


@pytest.mark.parametrize("solve", ["batch", "stream"])
def test_a_failed_sample_that_opens_a_window_is_judged_against_the_last_accepted_one_before_it(slipping_log, registry, solve):
    robot = Robot.from_yaml(PAPER_YAML)
    estimator = CascadeEstimator(robot, PoseNetwork(ModelRegistry(registry).resolve("champion")))
    small, whole = (replay_log(slipping_log, robot, estimator, solve=solve, window_s=w).result for w in (EDGE_S, WHOLE_S))
    named = np.flatnonzero(whole.suspect_cable)
    assert set(SLIPS) <= set(named.tolist()) and set(whole.suspect_cable[named]) == {3}
    for part in ("verdict", "suspect_cable", "stage", "start"):
        np.testing.assert_array_equal(getattr(small, part), getattr(whole, part), err_msg=part)
    np.testing.assert_allclose(small.network, whole.network, rtol=0, atol=GUESS_TOL)
    std = np.sqrt(np.diagonal(whole.covariance, axis1=1, axis2=2))
    assert np.nanmax(np.abs(small.cascade - whole.cascade) / std) <= POSE_TOL
    if solve == "stream":  # one sample at a time, the warm start carried over the edge: the same solves
        np.testing.assert_array_equal(small.cascade, whole.cascade)
