"""Rerun recording of a replay: the robot in the paper's frame {g} (y up) per sample, an overview with fixed
bounds beside a view that follows the platform, the error, residual and verdict series, the worst moments as a
table, and the blueprint that lays them out.

Everything per sample goes through `send_columns` (one chunk per entity), so a replay of thousands of samples writes
in well under a second. The scene's context (stay cables, anchors, driving cables) has a row only where it is known,
so a sample with invalid input keeps the last scene; each estimate (platform outline and position) has a row at
every sample, an empty batch where that estimate has no pose, so a viewer never shows a stale pose as current, and
`scene/no_pose` marks those samples with "no pose: <verdict>" where the platform was last seen, and
`scene/suspect_cable` rings the anchor of the cable a failed sample named.

Rerun's 2D views draw +y downward; the static transform on `scene` mirrors y, so the data stay in {g} (metres) and
the screen shows y up as the paper's figures do. Trajectories are logged as one segment per sample (from the
previous sample to this one, only where both are known) under `scene/<estimate>/trajectory`, shown from the start
to the time cursor. Line widths and point sizes are in screen points, so zooming does not clutter.

Rerun 0.46's blueprint cannot place the time cursor, nor does its web viewer honour a `#when=` URL fragment (tried):
`open_viewer` serves the recording as a file, which opens at the first sample and plays, and `audit/worst_moments`
lists the times worth jumping to.
"""

from __future__ import annotations

import atexit
import os
import shutil
import socket
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import rerun_cli

from cablesquad.atomic import write_file
from kinematics.fk import Verdict
from kinematics.robot import Robot
from replay.results import ReplayResult

NO_REFERENCE_NOTE = "no reference pose in this log: estimates, residuals and verdicts only"
ESTIMATE_COLOURS = {"reference": (0, 90, 230), "network": (0, 0, 0), "cascade": (220, 30, 30), "baseline": (0, 150, 60)}
ESTIMATE_LEGEND = {
    "reference": "reference (tracker)",
    "network": "network",
    "cascade": "cascade",
    "baseline": "baseline (random-start NR)",
}
OUTLINE_PX = {"reference": 5.0, "baseline": 2.0, "network": 1.5, "cascade": 1.5}  # the reference widest, under the rest
DRAW_ORDER = {"reference": 10.0, "baseline": 20.0, "network": 30.0, "cascade": 40.0}
CASCADE_PHI_COLOUR = (240, 130, 0)
SUSPECT_COLOUR = (255, 0, 200)
THRESHOLD_COLOUR = (120, 120, 120)
ACCEPTANCE_TITLE = "acceptance test: T (red), accepted up to its threshold (grey)"
STAY_COLOUR = (150, 150, 150)
ANCHOR_COLOUR = (230, 140, 0)
CABLE_COLOUR = (90, 90, 90)
FRAME_COLOUR = (120, 120, 120)
BACKGROUND = (255, 255, 255)
LINE_PX = 1.5
POINT_PX = 4.0
FLIP_Y = (1.0, -1.0, 1.0)  # {g} (y up) to Rerun's 2D screen space (y down)
BOUNDS_MARGIN = 0.08  # of the workspace's larger side, around it
FOLLOW_PLATFORM_RADII = 3.0  # half the follow view's width, in platform radii
FRAME_ARROW_M = 0.2
VERDICT_TITLE = "verdict: " + ", ".join(f"{v.value} {v.name.lower().replace('_', ' ')}" for v in Verdict)
VERDICT_RANGE = (-0.5, max(Verdict) + 0.5)
LARGEST = 3  # samples listed per largest-error entry of the worst moments
MAX_RUNS = 20  # runs of samples without a pose listed in the worst moments (the rest counted)
SERVE_TIMEOUT_S = 30.0

_Drawn = type[rr.LineStrips2D] | type[rr.Points2D]
_served: list[subprocess.Popen | ThreadingHTTPServer] = []


def write_recording(path: Path, robot: Robot, result: ReplayResult, *, application_id: str = "cablesquad-replay") -> Path:
    """Write `result` as an `.rrd` recording with its blueprint; returns `path`. The recording is made in memory and
    written atomically by us, so a full disk is an OSError and never a recording cut short (Rerun's file sink writes
    from a thread of its own)."""
    path = Path(path)
    rec = rr.RecordingStream(application_id)
    stream = rr.binary_stream(recording=rec)
    try:
        rec.send_recording_name(result.name)
        bounds = workspace_bounds(robot, result)
        rec.send_blueprint(blueprint(result, bounds, FOLLOW_PLATFORM_RADII * robot.platform_radius))
        indexes = _Indexes(result)
        _log_scene(rec, robot, result, indexes, bounds)
        _log_series(rec, result, indexes)
        _log_static(rec, "audit/worst_moments", rr.TextDocument(moments_markdown(result), media_type=rr.MediaType.MARKDOWN))
        if result.reference is None:
            _log_static(rec, "audit/note", rr.TextDocument(NO_REFERENCE_NOTE))
        data = stream.read(flush=True)
    finally:
        rec.disconnect()
    return write_file(path, data or b"")


def blueprint(result: ReplayResult, bounds: np.ndarray, follow_half_width_m: float) -> rrb.Blueprint:
    """The overview of {g} above the follow view and the worst moments, beside a column of taller plots; the blueprint
    and selection panels collapsed to give them room."""
    start, cursor = rrb.TimeRangeBoundary.infinite(), rrb.TimeRangeBoundary.cursor_relative()
    everything_so_far = [rrb.VisibleTimeRange(timeline, start=start, end=cursor) for timeline in ("time", "sample")]
    names = [name for name, _ in _estimates(result)]
    (x0, y0), (x1, y1) = bounds
    overview = rrb.Spatial2DView(
        origin="/",
        contents="/scene/**",
        name="bridge frame {g}, y up: " + " · ".join(f"{ESTIMATE_LEGEND[name]} ({_colour_name(name)})" for name in names),
        background=BACKGROUND,
        visual_bounds=rrb.VisualBounds2D(x_range=(x0, x1), y_range=(-y1, -y0)),
        overrides={f"scene/{name}/trajectory": everything_so_far for name in names},
    )
    h = follow_half_width_m
    follow = rrb.Spatial2DView(
        origin="/follow",
        contents=["/scene/**", "- /scene/legend", "- /scene/frame"],
        name="following the platform",
        background=BACKGROUND,
        visual_bounds=rrb.VisualBounds2D(x_range=(-h, h), y_range=(-h, h)),
        overrides={f"scene/{name}/trajectory": everything_so_far for name in names},
    )
    texts = [rrb.TextDocumentView(origin="audit/worst_moments", name="worst moments")]
    if result.reference is None:
        texts.insert(0, rrb.TextDocumentView(origin="audit/note", name="note"))
    left = rrb.Vertical(overview, rrb.Horizontal(follow, rrb.Tabs(*texts), column_shares=[1, 1]), row_shares=[3, 2])
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(*_plots(result)), column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
    )


def _plots(result: ReplayResult) -> list[rrb.View | rrb.Container]:
    """Position and phi errors (the cascade's on an axis of its own), the solver's series as tabs, the verdict on a
    fixed range; each title names its series' colours, so no legend covers the data."""

    def plot(origin: str, name: str, **options: Any) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin=origin, name=name, plot_legend=rrb.PlotLegend(visible=False), **options)

    plots: list[rrb.View | rrb.Container] = []
    if result.reference is not None:
        others = "network (black)" + (", baseline (green)" if result.baseline is not None else "")
        plots += [
            plot("series/position_error_mm", f"position error (mm): {others}"),
            plot("series/phi_error_deg", f"phi error (deg): {others}"),
            plot("series/cascade_error", "cascade error: position (µm, red), phi (mdeg, orange)"),
        ]
    acceptance = [plot("series/acceptance", ACCEPTANCE_TITLE)] if result.threshold is not None else []
    plots += [
        rrb.Tabs(
            *acceptance,
            plot("series/residual_um", "residual (µm)"),
            plot("series/iterations", "iterations"),
            plot("series/solve_time_us", "solve time (µs)"),
        ),
        plot("series/verdict", VERDICT_TITLE, axis_y=rrb.ScalarAxis(range=VERDICT_RANGE, zoom_lock=True)),
    ]
    return plots


def _colour_name(name: str) -> str:
    return {"reference": "blue", "network": "black", "cascade": "red", "baseline": "green"}[name]


def workspace_bounds(robot: Robot, result: ReplayResult) -> np.ndarray:
    """[[x_min, y_min], [x_max, y_max]] in {g}: every anchor, stay-cable end and platform corner of the replay, with a
    margin; fixed for the whole recording, so the overview does not jump from frame to frame."""
    configs = np.asarray(result.q, dtype=float)[:, 4:]
    points = [np.zeros((1, 2)), robot.base, robot.anchors(configs).reshape(-1, 2), _stay_cables(robot, configs).reshape(-1, 2)]
    points += [_attachment_points(robot, poses).reshape(-1, 2) for _, poses in _estimates(result)]
    xy = np.concatenate(points)
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    low, high = xy.min(axis=0), xy.max(axis=0)
    margin = BOUNDS_MARGIN * float(np.max(high - low))
    return np.stack([low - margin, high + margin])


@dataclass(frozen=True)
class Moment:
    """One line of the worst moments: what, over which samples (first..last), and how much."""

    what: str
    first: int
    last: int
    value: str


def worst_moments(result: ReplayResult) -> list[Moment]:
    """The LARGEST position errors of each estimate (with a reference), largest first, then each run of samples
    without a cascade pose, in time order, with its verdicts and the suspect cables it named."""
    moments = []
    if result.reference is not None:
        for name, poses in _estimates(result):
            if name == "reference":
                continue
            error = _position_error(poses, result.reference)
            rows = np.flatnonzero(np.isfinite(error))
            for k in rows[np.argsort(-error[rows], kind="stable")[:LARGEST]].tolist():  # ties: the earliest first
                moments.append(Moment(f"largest {name} position error", k, k, f"{error[k] * 1e3:.4g} mm"))
    verdict = np.asarray(result.verdict)
    suspects = _suspects(result)
    for first, last in _runs(verdict != Verdict.CONVERGED):
        names = sorted({Verdict(v).name.lower() for v in verdict[first : last + 1]})
        count = last - first + 1
        named = sorted(set(suspects[first : last + 1].tolist()) - {0})
        blamed = f", suspect cable {', '.join(map(str, named))}" if named else ""
        moments.append(Moment("no pose: " + ", ".join(names) + blamed, first, last, f"{count} sample{'s' * (count > 1)}"))
    return moments


def moments_markdown(result: ReplayResult) -> str:
    """The worst moments as a Markdown table with their times, so an auditor can jump to them."""
    seconds = result.seconds
    lines = ["| what | time (s) | sample | value |", "| --- | --- | --- | --- |"]
    moments = worst_moments(result)
    runs = [m for m in moments if m.what.startswith("no pose")]
    for m in [m for m in moments if not m.what.startswith("no pose")] + runs[:MAX_RUNS]:
        when = f"{seconds[m.first]:.3f}" + ("" if m.last == m.first else f" – {seconds[m.last]:.3f}")
        sample = str(m.first) + ("" if m.last == m.first else f" – {m.last}")
        lines.append(f"| {m.what} | {when} | {sample} | {m.value} |")
    if len(runs) > MAX_RUNS:
        lines.append(f"\n{len(runs) - MAX_RUNS} more runs of samples without a pose (samples.parquet lists every sample).")
    if not moments:
        lines.append("| every sample converged | | | |")
    return "\n".join(lines)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) of each run of True in `mask`."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), (np.flatnonzero(edges == -1) - 1).tolist()))


def _position_error(poses: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """|p - p_ref| in metres per sample; NaN where either is unknown."""
    d = np.asarray(poses, dtype=float)[:, :2] - np.asarray(reference, dtype=float)[:, :2]
    return np.hypot(d[:, 0], d[:, 1])


def _phi_error(poses: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """phi - phi_ref wrapped to [-pi, pi), radians."""
    d = np.asarray(poses, dtype=float)[:, 2] - np.asarray(reference, dtype=float)[:, 2]
    return (d + np.pi) % (2 * np.pi) - np.pi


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


def _log_scene(rec: rr.RecordingStream, robot: Robot, result: ReplayResult, indexes: _Indexes, bounds: np.ndarray) -> None:
    rec.log("scene", rr.Transform3D(scale=FLIP_Y), static=True, strict=True)
    _log_frame_and_legend(rec, result, bounds)
    configs = np.asarray(result.q, dtype=float)[:, 4:]
    anchors = robot.anchors(configs)
    stays = _stay_cables(robot, configs)
    _send_known(rec, "scene/stay_cables", indexes, rr.LineStrips2D, "strips", stays)
    _log_static(
        rec,
        "scene/stay_cables",
        rr.LineStrips2D.from_fields(
            colors=STAY_COLOUR, radii=_px(LINE_PX), labels=["stay cable alpha", "stay cable beta"], show_labels=False
        ),
    )
    _send_known(rec, "scene/anchors", indexes, rr.Points2D, "positions", anchors)
    _log_static(
        rec,
        "scene/anchors",
        rr.Points2D.from_fields(colors=ANCHOR_COLOUR, radii=_px(POINT_PX), labels=[f"A{i + 1}" for i in range(4)]),
    )

    driven = result.reference if result.reference is not None else result.cascade
    cables = np.stack([anchors, _attachment_points(robot, driven)], axis=2)
    _send_known(rec, "scene/cables", indexes, rr.LineStrips2D, "strips", cables)
    _log_static(rec, "scene/cables", rr.LineStrips2D.from_fields(colors=CABLE_COLOUR, radii=_px(LINE_PX / 2)))

    for name, poses in _estimates(result):
        _send_estimate(rec, robot, name, np.asarray(poses, dtype=float), indexes)
    _send_no_pose(rec, result, indexes, _last_seen(result, bounds))
    _send_suspects(rec, result, indexes, anchors)


def _log_frame_and_legend(rec: rr.RecordingStream, result: ReplayResult, bounds: np.ndarray) -> None:
    """The axes of {g} at its origin, and a legend of the estimates' colours in the overview's top left corner."""
    _log_static(
        rec,
        "scene/frame",
        rr.Arrows2D(
            origins=[[0.0, 0.0], [0.0, 0.0]],
            vectors=[[FRAME_ARROW_M, 0.0], [0.0, FRAME_ARROW_M]],
            labels=["x", "y"],
            colors=FRAME_COLOUR,
            radii=_px(1.0),
        ),
    )
    names = [name for name, _ in _estimates(result)]
    (x0, _), (x1, y1) = bounds
    step = 0.045 * (x1 - x0)
    _log_static(
        rec,
        "scene/legend",
        rr.Points2D(
            [[x0 + step, y1 - step * (i + 1)] for i in range(len(names))],
            colors=[ESTIMATE_COLOURS[name] for name in names],
            labels=[ESTIMATE_LEGEND[name] for name in names],
            radii=_px(POINT_PX * 1.5),
            show_labels=True,
        ),
    )


def _stay_cables(robot: Robot, configs: np.ndarray) -> np.ndarray:
    """Each stay cable from its base point along its inclination, past its farthest anchor: (N, 2, 2, 2)."""
    strips = []
    for column in (0, 1):
        riders = robot.angle_column == column
        base = robot.base[np.argmax(riders)]
        u = configs[:, :4][:, riders]
        reach = (np.max(u[np.isfinite(u)]) if np.isfinite(u).any() else 0.0) + 2 * robot.platform_radius
        theta = configs[:, 4 + column]
        tip = base + reach * np.stack([-np.cos(theta), np.sin(theta)], axis=1)
        strips.append(np.stack([np.broadcast_to(base, tip.shape), tip], axis=1))
    return np.stack(strips, axis=1)


def _send_estimate(rec: rr.RecordingStream, robot: Robot, name: str, poses: np.ndarray, indexes: _Indexes) -> None:
    """Platform outline and current position per sample, and the trajectory segment by segment."""
    known = np.all(np.isfinite(poses), axis=1)
    colour, order = ESTIMATE_COLOURS[name], DRAW_ORDER[name]
    _send_batches(rec, f"scene/{name}/platform", indexes, rr.LineStrips2D, "strips", _outline(robot, poses)[:, None], known)
    _log_static(
        rec, f"scene/{name}/platform", rr.LineStrips2D.from_fields(colors=colour, radii=_px(OUTLINE_PX[name]), draw_order=order)
    )
    _send_batches(rec, f"scene/{name}/position", indexes, rr.Points2D, "positions", poses[:, None, :2], known)
    _log_static(rec, f"scene/{name}/position", rr.Points2D.from_fields(colors=colour, radii=_px(POINT_PX / 2), draw_order=order))

    ends = np.flatnonzero(known[1:] & known[:-1]) + 1
    if len(ends):
        segments = np.stack([poses[ends - 1, :2], poses[ends, :2]], axis=1)
        rec.send_columns(
            f"scene/{name}/trajectory", indexes=indexes.at(ends), columns=rr.LineStrips2D.columns(strips=segments), strict=True
        )
    _log_static(rec, f"scene/{name}/trajectory", rr.LineStrips2D.from_fields(colors=colour, radii=_px(LINE_PX / 2)))


def _last_seen(result: ReplayResult, bounds: np.ndarray) -> np.ndarray:
    """Per sample the platform's position as last known (reference, else cascade, else network), (N, 2); before
    anything is known, the first position known (or the workspace's centre)."""
    seen = np.full((len(result), 2), np.nan)
    for poses in (result.network, result.cascade, result.reference):
        if poses is not None:
            poses = np.asarray(poses, dtype=float)[:, :2]
            known = np.all(np.isfinite(poses), axis=1)
            seen[known] = poses[known]
    known = np.flatnonzero(np.all(np.isfinite(seen), axis=1))
    if not len(known):
        return np.broadcast_to(bounds.mean(axis=0), seen.shape).copy()
    carried = np.maximum.accumulate(np.where(np.all(np.isfinite(seen), axis=1), np.arange(len(seen)), 0))
    carried[: known[0]] = known[0]
    return seen[carried]


def _send_no_pose(rec: rr.RecordingStream, result: ReplayResult, indexes: _Indexes, seen: np.ndarray) -> None:
    """`scene/no_pose`: "no pose: <verdict>" where the platform was last seen, at every sample the cascade gave no
    pose; `follow`: the transform that keeps the platform's last known position at the follow view's centre."""
    verdict = np.asarray(result.verdict)
    missing = verdict != Verdict.CONVERGED
    labels = np.array([f"no pose: {Verdict(v).name.lower().replace('_', ' ')}" for v in verdict], dtype=object)
    _send_batches(rec, "scene/no_pose", indexes, rr.Points2D, "positions", seen[:, None], missing, labels=labels)
    _log_static(
        rec,
        "scene/no_pose",
        rr.Points2D.from_fields(colors=ESTIMATE_COLOURS["cascade"], radii=_px(POINT_PX * 2), show_labels=True, draw_order=50.0),
    )
    if len(result):
        translation = np.column_stack([seen * FLIP_Y[:2], np.zeros(len(seen))])
        rec.send_columns("follow", indexes=indexes.at(), columns=rr.Transform3D.columns(translation=translation), strict=True)


def _send_suspects(rec: rr.RecordingStream, result: ReplayResult, indexes: _Indexes, anchors: np.ndarray) -> None:
    """`scene/suspect_cable`: a ring on the anchor of the cable a failed sample named (kinematics' suspect cable)."""
    suspects = _suspects(result)
    named = (suspects > 0) & _finite_rows(anchors)
    positions = anchors[np.arange(len(result)), np.clip(suspects - 1, 0, 3)][:, None]
    labels = np.array([f"suspect cable {c}" for c in suspects], dtype=object)
    _send_batches(rec, "scene/suspect_cable", indexes, rr.Points2D, "positions", positions, named, labels=labels)
    _log_static(
        rec,
        "scene/suspect_cable",
        rr.Points2D.from_fields(colors=SUSPECT_COLOUR, radii=_px(POINT_PX * 2.5), show_labels=True, draw_order=60.0),
    )


def _suspects(result: ReplayResult) -> np.ndarray:
    """Per sample the suspect cable, 1-4, or 0 (none named, or not judged)."""
    if result.suspect_cable is None:
        return np.zeros(len(result), dtype=np.int64)
    return np.asarray(result.suspect_cable, dtype=np.int64)


def _send_known(
    rec: rr.RecordingStream, entity: str, indexes: _Indexes, archetype: _Drawn, field: str, values: np.ndarray
) -> None:
    """A row per sample of `values` (N, k, ...) only where all of it is finite: elsewhere the viewer keeps the last."""
    rows = np.flatnonzero(_finite_rows(values))
    if len(rows):
        fields: dict[str, Any] = {field: values[rows].reshape(-1, *values.shape[2:])}
        columns = archetype.columns(**fields).partition(np.full(len(rows), values.shape[1]))
        rec.send_columns(entity, indexes=indexes.at(rows), columns=columns, strict=True)


def _send_batches(
    rec: rr.RecordingStream,
    entity: str,
    indexes: _Indexes,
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
    fields = {field: values[shown].reshape(-1, *values.shape[2:])}
    if labels is not None:
        fields["labels"] = np.repeat(labels[shown], k)
    columns = archetype.columns(**fields).partition(lengths)
    rec.send_columns(entity, indexes=indexes.at(), columns=columns, strict=True)


def _log_series(rec: rr.RecordingStream, result: ReplayResult, indexes: _Indexes) -> None:
    if result.reference is not None:
        for name, poses in _estimates(result):
            if name == "reference":
                continue
            position, phi = _position_error(poses, result.reference), np.degrees(_phi_error(poses, result.reference))
            colour = ESTIMATE_COLOURS[name]
            if name == "cascade":
                _send_series(rec, "series/cascade_error/position_um", indexes, position * 1e6, colour, "position (µm)")
                _send_series(rec, "series/cascade_error/phi_mdeg", indexes, phi * 1e3, CASCADE_PHI_COLOUR, "phi (mdeg)")
            else:
                _send_series(rec, f"series/position_error_mm/{name}", indexes, position * 1e3, colour, name)
                _send_series(rec, f"series/phi_error_deg/{name}", indexes, phi, colour, name)
    cascade = ESTIMATE_COLOURS["cascade"]
    if result.threshold is not None:
        statistic = np.asarray(result.statistic, dtype=float)
        _send_series(rec, "series/acceptance/statistic", indexes, statistic, cascade, "T")
        threshold = np.full(len(result), result.threshold)
        _send_series(rec, "series/acceptance/threshold", indexes, threshold, THRESHOLD_COLOUR, "threshold")
    _send_series(rec, "series/residual_um", indexes, np.asarray(result.residual, dtype=float) * 1e6, cascade, "residual (µm)")
    _send_series(rec, "series/iterations", indexes, np.asarray(result.iterations, dtype=float), cascade, "iterations")
    solve_us = np.asarray(result.solve_seconds, dtype=float) * 1e6
    _send_series(rec, "series/solve_time_us", indexes, solve_us, cascade, "solve time (µs)")
    _send_series(
        rec,
        "series/verdict",
        indexes,
        np.asarray(result.verdict, dtype=float),
        cascade,
        VERDICT_TITLE,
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


def _px(points: float) -> np.ndarray:
    """A radius in screen points (half a line's width), whatever the zoom."""
    return np.asarray(rr.components.Radius.ui_points(points))


def _estimates(result: ReplayResult) -> list[tuple[str, np.ndarray]]:
    """The poses of each estimate, NaN where it has none: reference (if any), network, cascade, baseline (if run)."""
    pairs = [("network", result.network), ("cascade", result.cascade)]
    if result.reference is not None:
        pairs.insert(0, ("reference", result.reference))
    if result.baseline is not None:
        converged = np.asarray(result.baseline_verdict) == Verdict.CONVERGED
        pairs.append(("baseline", np.where(converged[:, None], np.asarray(result.baseline, dtype=float), np.nan)))
    return pairs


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

    Neither blocks. The web viewer runs in a child process, and the recording is served to it as a
    file from a thread of ours, until `stop_serving()` or the caller's exit, so a caller that wants
    it kept up stays alive (the CLI waits for Ctrl-C). Loaded as a file, the recording opens at its
    first sample and plays (streamed through Rerun's proxy it would open at its last).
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
    """Start `rerun --serve-web` on loopback, wait until its web port accepts connections, and serve `path` to it."""
    grpc_port, web_port = _free_port(), _free_port()
    with tempfile.TemporaryFile() as output:
        process = subprocess.Popen(
            [
                _rerun_binary(),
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
    viewer = f"http://127.0.0.1:{web_port}"
    files = _file_server(path, viewer)
    _served.append(files)
    recording = f"http://127.0.0.1:{files.server_address[1]}/{quote(path.name)}"
    return f"{viewer}/?url={quote(recording, safe='')}"


def _file_server(path: Path, origin: str) -> ThreadingHTTPServer:
    """`path` alone, served at /<its name> on a free loopback port to the web viewer at `origin` (CORS)."""
    name = "/" + quote(path.name)

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            if self.path != name:
                self.send_error(404)
                return
            self.send_response(200)
            self.send_header("Content-Type", "application/octet-stream")
            self.send_header("Content-Length", str(path.stat().st_size))
            self.send_header("Access-Control-Allow-Origin", origin)
            self.end_headers()
            with path.open("rb") as f:
                shutil.copyfileobj(f, self.wfile)

        def log_message(self, format: str, *args: object) -> None:
            """Quiet: the CLI's console is the crew's."""

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


def stop_serving() -> None:
    """Stop every web viewer and file server that `open_viewer(serve=True)` started (also done at interpreter exit)."""
    while _served:
        _stop(_served.pop())


def _stop(served: subprocess.Popen | ThreadingHTTPServer) -> None:
    if served in _served:
        _served.remove(served)
    if isinstance(served, ThreadingHTTPServer):
        served.shutdown()
        served.server_close()
    elif served.poll() is None:
        served.terminate()
        try:
            served.wait(timeout=10)
        except subprocess.TimeoutExpired:
            served.kill()
            served.wait()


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
