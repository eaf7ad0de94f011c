"""Rerun recording of a replay: the robot in its plane per sample, beside the error, residual,
iteration, solve-time and verdict series, with the blueprint that lays them out.

Everything per sample goes through `send_columns` (one chunk per entity), so a replay of
thousands of samples writes in well under a second. Each per-sample entity has a row at every
sample; where there is nothing to show (a cascade that did not converge, a NaN input) the row is
an empty batch, so a viewer scrubbing time shows nothing there rather than the last good pose.

Trajectories are logged as one segment per sample (from the previous sample to this one, only
where both are known) under `scene/<estimate>/trajectory`, and the blueprint gives those entities
a visible time range from the start to the time cursor: scrubbing shows the path up to that
point. The current position is `scene/<estimate>/position`.
"""

from __future__ import annotations

import atexit
import os
import socket
import subprocess
import tempfile
import time
from pathlib import Path
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import rerun_cli

from cablesquad.atomic import write_file
from kinematics.accuracy import AXES, UNITS
from kinematics.fk import Verdict
from kinematics.robot import Robot
from replay.results import ReplayResult

NO_REFERENCE_NOTE = "no reference pose in this log: estimates, residuals and verdicts only"
ESTIMATE_COLOURS = {"reference": (0, 90, 230), "network": (0, 0, 0), "cascade": (220, 30, 30)}
STAY_COLOUR = (150, 150, 150)
ANCHOR_COLOUR = (230, 140, 0)
CABLE_COLOUR = (90, 90, 90)
BACKGROUND = (255, 255, 255)
LINE_RADIUS_M = 0.003
POINT_RADIUS_M = 0.012
VERDICT_LEGEND = "verdict (" + ", ".join(f"{v.value} {v.name.lower().replace('_', ' ')}" for v in Verdict) + ")"
PER_SI_UNIT = {"mm": 1e3, "deg": float(np.degrees(1.0))}
SERVE_TIMEOUT_S = 30.0

_served: list[subprocess.Popen] = []


def write_recording(path: Path, robot: Robot, result: ReplayResult, *, application_id: str = "cablesquad-replay") -> Path:
    """Write `result` as an `.rrd` recording with its blueprint; returns `path`. The recording is made in memory and
    written atomically by us, so a full disk is an OSError and never a recording cut short (Rerun's file sink writes
    from a thread of its own)."""
    path = Path(path)
    rec = rr.RecordingStream(application_id)
    stream = rr.binary_stream(recording=rec)
    try:
        rec.send_recording_name(result.name)
        rec.send_blueprint(blueprint(result.reference is not None))
        indexes = _Indexes(result)
        _log_scene(rec, robot, result, indexes)
        _log_series(rec, result, indexes)
        if result.reference is None:
            rec.log("note", rr.TextDocument(NO_REFERENCE_NOTE), static=True, strict=True)
        data = stream.read(flush=True)
    finally:
        rec.disconnect()
    return write_file(path, data or b"")


def blueprint(has_reference: bool) -> rrb.Blueprint:
    """The 2D scene beside a column of time series (errors only with a reference)."""
    start, cursor = rrb.TimeRangeBoundary.infinite(), rrb.TimeRangeBoundary.cursor_relative()
    everything_so_far = [rrb.VisibleTimeRange(timeline, start=start, end=cursor) for timeline in ("time", "sample")]
    estimates = ("reference", "network", "cascade") if has_reference else ("network", "cascade")
    scene = rrb.Spatial2DView(
        origin="scene",
        name="scene" if has_reference else "scene (no reference pose)",
        background=BACKGROUND,
        overrides={f"scene/{name}/trajectory": everything_so_far for name in estimates},
    )
    series: list[rrb.View] = []
    if has_reference:
        series += [
            rrb.TimeSeriesView(origin=f"series/error/{axis}_{UNITS[axis]}", name=f"{axis} error ({UNITS[axis]})") for axis in AXES
        ]
    else:
        series.append(rrb.TextDocumentView(origin="note", name="note"))
    series += [
        rrb.TimeSeriesView(origin="series/residual_m", name="residual (m)"),
        rrb.TimeSeriesView(origin="series/iterations", name="iterations"),
        rrb.TimeSeriesView(origin="series/solve_time_us", name="solve time (µs)"),
        rrb.TimeSeriesView(origin="series/verdict", name="verdict"),
    ]
    return rrb.Blueprint(rrb.Horizontal(scene, rrb.Vertical(*series), column_shares=[3, 2]))


class _Indexes:
    """The two timelines of a replay, "time" (seconds since the first sample) and "sample"."""

    def __init__(self, result: ReplayResult) -> None:
        self.seconds = np.asarray(result.seconds, dtype=float)
        self.samples = np.arange(len(result), dtype=np.int64)

    def at(self, rows: np.ndarray | slice = slice(None)) -> list[rr.TimeColumn]:
        return [
            rr.TimeColumn("time", duration=self.seconds[rows]),
            rr.TimeColumn("sample", sequence=self.samples[rows]),
        ]


def _log_scene(rec: rr.RecordingStream, robot: Robot, result: ReplayResult, indexes: _Indexes) -> None:
    configs = np.asarray(result.q, dtype=float)[:, 4:]
    anchors = robot.anchors(configs)
    _send_stay_cables(rec, robot, configs, indexes)
    _send_batches(rec, "scene/anchors", indexes, rr.Points2D, "positions", anchors, _finite_rows(anchors))
    _log_static(
        rec,
        "scene/anchors",
        rr.Points2D.from_fields(colors=ANCHOR_COLOUR, radii=POINT_RADIUS_M, labels=[f"A{i + 1}" for i in range(4)]),
    )

    driven = result.reference if result.reference is not None else result.cascade
    attachments = _attachment_points(robot, driven)
    cables = np.stack([anchors, attachments], axis=2)
    _send_batches(rec, "scene/cables", indexes, rr.LineStrips2D, "strips", cables, _finite_rows(cables))
    _log_static(rec, "scene/cables", rr.LineStrips2D.from_fields(colors=CABLE_COLOUR, radii=LINE_RADIUS_M / 2))

    for name, poses in _estimates(result):
        _send_estimate(rec, robot, name, np.asarray(poses, dtype=float), indexes, result)


def _send_stay_cables(rec: rr.RecordingStream, robot: Robot, configs: np.ndarray, indexes: _Indexes) -> None:
    """Each stay cable from its base point along its inclination, past its farthest anchor."""
    strips = []
    for column in (0, 1):
        riders = robot.angle_column == column
        base = robot.base[np.argmax(riders)]
        u = configs[:, :4][:, riders]
        reach = (np.max(u[np.isfinite(u)]) if np.isfinite(u).any() else 0.0) + 2 * robot.platform_radius
        theta = configs[:, 4 + column]
        tip = base + reach * np.stack([-np.cos(theta), np.sin(theta)], axis=1)
        strips.append(np.stack([np.broadcast_to(base, tip.shape), tip], axis=1))
    strips = np.stack(strips, axis=1)
    _send_batches(rec, "scene/stay_cables", indexes, rr.LineStrips2D, "strips", strips, _finite_rows(strips))
    _log_static(
        rec,
        "scene/stay_cables",
        rr.LineStrips2D.from_fields(colors=STAY_COLOUR, radii=LINE_RADIUS_M, labels=["stay cable alpha", "stay cable beta"]),
    )


def _send_estimate(
    rec: rr.RecordingStream, robot: Robot, name: str, poses: np.ndarray, indexes: _Indexes, result: ReplayResult
) -> None:
    """Platform outline and current position per sample, and the trajectory segment by segment."""
    known = np.all(np.isfinite(poses), axis=1)
    colour = ESTIMATE_COLOURS[name]
    outline = _outline(robot, poses)[:, None]
    labels = _platform_labels(name, result)
    _send_batches(rec, f"scene/{name}/platform", indexes, rr.LineStrips2D, "strips", outline, known, labels=labels)
    _log_static(rec, f"scene/{name}/platform", rr.LineStrips2D.from_fields(colors=colour, radii=LINE_RADIUS_M))
    _send_batches(rec, f"scene/{name}/position", indexes, rr.Points2D, "positions", poses[:, None, :2], known)
    _log_static(rec, f"scene/{name}/position", rr.Points2D.from_fields(colors=colour, radii=POINT_RADIUS_M / 2))

    ends = np.flatnonzero(known[1:] & known[:-1]) + 1
    if len(ends):
        segments = np.stack([poses[ends - 1, :2], poses[ends, :2]], axis=1)
        rec.send_columns(
            f"scene/{name}/trajectory", indexes=indexes.at(ends), columns=rr.LineStrips2D.columns(strips=segments), strict=True
        )
    _log_static(rec, f"scene/{name}/trajectory", rr.LineStrips2D.from_fields(colors=colour, radii=LINE_RADIUS_M / 2))


def _platform_labels(name: str, result: ReplayResult) -> np.ndarray | None:
    """The network outline says where the cascade gave no pose, and why (its verdict)."""
    if name != "network":
        return None
    names = {v.value: v.name for v in Verdict}
    return np.array(
        [
            "network" if v == Verdict.CONVERGED else f"network (cascade {names.get(int(v), int(v))})"
            for v in np.asarray(result.verdict)
        ]
    )


def _send_batches(
    rec: rr.RecordingStream,
    entity: str,
    indexes: _Indexes,
    archetype: type,
    field: str,
    values: np.ndarray,
    shown: np.ndarray,
    labels: np.ndarray | None = None,
) -> None:
    """One row per sample of `values` (N, k, ...): all k instances where `shown`, an empty batch elsewhere."""
    n, k = values.shape[:2]
    if n == 0:
        return
    lengths = np.where(shown, k, 0)
    fields = {field: values[shown].reshape(-1, *values.shape[2:])}
    if labels is not None:
        fields["labels"] = np.repeat(labels[shown], k)
    columns = archetype.columns(**fields).partition(lengths)
    rec.send_columns(entity, indexes=indexes.at(), columns=columns, strict=True)


def _log_series(rec: rr.RecordingStream, result: ReplayResult, indexes: _Indexes) -> None:
    if result.reference is not None:
        reference = np.asarray(result.reference, dtype=float)
        for name, poses in _estimates(result):
            if name == "reference":
                continue
            error = np.asarray(poses, dtype=float) - reference
            for column, axis in enumerate(AXES):
                unit = UNITS[axis]
                _send_series(
                    rec,
                    f"series/error/{axis}_{unit}/{name}",
                    indexes,
                    error[:, column] * PER_SI_UNIT[unit],
                    ESTIMATE_COLOURS[name],
                    name,
                )
    _send_series(
        rec, "series/residual_m", indexes, np.asarray(result.residual, dtype=float), ESTIMATE_COLOURS["cascade"], "residual (m)"
    )
    _send_series(
        rec, "series/iterations", indexes, np.asarray(result.iterations, dtype=float), ESTIMATE_COLOURS["cascade"], "iterations"
    )
    _send_series(
        rec,
        "series/solve_time_us",
        indexes,
        np.asarray(result.solve_seconds, dtype=float) * 1e6,
        ESTIMATE_COLOURS["cascade"],
        "solve time (µs)",
    )
    _send_series(
        rec,
        "series/verdict",
        indexes,
        np.asarray(result.verdict, dtype=float),
        ESTIMATE_COLOURS["cascade"],
        VERDICT_LEGEND,
        rr.components.InterpolationMode.StepAfter,
    )


def _send_series(
    rec: rr.RecordingStream,
    entity: str,
    indexes: _Indexes,
    values: np.ndarray,
    colour: tuple[int, int, int],
    name: str,
    interpolation: rr.components.InterpolationMode | None = None,
) -> None:
    """A scalar series with a row only where the value is finite (a gap, never a made-up value)."""
    rows = np.flatnonzero(np.isfinite(values))
    _log_static(rec, entity, rr.SeriesLines(colors=colour, names=name, interpolation_mode=interpolation))
    if len(rows):
        rec.send_columns(entity, indexes=indexes.at(rows), columns=rr.Scalars.columns(scalars=values[rows]), strict=True)


def _log_static(rec: rr.RecordingStream, entity: str, archetype: rr.AsComponents) -> None:
    rec.log(entity, archetype, static=True, strict=True)


def _estimates(result: ReplayResult) -> list[tuple[str, np.ndarray]]:
    pairs = [("network", result.network), ("cascade", result.cascade)]
    return ([("reference", result.reference)] if result.reference is not None else []) + pairs


def _attachment_points(robot: Robot, poses: np.ndarray) -> np.ndarray:
    """p + R(phi) B_i in {g}, shape (N, 4, 2); NaN where the pose is."""
    poses = np.asarray(poses, dtype=float)
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    bx, by = robot.attachments[:, 0], robot.attachments[:, 1]
    return np.stack([poses[:, :1] + c * bx - s * by, poses[:, 1:2] + s * bx + c * by], axis=-1)


def _outline(robot: Robot, poses: np.ndarray) -> np.ndarray:
    """The platform as a closed polygon through B_1..B_4 in {g}, shape (N, 5, 2)."""
    corners = _attachment_points(robot, poses)
    return np.concatenate([corners, corners[:, :1]], axis=1)


def _finite_rows(values: np.ndarray) -> np.ndarray:
    return np.all(np.isfinite(values), axis=tuple(range(1, values.ndim)))


def open_viewer(path: Path, *, spawn: bool, serve: bool) -> str | None:
    """Open a recording: `spawn` starts the native viewer on it (detached; it outlives the caller),
    `serve` hosts it on a web viewer bound to 127.0.0.1 and returns that viewer's URL.

    Neither blocks. The web viewer runs in a child process until `stop_serving()` or the caller's
    exit, so a caller that wants it kept up stays alive (the CLI waits for Ctrl-C).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such recording")
    if spawn:
        subprocess.Popen(
            [_rerun_binary(), str(path)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
    return _serve(path) if serve else None


def _serve(path: Path) -> str:
    """Start `rerun FILE --serve-web` on loopback and wait until its web port accepts connections."""
    grpc_port, web_port = _free_port(), _free_port()
    with tempfile.TemporaryFile() as output:
        process = subprocess.Popen(
            [
                _rerun_binary(),
                str(path),
                "--serve-web",
                "--bind",
                "127.0.0.1",
                "--port",
                str(grpc_port),
                "--web-viewer-port",
                str(web_port),
            ],
            stdin=subprocess.DEVNULL,
            stdout=output,
            stderr=subprocess.STDOUT,
        )
        _served.append(process)
        deadline = time.monotonic() + SERVE_TIMEOUT_S
        while not _listening(web_port):
            if process.poll() is not None or time.monotonic() > deadline:
                _stop(process)
                output.seek(0)
                raise RuntimeError(f"rerun web viewer for {path} did not start: {output.read().decode(errors='replace')}")
            time.sleep(0.05)
    proxy = quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
    return f"http://127.0.0.1:{web_port}/?url={proxy}"


def stop_serving() -> None:
    """Stop every web viewer that `open_viewer(serve=True)` started (also done at interpreter exit)."""
    while _served:
        _stop(_served.pop())


def _stop(process: subprocess.Popen) -> None:
    if process in _served:
        _served.remove(process)
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


atexit.register(stop_serving)


def _rerun_binary() -> str:
    """The `rerun` executable that ships with rerun-sdk (or `RERUN_CLI_PATH`, as its wrapper honours)."""
    return os.environ.get("RERUN_CLI_PATH") or str(Path(rerun_cli.__file__).parent / "rerun")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0
