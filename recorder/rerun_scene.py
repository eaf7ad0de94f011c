"""The squad drawn in Rerun, shared by the replay's recording (replay/view.py) and the recorder's live view
(recorder/live_view.py): the scene in the paper's frame {g} with y up, its styles and legend, scalar series, the
blueprint pieces (the overview with fixed bounds, the plots), and starting Rerun's viewers on loopback.

Per-sample rows go through `send_columns` (one chunk per entity and call) on the timelines of an `Indexes`, so the
replay sends a whole log at once and the live view a batch of samples. The scene's context (stay cables, anchors,
driving cables) has a row only where it is known, so the viewer keeps the last; an estimate (platform outline and
position) has a row at every sample, an empty batch where it has no pose, so the viewer never shows a stale pose.

Rerun's 2D views draw +y downward; the static transform on `scene` mirrors y, so the data stay in {g} (metres) and
the screen shows y up as the paper's figures do. Line widths and point sizes are in screen points.
"""

from __future__ import annotations

import os
import socket
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
import rerun_cli

from kinematics.fk import Verdict
from kinematics.robot import Robot

# champion and challenger: the cascades of two models side by side (training/shadow.py's shadow replay)
ESTIMATE_COLOURS = {
    "reference": (0, 90, 230),
    "network": (0, 0, 0),
    "cascade": (220, 30, 30),
    "baseline": (0, 150, 60),
    "champion": (130, 50, 190),
    "challenger": (240, 130, 0),
}
ESTIMATE_LEGEND = {
    "reference": "reference (tracker)",
    "network": "network",
    "cascade": "cascade",
    "baseline": "baseline (random-start NR)",
    "champion": "champion's cascade",
    "challenger": "challenger's cascade",
}
COLOUR_NAMES = {
    "reference": "blue",
    "network": "black",
    "cascade": "red",
    "baseline": "green",
    "champion": "purple",
    "challenger": "orange",
}
# the reference widest, under the rest
OUTLINE_PX = {"reference": 5.0, "baseline": 2.0, "network": 1.5, "cascade": 1.5, "champion": 3.0, "challenger": 1.5}
DRAW_ORDER = {"reference": 10.0, "baseline": 20.0, "network": 30.0, "cascade": 40.0, "champion": 25.0, "challenger": 35.0}
STAY_COLOUR = (150, 150, 150)
ANCHOR_COLOUR = (230, 140, 0)
CABLE_COLOUR = (90, 90, 90)
FRAME_COLOUR = (120, 120, 120)
BACKGROUND = (255, 255, 255)
LINE_PX = 1.5
POINT_PX = 4.0
FLIP_Y = (1.0, -1.0, 1.0)  # {g} (y up) to Rerun's 2D screen space (y down)
BOUNDS_MARGIN = 0.08  # of the workspace's larger side, around it
FRAME_ARROW_M = 0.2
VERDICT_TITLE = "verdict: " + ", ".join(f"{v.value} {v.name.lower().replace('_', ' ')}" for v in Verdict)
VERDICT_RANGE = (-0.5, max(Verdict) + 0.5)
SERVE_TIMEOUT_S = 30.0

_Drawn = type[rr.LineStrips2D] | type[rr.Points2D]


class Indexes:
    """The timelines of N rows, each given as name=(kind, values): kind "duration", "timestamp" or "sequence"."""

    def __init__(self, **timelines: tuple[str, np.ndarray]) -> None:
        self.timelines = timelines

    def at(self, rows: np.ndarray | slice = slice(None)) -> list[rr.TimeColumn]:
        """The time columns of `rows`."""
        return [rr.TimeColumn(name, **{kind: values[rows]}) for name, (kind, values) in self.timelines.items()]


def scene_bounds(robot: Robot, configs: np.ndarray, poses: list[np.ndarray]) -> np.ndarray:
    """[[x_min, y_min], [x_max, y_max]] in {g}: the `scene_extent` of `configs` and `poses`, with a margin; a view's
    fixed bounds."""
    return framed(scene_extent(robot, configs, poses))


def scene_extent(robot: Robot, configs: np.ndarray, poses: list[np.ndarray], farthest: np.ndarray | None = None) -> np.ndarray:
    """[[x_min, y_min], [x_max, y_max]] in {g} of the origin, base points, every anchor and stay-cable end of `configs`
    (N, 6) (`farthest` as in `stay_cables`) and platform corner of `poses` (each (N, 3))."""
    stays = stay_cables(robot, configs, farthest)
    points = [np.zeros((1, 2)), robot.base, robot.anchors(configs).reshape(-1, 2), stays.reshape(-1, 2)]
    points += [attachment_points(robot, p).reshape(-1, 2) for p in poses]
    xy = np.concatenate(points)
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    return np.stack([xy.min(axis=0), xy.max(axis=0)])


def framed(extent: np.ndarray) -> np.ndarray:
    """`extent` ([[x_min, y_min], [x_max, y_max]]) grown on every side by BOUNDS_MARGIN of its larger side."""
    low, high = extent
    margin = BOUNDS_MARGIN * float(np.max(high - low))
    return np.stack([low - margin, high + margin])


def everything_so_far(timelines: tuple[str, ...]) -> list[rrb.VisibleTimeRange]:
    """A visible range from the start to the time cursor on each of `timelines` (a trajectory drawn so far)."""
    start, cursor = rrb.TimeRangeBoundary.infinite(), rrb.TimeRangeBoundary.cursor_relative()
    return [rrb.VisibleTimeRange(timeline, start=start, end=cursor) for timeline in timelines]


def overview(names: list[str], bounds: np.ndarray, timelines: tuple[str, ...]) -> rrb.Spatial2DView:
    """The whole scene in {g} with y up, within fixed `bounds`, its title naming the colours of the estimates `names`,
    their trajectories shown from the start to the cursor."""
    (x0, y0), (x1, y1) = bounds
    return rrb.Spatial2DView(
        origin="/",
        contents="/scene/**",
        name="bridge frame {g}, y up: " + " · ".join(f"{ESTIMATE_LEGEND[name]} ({COLOUR_NAMES[name]})" for name in names),
        background=BACKGROUND,
        visual_bounds=rrb.VisualBounds2D(x_range=(x0, x1), y_range=(-y1, -y0)),
        overrides={f"scene/{name}/trajectory": everything_so_far(timelines) for name in names},
    )


def plot(origin: str, name: str, **options: Any) -> rrb.TimeSeriesView:
    """A time-series view without a legend (its title names its series' colours, so nothing covers the data)."""
    return rrb.TimeSeriesView(origin=origin, name=name, plot_legend=rrb.PlotLegend(visible=False), **options)


def verdict_plot() -> rrb.TimeSeriesView:
    """`series/verdict` on a fixed range of every verdict."""
    return plot("series/verdict", VERDICT_TITLE, axis_y=rrb.ScalarAxis(range=VERDICT_RANGE, zoom_lock=True))


def log_frame_and_legend(rec: rr.RecordingStream, names: list[str], bounds: np.ndarray) -> None:
    """The y mirror of `scene`, the axes of {g} at its origin, and a legend of the colours of the estimates `names` in
    the top left corner of `bounds`."""
    rec.log("scene", rr.Transform3D(scale=FLIP_Y), static=True, strict=True)
    log_static(
        rec,
        "scene/frame",
        rr.Arrows2D(
            origins=[[0.0, 0.0], [0.0, 0.0]],
            vectors=[[FRAME_ARROW_M, 0.0], [0.0, FRAME_ARROW_M]],
            labels=["x", "y"],
            colors=FRAME_COLOUR,
            radii=px(1.0),
        ),
    )
    (x0, _), (x1, y1) = bounds
    step = 0.045 * (x1 - x0)
    log_static(
        rec,
        "scene/legend",
        rr.Points2D(
            [[x0 + step, y1 - step * (i + 1)] for i in range(len(names))],
            colors=[ESTIMATE_COLOURS[name] for name in names],
            labels=[ESTIMATE_LEGEND[name] for name in names],
            radii=px(POINT_PX * 1.5),
            show_labels=True,
        ),
    )


def send_context(
    rec: rr.RecordingStream,
    robot: Robot,
    configs: np.ndarray,
    driven: np.ndarray,
    indexes: Indexes,
    farthest: np.ndarray | None = None,
) -> np.ndarray:
    """Stay cables (`farthest` as in `stay_cables`) and anchors of `configs` (N, 6) and the driving cables from the
    anchors to the platform at `driven` (N, 3), each with a row only where known; returns the anchors (N, 4, 2)."""
    anchors = robot.anchors(configs)
    send_known(rec, "scene/stay_cables", indexes, rr.LineStrips2D, "strips", stay_cables(robot, configs, farthest))
    send_known(rec, "scene/anchors", indexes, rr.Points2D, "positions", anchors)
    cables = np.stack([anchors, attachment_points(robot, driven)], axis=2)
    send_known(rec, "scene/cables", indexes, rr.LineStrips2D, "strips", cables)
    return anchors


def style_context(rec: rr.RecordingStream) -> None:
    """The colours, widths and labels of the stay cables, anchors and driving cables."""
    log_static(
        rec,
        "scene/stay_cables",
        rr.LineStrips2D.from_fields(
            colors=STAY_COLOUR, radii=px(LINE_PX), labels=["stay cable alpha", "stay cable beta"], show_labels=False
        ),
    )
    log_static(
        rec,
        "scene/anchors",
        rr.Points2D.from_fields(colors=ANCHOR_COLOUR, radii=px(POINT_PX), labels=[f"A{i + 1}" for i in range(4)]),
    )
    log_static(rec, "scene/cables", rr.LineStrips2D.from_fields(colors=CABLE_COLOUR, radii=px(LINE_PX / 2)))


def stay_cables(robot: Robot, configs: np.ndarray, farthest: np.ndarray | None = None) -> np.ndarray:
    """Each stay cable from its base point along its inclination, past its farthest anchor of `configs` (or, per
    sample, the travel `farthest` (N, 2) of each stay cable's farthest anchor): (N, 2, 2, 2)."""
    strips = []
    for column in (0, 1):
        riders = robot.angle_column == column
        base = robot.base[np.argmax(riders)]
        u = configs[:, :4][:, riders]
        far = (np.max(u[np.isfinite(u)]) if np.isfinite(u).any() else 0.0) if farthest is None else farthest[:, column, None]
        reach = far + 2 * robot.platform_radius
        theta = configs[:, 4 + column]
        tip = base + reach * np.stack([-np.cos(theta), np.sin(theta)], axis=1)
        strips.append(np.stack([np.broadcast_to(base, tip.shape), tip], axis=1))
    return np.stack(strips, axis=1)


def send_estimate(rec: rr.RecordingStream, robot: Robot, name: str, poses: np.ndarray, indexes: Indexes) -> None:
    """Platform outline and current position per sample (an empty batch where `poses` has none), and the trajectory
    segment by segment (from the previous sample to this one, where both are known)."""
    known = np.all(np.isfinite(poses), axis=1)
    send_batches(rec, f"scene/{name}/platform", indexes, rr.LineStrips2D, "strips", outline(robot, poses)[:, None], known)
    send_batches(rec, f"scene/{name}/position", indexes, rr.Points2D, "positions", poses[:, None, :2], known)
    ends = np.flatnonzero(known[1:] & known[:-1]) + 1
    if len(ends):
        segments = np.stack([poses[ends - 1, :2], poses[ends, :2]], axis=1)
        rec.send_columns(
            f"scene/{name}/trajectory",
            indexes=indexes.at(ends),
            columns=rr.LineStrips2D.columns(strips=strips(segments)),
            strict=True,
        )


def style_estimate(rec: rr.RecordingStream, name: str) -> None:
    """The colour, width and draw order of estimate `name`'s platform, position and trajectory."""
    colour, order = ESTIMATE_COLOURS[name], DRAW_ORDER[name]
    log_static(
        rec, f"scene/{name}/platform", rr.LineStrips2D.from_fields(colors=colour, radii=px(OUTLINE_PX[name]), draw_order=order)
    )
    log_static(rec, f"scene/{name}/position", rr.Points2D.from_fields(colors=colour, radii=px(POINT_PX / 2), draw_order=order))
    log_static(rec, f"scene/{name}/trajectory", rr.LineStrips2D.from_fields(colors=colour, radii=px(LINE_PX / 2)))


STRIP_TYPE = rr.components.LineStrip2DBatch([[[0.0, 0.0], [1.0, 1.0]]]).as_arrow_array().type


def strips(points: np.ndarray) -> pa.Array:
    """Strips of equal length, points (m, p, 2), as Rerun's LineStrip2D component array, built at once (Rerun's own
    conversion of an array of strips walks it strip by strip in Python: a million strips an hour of replay)."""
    m, p = points.shape[:2]
    flat = pa.FixedSizeListArray.from_arrays(pa.array(points.astype(np.float32).reshape(-1)), type=STRIP_TYPE.value_type)
    return pa.ListArray.from_arrays(pa.array(np.arange(m + 1, dtype=np.int32) * p), flat, type=STRIP_TYPE)


def _instances(field: str, values: np.ndarray) -> np.ndarray | pa.Array:
    """A field's instances, (M, ...), as an archetype's `columns` takes them: strips as `strips` builds them."""
    return strips(values) if field == "strips" else values


def send_known(rec: rr.RecordingStream, entity: str, indexes: Indexes, archetype: _Drawn, field: str, values: np.ndarray) -> None:
    """A row per sample of `values` (N, k, ...) only where all of it is finite: elsewhere the viewer keeps the last."""
    rows = np.flatnonzero(finite_rows(values))
    if len(rows):
        fields: dict[str, Any] = {field: _instances(field, values[rows].reshape(-1, *values.shape[2:]))}
        columns = archetype.columns(**fields).partition(np.full(len(rows), values.shape[1]))
        rec.send_columns(entity, indexes=indexes.at(rows), columns=columns, strict=True)


def send_batches(
    rec: rr.RecordingStream,
    entity: str,
    indexes: Indexes,
    archetype: _Drawn,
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
    fields: dict[str, Any] = {field: _instances(field, values[shown].reshape(-1, *values.shape[2:]))}
    if labels is not None:
        fields["labels"] = np.repeat(labels[shown], k)
    columns = archetype.columns(**fields).partition(lengths)
    rec.send_columns(entity, indexes=indexes.at(), columns=columns, strict=True)


def send_series(
    rec: rr.RecordingStream,
    entity: str,
    indexes: Indexes,
    values: np.ndarray,
    colour: tuple[int, int, int],
    name: str,
    interpolation: rr.components.InterpolationMode | None = None,
) -> None:
    """A scalar series, its style and its values (see `send_scalars`)."""
    style_series(rec, entity, colour, name, interpolation)
    send_scalars(rec, entity, indexes, values)


def style_series(
    rec: rr.RecordingStream,
    entity: str,
    colour: tuple[int, int, int],
    name: str,
    interpolation: rr.components.InterpolationMode | None = None,
) -> None:
    """A scalar series' colour, name and interpolation."""
    log_static(rec, entity, rr.SeriesLines(colors=colour, names=name, interpolation_mode=interpolation))


def send_scalars(rec: rr.RecordingStream, entity: str, indexes: Indexes, values: np.ndarray) -> None:
    """A row only where the value is finite (a gap, never a made-up value)."""
    rows = np.flatnonzero(np.isfinite(values))
    if len(rows):
        rec.send_columns(entity, indexes=indexes.at(rows), columns=rr.Scalars.columns(scalars=values[rows]), strict=True)


def log_static(rec: rr.RecordingStream, entity: str, archetype: rr.AsComponents) -> None:
    rec.log(entity, archetype, static=True, strict=True)


def px(points: float) -> np.ndarray:
    """A radius in screen points (half a line's width), whatever the zoom."""
    return np.asarray(rr.components.Radius.ui_points(points))


def attachment_points(robot: Robot, poses: np.ndarray) -> np.ndarray:
    """p + R(phi) B_i in {g}, shape (N, 4, 2); NaN where the pose is."""
    poses = np.asarray(poses, dtype=float)
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    bx, by = robot.attachments[:, 0], robot.attachments[:, 1]
    return np.stack([poses[:, :1] + c * bx - s * by, poses[:, 1:2] + s * bx + c * by], axis=-1)


def outline(robot: Robot, poses: np.ndarray) -> np.ndarray:
    """The platform as a closed polygon through B_1..B_4 in {g}, shape (N, 5, 2)."""
    corners = attachment_points(robot, poses)
    return np.concatenate([corners, corners[:, :1]], axis=1)


def finite_rows(values: np.ndarray) -> np.ndarray:
    return np.all(np.isfinite(values), axis=tuple(range(1, values.ndim)))


def rerun_binary() -> str:
    """The `rerun` executable that ships with rerun-sdk (or `RERUN_CLI_PATH`, as its wrapper honours)."""
    return os.environ.get("RERUN_CLI_PATH") or str(Path(rerun_cli.__file__).parent / "rerun")


def free_port() -> int:
    """A free TCP port on loopback (free when asked; a viewer started on it takes it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def listening(port: int) -> bool:
    """Whether something accepts connections on `port` of loopback (a viewer that started)."""
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def start_web_viewer(purpose: str) -> tuple[subprocess.Popen, int, int]:
    """`rerun --serve-web` bound to loopback (its gRPC proxy and its web viewer), once the web port accepts
    connections: the process, its gRPC port and its web port; a RuntimeError with its output (naming `purpose`) when
    it does not start within SERVE_TIMEOUT_S."""
    grpc_port, web_port = free_port(), free_port()
    argv = [rerun_binary(), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port), "--web-viewer-port", str(web_port)]
    with tempfile.TemporaryFile() as output:
        process = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=output, stderr=subprocess.STDOUT)
        if not wait_listening(process, web_port, SERVE_TIMEOUT_S):
            stop_process(process)
            output.seek(0)
            raise RuntimeError(f"rerun web viewer {purpose} did not start: {output.read().decode(errors='replace')}")
    return process, grpc_port, web_port


def wait_listening(process: subprocess.Popen, port: int, timeout_s: float) -> bool:
    """Wait until `process` accepts connections on `port` of loopback: False when it exits first or takes longer
    than `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while not listening(port):
        if process.poll() is not None or time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def stop_process(process: subprocess.Popen) -> None:
    """Terminate `process` if it runs, and kill it when it has not exited within 10 s."""
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
