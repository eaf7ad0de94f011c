"""Replay in time windows (`replay run --window-s`): a log read and synchronised a window at a time gives, to the bit,
the samples of the whole log at once, with window edges mid-motion and inside a lost burst of encoder frames."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from kinematics.robot import Robot
from recorder.reader import alignment_spread, read_log, synchronise
from recorder.simulate import Imperfections
from recorder.windows import WindowedLog
from replay.run import stream_faults
from testkit.fieldlog import write_field_log
from testkit.quick_model import champion_registry
from tests.conftest import PAPER_YAML
from tests.replay.test_replay_cli import _faulty_log

BIN = Path(sys.executable).parent
MAX_GAP_S, TIMING_S = 0.25, 0.0005
WHOLE_S = 3600.0  # longer than any log here: one window
TIMINGS = ["solve_us"]  # wall-clock measurements, different in every run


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


def test_a_replay_in_small_windows_writes_the_samples_and_summary_of_a_whole_log_replay(field_log, tmp_path):
    registry = champion_registry(tmp_path / "models", Robot.from_yaml(PAPER_YAML))
    outs = {}
    for window_s in (burst_window_s(field_log), WHOLE_S):
        outs[window_s] = tmp_path / f"out{window_s:.3f}"
        done = replay("run", field_log, "--registry", registry, "--out", outs[window_s], "--window-s", window_s)
        assert done.returncode == 0, done.stderr
    small, whole = (pq.read_table(out / "samples.parquet").drop_columns(TIMINGS).to_pandas() for out in outs.values())
    assert len(small) > 300 and small.equals(whole)  # NaN where NaN, every other value to the bit
    small_summary, whole_summary = (json.loads((out / "summary.json").read_text()) for out in outs.values())
    for summary in (small_summary, whole_summary):
        summary.pop("latency_us")
    assert small_summary == whole_summary
    refused = replay("run", field_log, "--registry", registry, "--window-s", "0")
    assert refused.returncode == 2 and "--window-s" in refused.stderr and "Traceback" not in refused.stderr
