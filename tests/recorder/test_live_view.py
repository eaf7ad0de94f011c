"""`recorder record --view`: the live Rerun view of a real recording, read back from its .rrd, shows at each live
estimate the q, pose, verdict and residual the log holds, and each second the per-source health the log's
diagnostics hold; a view that cannot open, stops, or falls behind costs the recording nothing (one that falls behind
loses view updates, counted, never a frame)."""

from __future__ import annotations

import json
import math
import os
import queue
import signal
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from kinematics.fk import Verdict
from kinematics.robot import Robot
from recorder.log_format import JOINT_NAMES, TOPIC_DIAGNOSTICS, TOPIC_ESTIMATED, TOPIC_ESTIMATOR_STATUS, TOPIC_JOINTS, stamp_ns
from recorder.reader import raw_frames
from recorder.salvage import salvage
from recorder.simulate import CLEAN, DEFAULT_RATES, make_truth, schedule, send
from recorder.view_feed import PERIOD_S, QUEUE_UPDATES
from recorder.wire import SOURCES
from testkit.recorder import start_recorder
from tests.conftest import PAPER_YAML
from tests.recorder.helpers import RecorderProcess, record
from tests.recorder.test_live_estimate import decoded, floats, registry, run_record  # noqa: F401 (a fixture)

HEALTH = ("rate_hz", "lost", "silence_s", "clock_offset_ms")
FLOAT32 = 2.0**-24  # Rerun keeps positions as float32: the relative rounding of a float64
VIEW_QUEUE_S = QUEUE_UPDATES * PERIOD_S  # how long a stopped view takes to fill the queue
DROPPING = "the live view does not keep up: view updates are dropped (not frames of the log)"


class LiveRecording:
    """The temporal rows of an .rrd by entity and time (ns on the recorder's clock), and its entities."""

    def __init__(self, path: Path) -> None:
        self.rows: dict[str, dict[int, dict]] = defaultdict(dict)
        self.entities: set[str] = set()
        for chunk in RrdReader(path).stream().to_chunks():
            self.entities.add(chunk.entity_path)
            if not chunk.is_static:
                for row in chunk.to_record_batch().to_pylist():
                    self.rows[chunk.entity_path].setdefault(row.pop("time").value, {}).update(row)

    def scalar(self, entity: str, t_ns: int) -> float:
        return self.rows[entity][t_ns]["Scalars:scalars"][0]


def frames(seconds: float) -> list:
    robot = Robot.from_yaml(PAPER_YAML)
    return schedule(robot, make_truth(robot, "line", seconds, seed=4), CLEAN, DEFAULT_RATES, seed=5, epoch_ns=time.time_ns())


def test_the_view_shows_the_logs_live_estimates_and_its_diagnostics(tmp_path, registry):  # noqa: F811
    robot = Robot.from_yaml(PAPER_YAML)
    rrd = tmp_path / "live.rrd"
    [log] = record(tmp_path / "logs", frames(2.0), "--estimate", "--registry", str(registry), "--view", str(rrd))
    view = LiveRecording(rrd)
    scene = {"/scene/stay_cables", "/scene/anchors", "/scene/cables", "/scene/legend", "/scene/frame"}
    cascade = {f"/scene/cascade/{part}" for part in ("platform", "position", "trajectory")}
    health = {f"/health/{quantity}/{source.name}" for quantity in HEALTH for source in SOURCES.values()}
    assert scene | cascade | health | {"/series/residual_um", "/series/verdict", "/health/view_dropped"} <= view.entities

    statuses = {
        stamp_ns(m.header.stamp): {kv.key: kv.value for kv in m.status[0].values} for m in decoded(log, TOPIC_ESTIMATOR_STATUS)
    }
    poses = {stamp_ns(m.header.stamp): m.pose for m in decoded(log, TOPIC_ESTIMATED)}
    assert len(statuses) >= 20 and poses
    assert set(view.rows["/scene/cascade/platform"]) == set(statuses)
    for t_ns, values in statuses.items():
        anchors = robot.anchors(floats(values, "q")[None, 4:])[0]
        np.testing.assert_array_equal(view.rows["/scene/anchors"][t_ns]["Points2D:positions"], anchors.astype(np.float32))
        assert view.scalar("/series/verdict", t_ns) == Verdict[values["verdict"].upper()]
        assert view.scalar("/series/residual_um", t_ns) == float(values["residual_mm"]) * 1e3
        [platform] = view.rows["/scene/cascade/platform"][t_ns]["LineStrips2D:strips"] or [None]
        if t_ns not in poses:
            assert platform is None
            continue
        pose = poses[t_ns]
        x, y, phi = pose.position.x, pose.position.y, 2 * math.atan2(pose.orientation.z, pose.orientation.w)
        [position] = view.rows["/scene/cascade/position"][t_ns]["Points2D:positions"]
        np.testing.assert_array_equal(position, np.float32([x, y]))
        rotation = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
        corners = np.array([x, y]) + robot.attachments @ rotation.T
        # float32 corners of coordinates below 1 m: within one float32 step (2^-24 relative, doubled for phi's rounding)
        np.testing.assert_allclose(platform, np.vstack([corners, corners[:1]]), rtol=0, atol=2 * FLOAT32)

    diagnostics = [(stamp_ns(m.header.stamp), m.status) for m in decoded(log, TOPIC_DIAGNOSTICS)]
    assert len(diagnostics) >= 2
    for t_ns, statuses_ in diagnostics:
        for status in statuses_[:-1]:  # the last one counts rejections
            source, values = status.hardware_id, {kv.key: kv.value for kv in status.values}
            assert view.scalar(f"/health/rate_hz/{source}", t_ns) == int(values["rate_hz"])
            assert view.scalar(f"/health/lost/{source}", t_ns) == int(values["lost"]) == 0
            offset = view.rows[f"/health/clock_offset_ms/{source}"].get(t_ns)
            if values["clock_offset_ms"] == "unknown":
                assert offset is None
            else:  # the log keeps it to 3 decimals
                assert abs(offset["Scalars:scalars"][0] - float(values["clock_offset_ms"])) <= 5e-4
            silence = view.rows[f"/health/silence_s/{source}"].get(t_ns)
            assert silence is None or silence["Scalars:scalars"][0] >= 0
        assert view.scalar("/health/view_dropped", t_ns) == 0
    streaming = [view.scalar("/health/rate_hz/anchor1", t) for t, _ in diagnostics]
    assert max(streaming) >= DEFAULT_RATES[SOURCES[1].kind] - 2  # a whole second of the anchor's 100 Hz


def test_without_estimate_the_view_draws_the_newest_readings(tmp_path):
    robot = Robot.from_yaml(PAPER_YAML)
    rrd = tmp_path / "live.rrd"
    [log] = record(tmp_path / "logs", frames(1.0), "--view", str(rrd))
    view = LiveRecording(rrd)
    assert not any(entity.startswith("/scene/cascade") for entity in view.entities)
    newest = {}
    for message in decoded(log, TOPIC_JOINTS):
        newest.update(zip(message.name, message.position))
    last = max(view.rows["/scene/anchors"])
    anchors = robot.anchors(np.array([[newest[name] for name in JOINT_NAMES[4:]]]))[0]
    np.testing.assert_array_equal(view.rows["/scene/anchors"][last]["Points2D:positions"], anchors.astype(np.float32))


@pytest.mark.parametrize(
    ("target", "env", "why"),
    [
        ("missing/live.rrd", {}, "Failed to create file: No such file or directory"),
        (
            "spawn",
            {"RERUN_CLI_PATH": "/nonexistent/rerun"},
            "cannot start the Rerun viewer /nonexistent/rerun: No such file or directory",
        ),
    ],
    ids=["file in a missing folder", "no viewer binary"],
)
def test_a_view_that_cannot_open_is_a_warning_and_the_recording_loses_nothing(tmp_path, target, env, why):
    sent = frames(1.0)
    view = str(tmp_path / target) if target.endswith(".rrd") else target
    started = start_recorder(
        "--out", str(tmp_path / "logs"), "--udp-port", "0", "--no-status", "--view", view, env={**os.environ, **env}
    )
    send(sent, started.addresses["udp"], "udp", 1.0)
    time.sleep(0.3)
    [log], err = started.stop()
    [line] = [line for line in err.splitlines() if line.startswith("warning: --view:")]
    assert why in line and line.endswith("; recording without the live view")
    assert "Traceback" not in err
    assert len(raw_frames(log)) == len(sent)


@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM], ids=["killed", "terminated"])
def test_the_recording_goes_on_when_the_view_process_dies(tmp_path, how):
    sent = frames(1.0)
    recorder = RecorderProcess(tmp_path / "logs", "--view", str(tmp_path / "live.rrd"))
    [view] = recorder.helpers
    os.kill(view, how)
    send(sent, recorder.addresses["udp"], "udp", 1.0)
    time.sleep(0.3)
    [log], err = recorder.stop()
    warnings = [line for line in err.splitlines() if line.startswith("warning:")]
    assert warnings == [f"warning: the live view stopped (exit status {-how}); the recording goes on without it"]
    assert len(raw_frames(log)) == len(sent)


def lines_of(stream) -> queue.Queue[str]:
    """The lines of `stream` as they come, read by a thread of its own; "" once it closes."""
    lines: queue.Queue[str] = queue.Queue()

    def read() -> None:
        for line in stream:
            lines.put(line)
        lines.put("")

    threading.Thread(target=read, daemon=True).start()
    return lines


def test_a_view_that_falls_behind_loses_view_updates_never_a_frame(tmp_path):
    # The view stopped (SIGSTOP) while frames arrive: its pipe (a page) and then the queue fill, at 20 updates a
    # second, 200 updates in about 10 s; from then on updates are dropped. Sending lasts long enough to see that, then
    # the view goes on (SIGCONT), catches up and shows the count.
    sent = frames(VIEW_QUEUE_S + 8.0)
    rrd = tmp_path / "live.rrd"
    recorder = RecorderProcess(tmp_path / "logs", "--view", str(rrd), "--json")
    [view] = recorder.helpers
    stderr = lines_of(recorder.process.stderr)
    sender = threading.Thread(target=send, args=(sent, recorder.addresses["udp"], "udp", 1.0))
    os.kill(view, signal.SIGSTOP)
    try:
        sender.start()
        said = []
        while DROPPING not in (line := stderr.get(timeout=VIEW_QUEUE_S + 8.0)):
            said.append(line)
    finally:
        os.kill(view, signal.SIGCONT)
    sender.join()
    time.sleep(0.3)
    recorder.process.send_signal(signal.SIGINT)
    summary = json.loads(recorder.process.stdout.read())
    assert recorder.process.wait(timeout=60) == 0
    said += [line, *iter(stderr.get, "")]
    assert [line for line in said if line.startswith("warning:")] == [f"warning: {DROPPING}\n"]

    assert sum(source["received"] for source in summary["sources"].values()) == len(sent)
    assert all(source["lost"] == 0 for source in summary["sources"].values())
    dropped, updates = summary["view"]["dropped"], summary["view"]["updates"]
    assert dropped > 0 and updates > QUEUE_UPDATES
    assert f"live view: {updates} updates sent, {dropped} dropped (view updates only)\n" in said
    [log] = [Path(file["path"]) for file in summary["files"]]
    assert salvage(log).intact
    assert len(raw_frames(log)) == len(sent)
    shown = LiveRecording(rrd).rows["/health/view_dropped"]
    assert shown[max(shown)]["Scalars:scalars"][0] == dropped  # the view's last health: the run's count


def test_a_view_target_that_is_none_of_the_three_is_refused_by_name(tmp_path):
    done = run_record("--out", str(tmp_path / "logs"), "--view", "live.mcap")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "Invalid value for '--view': 'live.mcap': expected spawn, serve or a FILE.rrd" in done.stderr
    assert not (tmp_path / "logs").exists()
