"""A log's field samples, read a window at a time (recorder/windows.py): the same samples as synchronising the whole
log at once onto its reference times, across a window's edge and a lost burst; a reference time logged twice gives one
sample, the first pose, and is counted and warned of."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kinematics.robot import Robot
from pipeline.sources import field_samples
from recorder.log_format import JOINT_NAMES, TOPIC_JOINTS, TOPIC_REFERENCE, pose_message, stamp
from recorder.mcap_log import LogWriter, run_metadata
from recorder.reader import alignment_spread, read_log, synchronise
from recorder.simulate import Imperfections
from recorder.windows import REPEATED, WINDOW_S, WindowedLog
from replay.run import stream_faults
from testkit.fieldlog import write_field_log
from tests.conftest import PAPER_YAML
from tests.kinematics.test_suspect_cable import readings, walk
from tests.pipeline.test_sources_hostile import pipeline

MAX_GAP_S = 0.25
REPEATS = (10, 25, 39)  # tracker readings logged a second time, 1 m off
START_NS = 1_800_000_000_000_000_000


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot.from_yaml(PAPER_YAML)


def test_field_samples_of_a_log_longer_than_a_window_are_the_whole_logs_bit_for_bit(tmp_path, robot):
    log = write_field_log(tmp_path / "walk.mcap", PAPER_YAML, WINDOW_S + 15.0, imperfections=Imperfections())
    streams = read_log(log)
    assert len(np.unique(streams.reference_times)) == len(streams.reference_times), "a log with repeated stamps"
    q10, valid = synchronise(streams, streams.reference_times, MAX_GAP_S)
    keep = valid & np.all(np.isfinite(streams.reference_poses), axis=1)
    assert 0 < keep.sum() < len(keep), "the log's imperfections leave some samples invalid"
    times = streams.reference_times[keep]
    assert times[0] < times[0] + WINDOW_S * 1e9 < times[-1], "the samples span a window's edge"
    samples = field_samples(log, robot, MAX_GAP_S, strict=True)
    np.testing.assert_array_equal(samples.time_ns, times)
    np.testing.assert_array_equal(samples.lengths, q10[keep, :4])
    np.testing.assert_array_equal(samples.q, q10[keep, 4:])
    np.testing.assert_array_equal(samples.poses, streams.reference_poses[keep])
    np.testing.assert_array_equal(samples.spread, alignment_spread(streams, times, robot.noise.timing_s))
    assert samples.lineage["samples"] == keep.sum() and samples.lineage["dropped"] == (~keep).sum()
    assert "repeated" not in samples.lineage


@pytest.fixture(scope="module")
def repeating_log(tmp_path_factory, robot) -> Path:
    """2 s of encoders at 100 Hz and a tracker at 20 Hz, three of whose readings are logged again, 1 m off."""
    _, poses = walk(robot, 200)
    q = readings(robot, poses, robot.noise, 4)
    path = tmp_path_factory.mktemp("repeating") / "repeating.mcap"
    writer = LogWriter(path, PAPER_YAML.read_bytes(), run_metadata(robot_config_hash=robot.content_hash), START_NS)
    for k, (row, pose) in enumerate(zip(q, poses)):
        t = START_NS + k * 10_000_000
        joints = {"name": list(JOINT_NAMES), "position": row.tolist(), "velocity": [], "effort": []}
        writer.write(TOPIC_JOINTS, {"header": {"stamp": stamp(t), "frame_id": "test"}, **joints}, t, t)
        if k % 5 == 0:
            writer.write(TOPIC_REFERENCE, pose_message(t, "tracker", *pose.tolist()), t, t)
        if k % 5 == 0 and k // 5 in REPEATS:
            writer.write(TOPIC_REFERENCE, pose_message(t, "tracker", *(pose + [1.0, 0.0, 0.0]).tolist()), t, t)
    writer.close(run_metadata())
    return path


def test_a_reference_time_logged_twice_gives_one_sample_with_the_first_pose(repeating_log, robot):
    samples = field_samples(repeating_log, robot, MAX_GAP_S, strict=True)
    _, poses = walk(robot, 200)
    tracked = poses[::5]
    np.testing.assert_array_equal(samples.time_ns, START_NS + np.arange(len(tracked)) * 50_000_000)
    streams = read_log(repeating_log)
    assert len(streams.reference_times) == len(tracked) + len(REPEATS)
    _, first = np.unique(streams.reference_times, return_index=True)
    np.testing.assert_array_equal(samples.poses, streams.reference_poses[first])
    np.testing.assert_allclose(samples.poses, tracked, rtol=0, atol=1e-15)  # phi back from its quaternion: an ulp
    assert samples.lineage["repeated"] == len(REPEATS) and samples.lineage["dropped"] == 0
    replayed = WindowedLog(repeating_log)
    assert len(np.concatenate([w.times for w in replayed.windows(0.3, MAX_GAP_S, robot.noise.timing_s)])) == len(tracked)
    assert f"{len(REPEATS)} {REPEATED}" in stream_faults(replayed.tally), "replay run warns of them too"


def test_build_dataset_warns_of_repeated_reference_times(repeating_log, tmp_path):
    done = pipeline("build-dataset", "--log", repeating_log, "--no-synthetic", "--store", tmp_path / "s")
    assert done.returncode == 0, done.stderr
    assert f"{repeating_log}: {len(REPEATS)} {REPEATED}" in " ".join(done.stderr.split())
