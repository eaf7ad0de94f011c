"""`recorder record --estimate`: the cascade on the live streams writes, for each sample of its grid, the pose that
the estimator gives for the q replay builds from the log at that time (bit for bit), and refuses bad models at start."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from kinematics.robot import Robot
from recorder.live_estimate import load_estimator
from recorder.log_format import TOPIC_ESTIMATED, TOPIC_ESTIMATOR_STATUS, stamp_ns
from recorder.reader import alignment_spread, raw_frames, read_log, synchronise
from recorder.simulate import CLEAN, DEFAULT_RATES, make_truth, schedule, send
from testkit.quick_model import champion_registry
from testkit.recorder import paced_send, walk_frames
from tests.conftest import PAPER_YAML
from tests.recorder.helpers import BIN, RecorderProcess, record

RATE_HZ = 20
PERIOD_NS = 1_000_000_000 // RATE_HZ
PACE_FRAMES_PER_S = 4 * 440  # four robots' worth: a pace a loaded 2-core machine takes (the rated 20,000 is the bench's)
PACE_S = 2.0


@pytest.fixture(scope="module")
def registry(tmp_path_factory):
    return champion_registry(tmp_path_factory.mktemp("live-models") / "models", Robot.from_yaml(PAPER_YAML))


def decoded(log, topic: str) -> list:
    with open(log, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        return [message for _, _, _, message in reader.iter_decoded_messages(topics=[topic])]


def floats(values: dict[str, str], key: str) -> np.ndarray:
    return np.array([float(text) for text in values[key].split(",")])


def test_live_poses_are_the_estimators_for_the_q_replay_builds_at_the_same_times(tmp_path, registry):
    robot = Robot.from_yaml(PAPER_YAML)
    frames = schedule(robot, make_truth(robot, "line", 2.0, seed=4), CLEAN, DEFAULT_RATES, seed=5, epoch_ns=time.time_ns())
    [log] = record(tmp_path, frames, "--estimate", "--registry", str(registry))
    statuses = decoded(log, TOPIC_ESTIMATOR_STATUS)
    poses = {stamp_ns(m.header.stamp): m.pose for m in decoded(log, TOPIC_ESTIMATED)}
    values = [{kv.key: kv.value for kv in m.status[0].values} for m in statuses]
    times = np.array([stamp_ns(m.header.stamp) for m in statuses], dtype=np.int64)
    assert len(times) >= 20, "fewer than half the grid's samples of 2 s were estimated"
    assert np.all(np.diff(times) % PERIOD_NS == 0) and np.all(np.diff(times) > 0)

    estimator = load_estimator(robot, registry, "champion")
    streams = read_log(log)
    q, valid = synchronise(streams, times)
    spread = alignment_spread(streams, times, estimator.noise.timing_s)
    assert valid.all()
    np.testing.assert_array_equal(np.array([floats(v, "q") for v in values]), q)
    # The spread's slopes are differences of stamps in seconds since the first reading held: the log's first live,
    # the window's first in replay. Those seconds round differently by ~1e-16 s per second of origin, over steps of
    # 10 ms: ~1e-14 relative; 1e-12 leaves room for origins 100 s apart.
    np.testing.assert_allclose(np.array([floats(v, "spread") for v in values]), spread, rtol=1e-12, atol=0)

    converged = 0
    for i, t_ns in enumerate(times):
        again = estimator.estimate_one(q[i], spread[i])
        assert values[i]["verdict"] == again.verdict.name.lower()
        assert (t_ns in poses) is again.converged
        if again.converged:
            converged += 1
            x, y, phi = again.pose
            pose = poses[t_ns]
            assert (pose.position.x, pose.position.y) == (x, y)
            assert (pose.orientation.z, pose.orientation.w) == (math.sin(phi / 2), math.cos(phi / 2))
    assert converged > len(times) / 2


def run_record(*options: str) -> subprocess.CompletedProcess:
    argv = [str(BIN / "recorder"), "record", "--udp-port", "0", "--duration", "0.5", "--no-status", *options]
    return subprocess.run(argv, capture_output=True, text=True, timeout=60)


def test_no_model_in_the_registry_is_one_line_and_recording_without_estimate_still_works(tmp_path):
    out = tmp_path / "logs"
    done = run_record("--out", str(out), "--estimate", "--registry", str(tmp_path / "empty"))
    assert done.returncode == 1 and "Traceback" not in done.stderr
    [line] = [line for line in done.stderr.splitlines() if line.startswith("Error: ")]
    assert line.startswith(f"Error: --estimate: {tmp_path / 'empty'}: no version or alias 'champion'")
    assert line.endswith("record without --estimate, or name a model of this robot (--model)")
    assert not out.exists()
    assert run_record("--out", str(out), "--registry", str(tmp_path / "empty")).returncode == 0


def test_a_model_for_another_robot_is_refused_at_start(tmp_path, registry):
    other = tmp_path / "other.yaml"
    text = PAPER_YAML.read_text().replace("name: paper-table3", "name: other-robot").replace("[0.23, 0.0]", "[0.24, 0.0]")
    other.write_text(text)  # another geometry: s2 = 24 cm
    done = run_record("--out", str(tmp_path / "logs"), "--robot", str(other), "--estimate", "--registry", str(registry))
    assert done.returncode == 1 and "Traceback" not in done.stderr
    [line] = [line for line in done.stderr.splitlines() if line.startswith("Error: ")]
    assert "was trained for robot 'paper-table3'" in line and "not for robot 'other-robot'" in line
    assert not (tmp_path / "logs").exists()


def test_json_output_counts_the_live_estimates(tmp_path, registry):
    done = run_record("--out", str(tmp_path), "--estimate", "--registry", str(registry), "--json")
    assert done.returncode == 0, done.stderr
    estimated = json.loads(done.stdout)["estimated"]
    assert estimated == {"samples": 0, "converged": 0, "model": estimated["model"]} and len(estimated["model"]) == 12


def test_with_estimate_every_frame_sent_is_logged_and_estimated(tmp_path, registry):
    frames = walk_frames(PACE_FRAMES_PER_S, PACE_S, time.time_ns())
    recorder = RecorderProcess(tmp_path, "--estimate", "--registry", str(registry), "--json")
    paced_send(recorder.addresses["udp"], frames, PACE_FRAMES_PER_S)
    time.sleep(0.5)  # the last datagrams in
    recorder.process.send_signal(signal.SIGINT)
    out, err = recorder.process.communicate(timeout=60)
    assert recorder.process.returncode == 0, err
    summary = json.loads(out)
    assert sum(source["received"] for source in summary["sources"].values()) == len(frames)
    assert all(source["lost"] == 0 for source in summary["sources"].values())
    assert summary["estimated"]["samples"] >= RATE_HZ * PACE_S / 2


def test_the_recording_goes_on_when_the_estimator_process_dies(tmp_path, registry):
    robot = Robot.from_yaml(PAPER_YAML)
    frames = schedule(robot, make_truth(robot, "line", 1.0, seed=4), CLEAN, DEFAULT_RATES, seed=5, epoch_ns=time.time_ns())
    recorder = RecorderProcess(tmp_path, "--estimate", "--registry", str(registry))
    [estimator] = recorder.helpers
    os.kill(estimator, signal.SIGKILL)
    send(frames, recorder.addresses["udp"], "udp", 0)
    time.sleep(0.3)
    [log], err = recorder.stop()
    assert "warning: the live estimator stopped (exit status -9); the recording goes on without it" in err
    assert len(raw_frames(log)) == len(frames)
