"""End to end on loopback: simulate, record, read back."""

from __future__ import annotations

import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from kinematics.robot import Robot
from recorder.calibration import Calibration
from recorder.info import describe
from recorder.reader import DamagedLogWarning, decode_topics, raw_frames, read_log, synchronise
from recorder.salvage import salvage
from recorder.simulate import CLEAN, DEFAULT_RATES, Imperfections, make_truth, schedule, send
from recorder.wire import SOURCES, Frame, decode, encode
from tests.conftest import PAPER_YAML
from tests.recorder.helpers import BIN, RecorderProcess, record


@pytest.fixture(scope="module")
def robot():
    return Robot.from_yaml(PAPER_YAML)


def frame_ids(blobs):
    decoded = [decode(b) for b in blobs]
    return [(d.source.id, d.sequence) for d in decoded if isinstance(d, Frame)]


@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_every_delivered_frame_is_logged_and_calibrated_to_encoder_resolution(tmp_path, robot, transport):
    truth = make_truth(robot, "walk", 2.0, seed=1)
    epoch = time.time_ns()
    frames = schedule(robot, truth, CLEAN, DEFAULT_RATES, seed=2, epoch_ns=epoch)
    recorder = RecorderProcess(tmp_path, "--bridge", "B7", "--cables", "C12,C13", "--note", "test run")
    send(frames, recorder.addresses[transport], transport, speed=1.0)
    time.sleep(0.3)
    paths, _err = recorder.stop()
    assert len(paths) == 1
    raw = [decode(blob) for _, blob in raw_frames(paths[0])]
    assert sorted((f.source.id, f.sequence) for f in raw) == sorted(frame_ids(f.frame for f in frames))

    streams = read_log(paths[0])
    assert not streams.damaged
    assert streams.run["bridge_id"] == "B7" and streams.run["cable_ids"] == "C12,C13"
    assert streams.run["robot_config_hash"] == robot.content_hash
    assert streams.robot_yaml == PAPER_YAML.read_bytes()
    calibration = Calibration(robot.config)
    # Each joint value is the truth at its frame's source time, to half a tick (quantisation).
    for anchor in range(1, 5):
        source_s = np.array([(f.source_time_ns - epoch) / 1e9 for f in raw if f.source.id == anchor])
        pose, config = truth.at(source_s)
        wheel_res, winch_res = calibration.resolution(anchor)
        _, l = streams.joints[f"l{anchor}"]
        _, u = streams.joints[f"u{anchor}"]
        assert np.max(np.abs(l - robot.inverse(pose, config)[:, anchor - 1])) <= winch_res / 2 + 1e-12
        assert np.max(np.abs(u - config[:, anchor - 1])) <= wheel_res / 2 + 1e-12
    source_s = np.array([(f.source_time_ns - epoch) / 1e9 for f in raw if f.source.name == "tracker"])
    assert np.allclose(streams.reference_poses, truth.at(source_s)[0], rtol=0, atol=1e-12)
    # On loopback the stamps (source time plus the estimated offset) stay within a few ms of it.
    t_l1, _ = streams.joints["l1"]
    source_ns = np.array([f.source_time_ns for f in raw if f.source.id == 1])
    assert np.ptp(t_l1 - source_ns) < 20e6


def test_imperfect_run_counts_loss_duplicates_and_reordering(tmp_path, robot):
    truth = make_truth(robot, "zigzag", 4.0, seed=3)
    imperfect = Imperfections(loss=0.02, duplicate=0.02, reorder=0.02, burst=0.002)
    frames = schedule(robot, truth, imperfect, DEFAULT_RATES, seed=4, epoch_ns=time.time_ns())
    recorder = RecorderProcess(tmp_path)
    send(frames, recorder.addresses["udp"], "udp", speed=10.0)
    time.sleep(0.3)
    paths, _err = recorder.stop(signal.SIGTERM)
    sent = frame_ids(f.frame for f in frames)
    unique = set(sent)
    logged = frame_ids(blob for _, blob in raw_frames(paths[0]))
    assert sorted(logged) == sorted(unique)
    summary = describe(paths[0])["end"]["summary"]
    assert summary["rejected"].get("duplicate", 0) == len(sent) - len(unique)
    for name, counts in summary["sources"].items():
        ids = sorted(s for src, s in unique if SOURCES[src].name == name)
        expected_lost = (ids[-1] - ids[0] + 1) - len(ids)
        assert counts["lost"] == expected_lost, name
        assert counts["received"] == len(ids)


def test_reader_synchronises_without_inventing_samples(tmp_path, robot):
    truth = make_truth(robot, "line", 2.0, seed=5)
    frames = schedule(robot, truth, CLEAN, DEFAULT_RATES, seed=6, epoch_ns=time.time_ns())
    dropped = [f for f in frames if not (decode(f.frame).source.id == 3 and 100 <= decode(f.frame).sequence < 130)]
    paths = record(tmp_path, dropped)
    streams = read_log(paths[0])
    q, valid = synchronise(streams, streams.reference_times, max_gap_s=0.15)  # inclinometers: 10 Hz
    assert valid.sum() > 0.6 * len(valid)
    assert np.all(np.isnan(q[~valid]))
    t3, _ = streams.joints["l3"]
    hole = (streams.reference_times > t3[99]) & (streams.reference_times < t3[100])
    assert hole.sum() >= 4 and not valid[hole].any()  # 0.3 s without anchor 3: no pose there


def test_info_and_cli_summary(tmp_path, robot):
    recorder = RecorderProcess(tmp_path, "--note", "cli")
    sim = subprocess.run(
        [
            str(BIN / "recorder"),
            "simulate",
            "--to",
            "{}:{}".format(*recorder.addresses["udp"]),
            "--duration",
            "2",
            "--speed",
            "10",
            "--clean",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert sim.returncode == 0, sim.stderr
    time.sleep(0.3)
    paths, err = recorder.stop()
    assert "anchor1: received 200" in err
    info = subprocess.run([str(BIN / "recorder"), "info", str(paths[0])], capture_output=True, text=True, timeout=60)
    assert info.returncode == 0 and "complete" in info.stdout and "/squad/joint_states" in info.stdout
    described = describe(paths[0])
    assert described["topics"]["/squad/raw"]["messages"] == int(sim.stderr.split("sent ")[-1].split()[0])
    assert described["run"]["operator_note"] == "cli"


def test_clock_offsets_are_removed_from_the_stamps(tmp_path, robot):
    """Sources whose clocks are off by up to 0.5 s: the measurement stamps land on the
    recorder's clock (within network delay), the raw frames keep the source's own time."""
    truth = make_truth(robot, "line", 2.0, seed=7)
    frames = schedule(
        robot, truth, Imperfections(**{**vars(CLEAN), "clock_offset_ms": 500.0}), DEFAULT_RATES, seed=8, epoch_ns=time.time_ns()
    )
    paths = record(tmp_path, frames)
    raw = [(receive_ns, decode(blob)) for receive_ns, blob in raw_frames(paths[0])]
    joints = decode_topics(salvage(paths[0]), ("/squad/joint_states",))["/squad/joint_states"]
    skews, offsets = [], []
    for name in ("anchor1", "anchor2", "inclinometer_alpha"):
        frames_of = [(r, f.source_time_ns) for r, f in raw if f.source.name == name]
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in joints if m.header.frame_id == name]
        assert len(frames_of) == len(stamps)  # one measurement per accepted frame, in the same order
        skews += [abs(r - s) for (r, _), s in zip(frames_of, stamps)]
        offsets += [abs(r - src) for r, src in frames_of]
    assert max(offsets) > 0.05e9  # the sources' clocks really are off
    assert np.median(skews) < 5e6 and max(skews) < 50e6


def test_runs_split_by_duration_into_self_describing_files(tmp_path, robot):
    frames = schedule(robot, make_truth(robot, "line", 3.0, 9), CLEAN, DEFAULT_RATES, 9, time.time_ns())
    paths = record(tmp_path, frames, "--split-duration", "1")
    assert len(paths) >= 3
    total = 0
    for index, path in enumerate(paths):
        streams = read_log(path)
        assert streams.robot_yaml == PAPER_YAML.read_bytes() and streams.run["split_index"] == str(index)
        total += len(raw_frames(path))
    assert total == len(frames)


def test_a_damaged_log_is_read_with_a_warning(tmp_path, robot):
    frames = schedule(robot, make_truth(robot, "line", 2.0, 10), CLEAN, DEFAULT_RATES, 10, time.time_ns())
    recorder = RecorderProcess(tmp_path)
    send(frames, recorder.addresses["udp"], "udp", speed=1.0)
    time.sleep(1.2)
    recorder.kill()
    with pytest.warns(DamagedLogWarning, match="not closed properly"):
        streams = read_log(recorder.log)
    assert streams.damaged and len(streams.joints["l1"][0]) > 100
    bad = subprocess.run(
        [str(BIN / "recorder"), "recover", str(PAPER_YAML), "--out", str(tmp_path / "x.mcap")], capture_output=True, text=True
    )
    assert bad.returncode == 1 and "is not an MCAP log" in bad.stderr and "Traceback" not in bad.stderr


def test_user_mistakes_get_clear_errors(tmp_path):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    run = subprocess.run(
        [str(BIN / "recorder"), "record", "--out", str(blocked), "--udp-port", "0", "--duration", "1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 1 and f"cannot write logs to {blocked}" in run.stderr and "Traceback" not in run.stderr
    run = subprocess.run(
        [str(BIN / "recorder"), "simulate", "--to", "localhost", "--duration", "0.1"], capture_output=True, text=True, timeout=60
    )
    assert run.returncode == 2 and "expected HOST:PORT" in run.stderr


def test_runs_split_by_size(tmp_path, robot):
    frames = schedule(robot, make_truth(robot, "line", 4.0, 11), CLEAN, DEFAULT_RATES, 11, time.time_ns())
    paths = record(tmp_path, frames, "--split-size-mb", "0.02")
    assert len(paths) >= 2
    assert sum(len(raw_frames(p)) for p in paths) == len(frames)
    # A file is closed at the first flush past the size, so none is far beyond it.
    assert all(p.stat().st_size < 0.02e6 + 64e3 for p in paths[:-1])


def test_the_recorder_listens_on_loopback_unless_told_otherwise(tmp_path):
    """The ready file, like the banner, reports the bound socket's own port (getsockname), so this is where it listens."""
    default = RecorderProcess(tmp_path / "default")
    assert {host for host, _ in default.addresses.values()} == {"127.0.0.1"} and set(default.addresses) == {"udp", "tcp"}
    default.stop()
    everywhere = RecorderProcess(tmp_path / "any", "--bind", "0.0.0.0")
    assert {host for host, _ in everywhere.addresses.values()} == {"0.0.0.0"}
    everywhere.stop()


def test_the_ready_file_names_the_free_ports_picked_and_frames_sent_there_are_recorded(tmp_path):
    """`--ready-file` with `--udp-port 0 --tcp-port 0` (docs/log-format.md, version 1)."""
    recorder = RecorderProcess(tmp_path)
    ready = recorder.ready
    assert set(ready) == {"version", "pid", "listen", "out", "log"} and ready["version"] == 1
    assert ready["pid"] == recorder.process.pid and ready["out"] == str(tmp_path)
    assert [(b["transport"], b["host"]) for b in ready["listen"]] == [("udp", "127.0.0.1"), ("tcp", "127.0.0.1")]
    udp, tcp = recorder.addresses["udp"], recorder.addresses["tcp"]
    assert udp[1] > 0 and tcp[1] > 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        sender.sendto(encode(1, 0, time.time_ns(), (74_000, 56_635)), udp)
    with socket.create_connection(tcp, timeout=10) as sender:
        sender.sendall(encode(2, 0, time.time_ns(), (74_000, 56_635)))
    time.sleep(0.3)
    paths, err = recorder.stop()
    assert paths == [Path(ready["log"])]
    assert f"listening on udp://127.0.0.1:{udp[1]}" in err and f"listening on tcp://127.0.0.1:{tcp[1]}" in err
    assert sorted(frame_ids(b for _, b in raw_frames(paths[0]))) == [(1, 0), (2, 0)]


def test_a_ready_file_that_cannot_be_written_refuses_the_run_and_closes_the_log(tmp_path):
    run = subprocess.run(
        [
            str(BIN / "recorder"),
            "record",
            "--out",
            str(tmp_path),
            "--udp-port",
            "0",
            "--no-status",
            "--ready-file",
            str(tmp_path / "missing" / "ready.json"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 1 and "cannot write the ready file" in run.stderr and "Traceback" not in run.stderr
    assert describe(next(tmp_path.glob("*.mcap")))["complete"]


def test_the_recorder_clock_being_set_back_does_not_fold_the_timeline(tmp_path, robot, monkeypatch):
    """The recorder's wall clock is stepped back 30 s mid-run (NTP on a field laptop that just
    found a network): receive times keep running forward, so the log's timeline stays whole."""
    import threading

    from recorder.ingest import Ingest
    from recorder.mcap_log import LogSeries, SplitPolicy
    from recorder.record import Listen, Recorder

    series = LogSeries(tmp_path, "run", PAPER_YAML.read_bytes(), {"robot_config_hash": robot.content_hash}, SplitPolicy())
    recorder = Recorder(Listen("127.0.0.1", 0, None), Ingest(Calibration(robot.config)), series)
    port = recorder.addresses[0].port
    real = time.time_ns

    def send_and_step_the_clock() -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for k in range(150):
            if k == 75:
                monkeypatch.setattr(time, "time_ns", lambda: real() - 30 * 10**9)
            sock.sendto(encode(1, k, 10**18 + k * 10**7, (74_000, 56_635)), ("127.0.0.1", port))
            time.sleep(0.01)

    sender = threading.Thread(target=send_and_step_the_clock)
    sender.start()
    recorder.run(2.5)  # in the main thread: it installs signal handlers
    sender.join(timeout=30)
    received = [t for t, _ in raw_frames(series.paths[0])]
    assert len(received) == 150
    assert np.all(np.diff(received) >= 0) and received[-1] - received[0] < 5 * 10**9
