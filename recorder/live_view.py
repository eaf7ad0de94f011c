"""`recorder record --view`, the view's side: a process of its own (`python -m recorder.live_view TARGET ROBOT
ESTIMATE`, started by `recorder.view_feed`) that draws the squad in Rerun as the recorder's updates arrive on stdin.

TARGET is `spawn` (the native viewer), `serve` (a web viewer on 127.0.0.1) or a FILE.rrd. Its first frame on stdout
says ("ready", what it opened) or ("refused", why). The scene is the replay's (recorder/rerun_scene.py) on the
timeline "time" (the recorder's clock): with the live estimate, at each estimated sample, the stay cables, anchors and
driving cables of that sample's q and the cascade's platform (none where the verdict is not CONVERGED), with
`series/residual_um` and `series/verdict`; without it, the stay cables and anchors of the newest readings. Once a
complete q is known the blueprint follows: the overview within bounds fixed by that first q, the plots, and the
per-source health (`health/<quantity>/<source>`: frames in the last second, lost, seconds since the last frame, clock
offset) with the view updates the recorder dropped so far (`health/view_dropped`).
"""

from __future__ import annotations

import atexit
import math
import os
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from kinematics.fk import Verdict
from kinematics.robot import Robot
from recorder.live_process import Frames, write_item
from recorder.log_format import JOINT_NAMES, TOPIC_ESTIMATED, TOPIC_ESTIMATOR_STATUS
from recorder.rerun_scene import (
    ESTIMATE_COLOURS,
    Indexes,
    free_port,
    log_frame_and_legend,
    overview,
    plot,
    rerun_binary,
    scene_bounds,
    send_context,
    send_estimate,
    send_scalars,
    start_web_viewer,
    stop_process,
    style_context,
    style_estimate,
    style_series,
    verdict_plot,
    wait_listening,
)
from recorder.wire import SOURCES

APPLICATION_ID = "cablesquad-record"
TIMELINES = ("time",)
HEALTH = {
    "rate_hz": "frames in the last second",
    "lost": "frames lost (sequence gaps)",
    "silence_s": "seconds since the last frame",
    "clock_offset_ms": "clock offset, receive - source (ms)",
}
SOURCE_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75), (0, 0, 0)]
DROPPED_COLOUR = (120, 120, 120)
SPAWN_TIMEOUT_S = 15.0  # how long the native viewer may take to open its window and listen
FLUSH_S = 10.0  # at the end, how long the data still buffered may take to reach the file or viewer


def open_target(rec: rr.RecordingStream, target: str) -> str:
    """Connect `rec` to `target` and say what was opened; a RuntimeError (Rerun's) when it cannot be."""
    if target == "spawn":
        port = spawn_viewer()
        rec.connect_grpc(f"rerun+http://127.0.0.1:{port}/proxy")
        return f"live view in the Rerun viewer (gRPC on 127.0.0.1:{port})"
    if target == "serve":
        process, grpc_port, web_port = start_web_viewer("for the live view")
        atexit.register(stop_process, process)
        uri = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        rec.connect_grpc(uri)
        return f"live view: http://127.0.0.1:{web_port}/?url={quote(uri, safe='')}"
    rec.save(target)
    return f"live view written to {target}"


def spawn_viewer() -> int:
    """The native viewer, bound to loopback and detached (it outlives the recording, as `replay run --spawn`'s does):
    its gRPC port once it listens; a RuntimeError with its last words when it exits first or does not listen within
    SPAWN_TIMEOUT_S (no display, no viewer binary)."""
    port = free_port()
    argv = [rerun_binary(), "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen"]
    with tempfile.TemporaryFile() as output:  # the viewer's log (the viewer keeps writing to it as long as it runs)
        try:
            process = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=output, stderr=subprocess.STDOUT, start_new_session=True
            )
        except OSError as exc:
            raise RuntimeError(f"cannot start the Rerun viewer {argv[0]}: {exc.strerror or exc}") from None
        if not wait_listening(process, port, SPAWN_TIMEOUT_S):
            stop_process(process)
            output.seek(0)
            said = output.read().decode(errors="replace").strip().splitlines() or ["nothing said"]
            raise RuntimeError(f"the Rerun viewer did not start (no display?): {said[-1]}")
    return port


class LiveView:
    """Draws the recorder's updates (`recorder.view_feed.ViewFeed`) into `rec` for `robot`, with the cascade's
    estimates when `estimate`."""

    def __init__(self, rec: rr.RecordingStream, robot: Robot, estimate: bool) -> None:
        self.rec, self.robot = rec, robot
        self.names = ["cascade"] if estimate else []
        self.readings: dict[str, float] = {}
        self.bounds: np.ndarray | None = None
        self.last_pose: np.ndarray | None = None  # of the last estimated sample (NaN: none), for the trajectory
        style_context(rec)
        for name in self.names:
            style_estimate(rec, name)
        cascade = ESTIMATE_COLOURS["cascade"]
        style_series(rec, "series/residual_um", cascade, "residual (µm)")
        style_series(rec, "series/verdict", cascade, "verdict", rr.components.InterpolationMode.StepAfter)
        for source, colour in zip(SOURCES.values(), SOURCE_COLOURS):
            for quantity in HEALTH:
                style_series(rec, f"health/{quantity}/{source.name}", colour, source.name)
        style_series(rec, "health/view_dropped", DROPPED_COLOUR, "view updates dropped")

    def draw(self, update: dict) -> None:
        """One update: its estimates, readings and health."""
        self._estimates(update["records"])
        if not self.names and update["readings"]:
            self._readings(update["time_ns"], update["readings"])
        if update["health"] is not None:
            time_ns, rows = update["health"]
            self._health(time_ns, rows, update["dropped"])

    def _estimates(self, records: list[tuple]) -> None:
        """The samples of the estimator's records: q, verdict and residual from each status, the pose where written."""
        poses = {published: message["pose"] for topic, message, _, published in records if topic == TOPIC_ESTIMATED}
        samples = [(published, message) for topic, message, _, published in records if topic == TOPIC_ESTIMATOR_STATUS]
        if not samples:
            return
        times = np.array([t for t, _ in samples], dtype=np.int64)
        values = [{kv["key"]: kv["value"] for kv in message["status"][0]["values"]} for _, message in samples]
        q = np.array([[float(x) for x in v["q"].split(",")] for v in values])
        pose = np.array([_planar(poses[t]) if t in poses else [math.nan] * 3 for t in times.tolist()])
        indexes = _at(times)
        self._bound(q[:, 4:])
        send_context(self.rec, self.robot, q[:, 4:], pose, indexes)
        send_estimate(self.rec, self.robot, "cascade", pose, indexes)
        if self.last_pose is not None and np.isfinite(self.last_pose).all() and np.isfinite(pose[0]).all():
            segment = np.stack([self.last_pose[:2], pose[0, :2]])[None]
            columns = rr.LineStrips2D.columns(strips=segment)
            self.rec.send_columns("scene/cascade/trajectory", indexes=indexes.at(np.array([0])), columns=columns, strict=True)
        self.last_pose = pose[-1]
        residual_um = np.array([float(v["residual_mm"]) * 1e3 for v in values])
        send_scalars(self.rec, "series/residual_um", indexes, residual_um)
        verdict = np.array([float(Verdict[v["verdict"].upper()]) for v in values])
        send_scalars(self.rec, "series/verdict", indexes, verdict)

    def _readings(self, time_ns: int, readings: dict[str, float]) -> None:
        """Stay cables and anchors of the newest readings, once every joint has one."""
        self.readings.update(readings)
        if len(self.readings) < len(JOINT_NAMES):
            return
        configs = np.array([[self.readings[name] for name in JOINT_NAMES[4:]]])
        self._bound(configs)
        send_context(self.rec, self.robot, configs, np.full((1, 3), math.nan), _at(np.array([time_ns])))

    def _health(self, time_ns: int, rows: list[tuple], dropped: int) -> None:
        indexes = _at(np.array([time_ns]))
        for name, *numbers in rows:
            for quantity, value in zip(HEALTH, numbers):
                send_scalars(self.rec, f"health/{quantity}/{name}", indexes, np.array([value], dtype=float))
        send_scalars(self.rec, "health/view_dropped", indexes, np.array([dropped], dtype=float))

    def _bound(self, configs: np.ndarray) -> None:
        """At the first complete configuration: the frame, legend and blueprint, within bounds around it."""
        known = configs[np.all(np.isfinite(configs), axis=1)]
        if self.bounds is not None or not len(known):
            return
        self.bounds = scene_bounds(self.robot, known[:1], [])
        log_frame_and_legend(self.rec, self.names, self.bounds)
        self.rec.send_blueprint(blueprint(self.names, self.bounds))


def blueprint(names: list[str], bounds: np.ndarray) -> rrb.Blueprint:
    """The overview beside the estimate's plots (with `names`) and a column of per-source health plots."""
    health = [
        rrb.TimeSeriesView(origin=f"health/{quantity}", name=title, plot_legend=rrb.PlotLegend(visible=True))
        for quantity, title in HEALTH.items()
    ]
    health.append(plot("health/view_dropped", "view updates dropped (the log drops none)"))
    columns: list[rrb.View | rrb.Container] = [overview(names, bounds, TIMELINES)]
    if names:
        columns.append(rrb.Vertical(plot("series/residual_um", "residual (µm)"), verdict_plot()))
    columns.append(rrb.Vertical(*health))
    return rrb.Blueprint(
        rrb.Horizontal(*columns, column_shares=[3] + [2] * (len(columns) - 1)),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
    )


def _at(times_ns: np.ndarray) -> Indexes:
    """The timeline "time" at `times_ns` (the recorder's clock, ns since the epoch)."""
    return Indexes(time=("timestamp", np.asarray(times_ns, dtype=np.int64).astype("datetime64[ns]")))


def _planar(pose: dict) -> list[float]:
    """(x, y, phi) of a planar PoseStamped's pose (a rotation about z)."""
    p, q = pose["position"], pose["orientation"]
    return [p["x"], p["y"], 2.0 * math.atan2(q["z"], q["w"])]


def serve(target: str, robot_yaml: Path, estimate: bool) -> None:
    """The view process: ("ready", what) or ("refused", why) to stdout, then updates from stdin until it closes,
    then what Rerun still buffers out to its sink (at most FLUSH_S; a viewer closed meanwhile is one warning)."""
    rec = rr.RecordingStream(APPLICATION_ID)
    try:
        opened = open_target(rec, target)
    except RuntimeError as exc:
        write_item(("refused", str(exc).splitlines()[0]))
        return
    view = LiveView(rec, Robot.from_yaml(robot_yaml), estimate)
    write_item(("ready", opened))
    frames = Frames()
    while data := os.read(sys.stdin.fileno(), 1 << 20):
        for chunk in frames.feed(data):
            view.draw(pickle.loads(chunk))
    try:
        rec.flush(timeout_sec=FLUSH_S)
    except RuntimeError as exc:  # the viewer was closed: the recording went on, the view has nowhere to go
        print(f"warning: the live view ends without its viewer ({str(exc).splitlines()[0]})", file=sys.stderr)
    finally:
        rec.disconnect()


if __name__ == "__main__":
    serve(sys.argv[1], Path(sys.argv[2]), sys.argv[3] == "1")
