"""Rerun recording of a replay: the robot in the paper's frame {g} (y up) per sample, an overview with fixed
bounds beside a view that follows the platform, the error, residual and verdict series, the worst moments as a
table, and the blueprint that lays them out.

Everything per sample goes through `send_columns` (one chunk per entity and window: `RecordingWriter` is given a long
log's replay a time window at a time, and carries across a window's edge what the scene needs from before it), so a
replay of thousands of samples writes in well under a second. The scene's context (stay cables, anchors, driving cables) has a row only where it is known,
so a sample with invalid input keeps the last scene; each estimate (platform outline and position) has a row at
every sample, an empty batch where that estimate has no pose, so a viewer never shows a stale pose as current, and
`scene/no_pose` marks those samples with "no pose: <verdict>" where the platform was last seen, and
`scene/suspect_cable` rings the anchor of the cable a failed sample named; `scene/cascade/uncertainty` draws the
cascade's 3-sigma position ellipse and orientation band to scale.

The scene's drawing, its styles, the overview and the plots' pieces are recorder/rerun_scene.py's, shared with the
recorder's live view. Rerun's 2D views draw +y downward; the static transform on `scene` mirrors y, so the data stay
in {g} (metres) and the screen shows y up as the paper's figures do. Trajectories are logged as one segment per sample (from the
previous sample to this one, only where both are known) under `scene/<estimate>/trajectory`, shown from the start
to the time cursor. Line widths and point sizes are in screen points, so zooming does not clutter.

Rerun 0.46's blueprint cannot place the time cursor, nor does its web viewer honour a `#when=` URL fragment (tried):
`open_viewer` serves the recording as a file, which opens at the first sample and plays, and `audit/worst_moments`
lists the times worth jumping to.
"""

from __future__ import annotations

import atexit
import contextlib
import shutil
import subprocess
import threading
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from types import TracebackType
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from cablesquad.atomic import require_writable, staged_file
from kinematics.fk import Verdict
from kinematics.robot import Robot
from recorder.rerun_scene import (
    BACKGROUND,
    DRAW_ORDER,
    ESTIMATE_COLOURS,
    FLIP_Y,
    LINE_PX,
    POINT_PX,
    VERDICT_TITLE,
    Indexes,
    everything_so_far,
    finite_rows,
    framed,
    log_frame_and_legend,
    log_static,
    overview,
    plot,
    px,
    rerun_binary,
    scene_extent,
    send_batches,
    send_context,
    send_estimate,
    send_scalars,
    start_web_viewer,
    stop_process,
    style_context,
    style_estimate,
    style_series,
    verdict_plot,
)
from replay.results import Digest, ReplayResult, digest, phi_error, position_error

NO_REFERENCE_NOTE = "no reference pose in this log: estimates, residuals and verdicts only"
CASCADE_PHI_COLOUR = (240, 130, 0)
SUSPECT_COLOUR = (255, 0, 200)
THRESHOLD_COLOUR = (120, 120, 120)
ACCEPTANCE_TITLE = "acceptance test: T (red), accepted up to its threshold (grey)"
FOLLOW_PLATFORM_RADII = 3.0  # half the follow view's width, in platform radii
TIMELINES = ("time", "sample")
LARGEST = 3  # samples listed per largest-error entry of the worst moments
MAX_RUNS = 20  # runs of samples without a pose listed in the worst moments (the rest counted)
UNCERTAINTY_SIGMA = 3.0  # standard deviations the cascade's position ellipse and orientation band span
# "no pose: <verdict>" by verdict code (0..5), and "suspect cable <n>" by cable (1-4; 0 is never shown)
NO_POSE_LABELS = np.array([f"no pose: {v.name.lower().replace('_', ' ')}" for v in sorted(Verdict)], dtype=object)
SUSPECT_LABELS = np.array([f"suspect cable {c}" for c in range(5)], dtype=object)
ELLIPSE_POINTS = 33  # points of each drawn ellipse (and of each orientation ray, so they batch together)
FLUSH_TIMEOUT_S = 120.0  # a window's recording not written by then: Rerun's file sink failed (a full disk)
CABLE_RESIDUAL_COLOURS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189))  # l1..l4

_served: list[subprocess.Popen | ThreadingHTTPServer] = []


def write_recording(path: Path, robot: Robot, result: ReplayResult, *, application_id: str = "cablesquad-replay") -> Path:
    """Write `result` as an `.rrd` recording with its blueprint (`RecordingWriter`, in one window); returns `path`."""
    with RecordingWriter(path, robot, result.name, application_id=application_id) as recording:
        recording.write(result)
        return recording.finish(digest(result))


class RecordingWriter:
    """A replay's `.rrd` recording, written a time window of the log at a time (`write`, in time order) and completed
    by `finish` with what needs the whole log: the worst moments, and the overview's bounds where later windows
    widened those of the first (the blueprint sent again). Rerun's file sink writes it, from a thread of its own, to a
    hidden file beside `path`, flushed after every window (so Rerun holds one window) and renamed into place by
    `finish` once its footer is found complete; a write the sink failed (a full disk) is a flush that does not end,
    reported as an OSError, so a recording cut short never looks complete, and leaving the `with` block without
    `finish` leaves no file at `path`."""

    def __init__(self, path: Path, robot: Robot, name: str, *, application_id: str = "cablesquad-replay") -> None:
        self.path, self.robot = Path(path), robot
        self._stack = contextlib.ExitStack()
        self._staging = self._stack.enter_context(staged_file(self.path))
        self.rec = rr.RecordingStream(application_id)
        self._stack.callback(self.rec.disconnect)
        self.rec.save(self._staging)
        self.rec.send_recording_name(name)
        self.scene = _SceneState()
        self.finished = False

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None) -> None:
        """Without `finish` (a replay that failed): the hidden file removed, nothing at `path`."""
        if not self.finished:
            self._stack.__exit__(*((kind, error, trace) if kind is not None else _UNFINISHED))

    def write(self, result: ReplayResult) -> None:
        """The scene and the series of one window's samples (the styles and the layout with the first)."""
        first = self.scene.extent is None
        indexes = self.scene.indexes(result)
        farthest = self.scene.farthest_of(self.robot, result.q)
        self.scene.widen(scene_extent(self.robot, np.asarray(result.q, dtype=float)[:, 4:], _poses(result), farthest))
        if first:
            self._style(result)
            self._layout(result)
        _log_scene(self.rec, self.robot, result, indexes, farthest, self.scene)
        for entity, values, *_ in _series(self.robot, result):
            send_scalars(self.rec, entity, indexes, values)
        self._flush()

    def finish(self, whole: Digest) -> Path:
        """The worst moments of the whole log, the blueprint again where the bounds grew, the file in place; returns
        the path."""
        if self.scene.bounds is None:  # no window written: the layout of an empty replay
            self.scene.widen(scene_extent(self.robot, np.empty((0, 6)), []))
            self._style(whole)
        if self.scene.bounds is None or not np.array_equal(framed(self.scene.whole()), self.scene.bounds):
            self._layout(whole)
        self.scene.resolve(self.rec)
        log_static(self.rec, "audit/worst_moments", rr.TextDocument(moments_markdown(whole), media_type=rr.MediaType.MARKDOWN))
        self._flush()
        self.rec.disconnect()  # the sink writes the footer
        _check_complete(self._staging)
        self.finished = True
        self._stack.close()
        return self.path

    def _style(self, shown: ReplayResult | Digest) -> None:
        """Every entity's static style, and the note of a log without a reference."""
        names = _names(shown)
        style_context(self.rec)
        for name in names:
            style_estimate(self.rec, name)
        style_markers(self.rec)
        if isinstance(shown, ReplayResult):
            for entity, _, colour, label, interpolation in _series(self.robot, shown):
                style_series(self.rec, entity, colour, label, interpolation)
        if shown.reference is None:
            log_static(self.rec, "audit/note", rr.TextDocument(NO_REFERENCE_NOTE))

    def _layout(self, shown: ReplayResult | Digest) -> None:
        """The frame, the legend and the blueprint within the bounds of the samples written so far."""
        self.scene.bounds = framed(self.scene.whole())
        log_frame_and_legend(self.rec, _names(shown), self.scene.bounds)
        self.rec.send_blueprint(blueprint(shown, self.scene.bounds, FOLLOW_PLATFORM_RADII * self.robot.platform_radius))

    def _flush(self) -> None:
        """Wait until the sink has written everything logged so far; an OSError naming why where it cannot."""
        try:
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError:
            require_writable(self._staging.parent)  # a full disk or a read-only folder, named
            raise OSError(f"{self.path}: Rerun could not write the recording (its error is printed above)") from None


_UNFINISHED: tuple[type[BaseException], BaseException, None] = (RuntimeError, RuntimeError("recording not finished"), None)


def _check_complete(path: Path) -> None:
    """An OSError unless the recording at `path` ends with its footer (Rerun writes it last)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "RRD file has no footer": cut short
        try:
            RrdReader(path)
        except (RuntimeError, Warning) as exc:
            raise OSError(f"{path}: the recording was cut short ({exc})") from None


class _SceneState:
    """What the scene carries from one window to the next: the samples so far (the sample timeline) and the first
    time, the stay cables' farthest anchor so far, the last pose of each estimate (a trajectory's segment across a
    window's edge), the platform's last known position (for `scene/no_pose` and `follow`; samples before any is known
    wait for the first), and the extent of the scene so far (the overview's bounds)."""

    def __init__(self) -> None:
        self.samples = 0
        self.origin_ns: int | None = None
        self.farthest = np.full(2, np.nan)
        self.last_pose: dict[str, np.ndarray] = {}
        self.seen: np.ndarray | None = None
        self.waiting: list[tuple[Indexes, np.ndarray]] = []
        self.extent: np.ndarray | None = None
        self.bounds: np.ndarray | None = None

    def indexes(self, result: ReplayResult) -> Indexes:
        """The two timelines of a window's samples: "time" (seconds since the log's first sample) and "sample"."""
        if self.origin_ns is None and len(result):
            self.origin_ns = int(result.time_ns[0])
        seconds = (result.time_ns - (self.origin_ns or 0)) * 1e-9
        first, self.samples = self.samples, self.samples + len(result)
        return Indexes(time=("duration", np.asarray(seconds, dtype=float)), sample=("sequence", np.arange(first, self.samples)))

    def farthest_of(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        """Per sample and stay cable (N, 2) the travel of its farthest anchor so far in the log (0 before any is known)."""
        u = np.asarray(q, dtype=float)[:, 4:8]
        per_sample = np.column_stack([np.fmax.reduce(u[:, robot.angle_column == column], axis=1) for column in (0, 1)])
        running = np.fmax.accumulate(np.vstack([self.farthest, per_sample]), axis=0)[1:]
        if len(running):
            self.farthest = running[-1]
        return np.nan_to_num(running, nan=0.0)

    def whole(self) -> np.ndarray:
        """The extent of every sample so far."""
        if self.extent is None:
            raise ValueError("no extent before the first window")
        return self.extent

    def widen(self, extent: np.ndarray) -> None:
        """The scene's extent so far, grown to hold `extent`."""
        if self.extent is not None:
            extent = np.stack([np.minimum(self.extent[0], extent[0]), np.maximum(self.extent[1], extent[1])])
        self.extent = extent

    def no_pose(self, rec: rr.RecordingStream, result: ReplayResult, indexes: Indexes) -> None:
        """`scene/no_pose` and `follow` of a window's samples (`_send_no_pose`) at the platform's last known position;
        before the first known, at the first (a window with none waits for it)."""
        seen = _last_seen(result, self.seen)
        known = np.flatnonzero(np.all(np.isfinite(seen), axis=1))
        if not len(known):
            self.waiting.append((indexes, np.asarray(result.verdict)))
            return
        seen[: known[0]] = seen[known[0]]
        self.seen = seen[-1]
        for waiting, verdict in self.waiting:
            _send_no_pose(rec, verdict, waiting, np.broadcast_to(seen[0], (len(verdict), 2)))
        self.waiting = []
        _send_no_pose(rec, np.asarray(result.verdict), indexes, seen)

    def resolve(self, rec: rr.RecordingStream) -> None:
        """The samples still waiting for a known position: at the workspace's centre (nothing was ever known)."""
        centre = self.bounds.mean(axis=0) if self.bounds is not None else np.zeros(2)
        for indexes, verdict in self.waiting:
            _send_no_pose(rec, verdict, indexes, np.broadcast_to(centre, (len(verdict), 2)))
        self.waiting = []


def blueprint(result: ReplayResult | Digest, bounds: np.ndarray, follow_half_width_m: float) -> rrb.Blueprint:
    """The overview of {g} above the follow view and the worst moments, beside a column of taller plots; the blueprint
    and selection panels collapsed to give them room."""
    names = _names(result)
    overview_ = overview(names, bounds, TIMELINES)
    h = follow_half_width_m
    follow = rrb.Spatial2DView(
        origin="/follow",
        contents=["/scene/**", "- /scene/legend", "- /scene/frame"],
        name="following the platform",
        background=BACKGROUND,
        visual_bounds=rrb.VisualBounds2D(x_range=(-h, h), y_range=(-h, h)),
        overrides={f"scene/{name}/trajectory": everything_so_far(TIMELINES) for name in names},
    )
    texts = [rrb.TextDocumentView(origin="audit/worst_moments", name="worst moments")]
    if result.reference is None:
        texts.insert(0, rrb.TextDocumentView(origin="audit/note", name="note"))
    left = rrb.Vertical(overview_, rrb.Horizontal(follow, rrb.Tabs(*texts), column_shares=[1, 1]), row_shares=[3, 2])
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(*_plots(result)), column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
    )


def _plots(result: ReplayResult | Digest) -> list[rrb.View | rrb.Container]:
    """Position and phi errors (the cascade's on an axis of its own), the solver's series as tabs, the verdict on a
    fixed range; each title names its series' colours, so no legend covers the data."""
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
            plot("series/cable_residual_um", "residual per cable (µm): l1 blue, l2 orange, l3 green, l4 purple"),
            plot("series/std", "cascade standard deviation: position (µm, red), phi (mdeg, orange)"),
            plot("series/iterations", "iterations"),
            plot("series/solve_time_us", "solve time (µs)"),
        ),
        verdict_plot(),
    ]
    return plots


@dataclass(frozen=True)
class Moment:
    """One line of the worst moments: what, over which samples (first..last), and how much."""

    what: str
    first: int
    last: int
    value: str


def worst_moments(result: ReplayResult | Digest) -> list[Moment]:
    """The LARGEST position errors of each estimate (with a reference), largest first, then each run of samples
    without a cascade pose, in time order, with its verdicts and the suspect cables it named."""
    moments = []
    if result.reference is not None:
        for name, poses in _estimates(result):
            if name == "reference":
                continue
            error = position_error(poses, result.reference)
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


def moments_markdown(result: ReplayResult | Digest) -> str:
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


def _log_scene(
    rec: rr.RecordingStream, robot: Robot, result: ReplayResult, indexes: Indexes, farthest: np.ndarray, scene: _SceneState
) -> None:
    """A window's scene: the context (stay cables drawn past `farthest`), each estimate and its trajectory (from the
    previous window's last pose on), the cascade's uncertainty, the samples without a pose and the suspect cables."""
    configs = np.asarray(result.q, dtype=float)[:, 4:]
    driven = result.reference if result.reference is not None else result.cascade
    anchors = send_context(rec, robot, configs, np.asarray(driven, dtype=float), indexes, farthest)
    for name, poses in _estimates(result):
        poses = np.asarray(poses, dtype=float)
        send_estimate(rec, robot, name, poses, indexes)
        _send_edge(rec, name, scene.last_pose.get(name), poses, indexes)
        if len(poses):
            scene.last_pose[name] = poses[-1]
    _send_uncertainty(rec, robot, result, indexes)
    scene.no_pose(rec, result, indexes)
    _send_suspects(rec, result, indexes, anchors)


def _send_edge(rec: rr.RecordingStream, name: str, last: np.ndarray | None, poses: np.ndarray, indexes: Indexes) -> None:
    """The trajectory's segment from the last pose of the previous window (`last`) to the first of this one, where both
    are known."""
    if last is None or not len(poses) or not (np.isfinite(last).all() and np.isfinite(poses[0]).all()):
        return
    segment = rr.LineStrips2D.columns(strips=np.stack([last[:2], poses[0, :2]])[None])
    rec.send_columns(f"scene/{name}/trajectory", indexes=indexes.at(np.array([0])), columns=segment, strict=True)


def style_markers(rec: rr.RecordingStream) -> None:
    """The styles of the cascade's uncertainty, the no-pose marker and the suspect cable's ring."""
    log_static(
        rec,
        "scene/cascade/uncertainty",
        rr.LineStrips2D.from_fields(colors=ESTIMATE_COLOURS["cascade"], radii=px(LINE_PX / 2), draw_order=DRAW_ORDER["cascade"]),
    )
    log_static(
        rec,
        "scene/no_pose",
        rr.Points2D.from_fields(colors=ESTIMATE_COLOURS["cascade"], radii=px(POINT_PX * 2), show_labels=True, draw_order=50.0),
    )
    log_static(
        rec,
        "scene/suspect_cable",
        rr.Points2D.from_fields(colors=SUSPECT_COLOUR, radii=px(POINT_PX * 2.5), show_labels=True, draw_order=60.0),
    )


def _send_uncertainty(rec: rr.RecordingStream, robot: Robot, result: ReplayResult, indexes: Indexes) -> None:
    """`scene/cascade/uncertainty`: at each converged sample the cascade's UNCERTAINTY_SIGMA ellipse of position
    (from its covariance) and two rays, one platform radius long, at phi -/+ UNCERTAINTY_SIGMA standard deviations: drawn
    to scale, so they show where the pose is poorly determined and vanish into the marker where it is not."""
    poses, known = np.asarray(result.cascade, dtype=float), result.verdict == Verdict.CONVERGED
    covariance = np.where(known[:, None, None], np.asarray(result.covariance, dtype=float), 0.0)
    centre = np.nan_to_num(poses[:, :2])
    strips = np.concatenate(
        [uncertainty_ellipse(centre, covariance)[:, None], _phi_band(robot, centre, poses, covariance)], axis=1
    )
    send_batches(rec, "scene/cascade/uncertainty", indexes, rr.LineStrips2D, "strips", strips, known)


def uncertainty_ellipse(centre: np.ndarray, covariance: np.ndarray, points: int = ELLIPSE_POINTS) -> np.ndarray:
    """Per sample the closed UNCERTAINTY_SIGMA ellipse {c + d : d^T C^-1 d = sigma^2} of the position covariance C
    (the upper-left 2 x 2 of `covariance`, (N, 3, 3)), as `points` points (N, points, 2)."""
    values, vectors = np.linalg.eigh(covariance[:, :2, :2])
    angle = np.linspace(0.0, 2.0 * np.pi, points)
    circle = np.stack([np.cos(angle), np.sin(angle)], axis=-1)  # (P, 2)
    axes = vectors * (UNCERTAINTY_SIGMA * np.sqrt(np.maximum(values, 0.0)))[:, None, :]  # columns scaled by sigma_k
    return centre[:, None, :] + np.einsum("nij,pj->npi", axes, circle)


def _phi_band(robot: Robot, centre: np.ndarray, poses: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """Two rays per sample (N, 2, ELLIPSE_POINTS, 2), from the position one platform radius out at phi -/+ sigma_phi
    (UNCERTAINTY_SIGMA of them), each as ELLIPSE_POINTS points so they batch with the ellipse."""
    spread = UNCERTAINTY_SIGMA * np.sqrt(np.maximum(covariance[:, 2, 2], 0.0))
    phi = np.nan_to_num(poses[:, 2])[:, None] + np.stack([-spread, spread], axis=1)  # (N, 2)
    reach = np.linspace(0.0, robot.platform_radius, ELLIPSE_POINTS)
    direction = np.stack([np.cos(phi), np.sin(phi)], axis=-1)  # (N, 2, 2)
    return centre[:, None, None, :] + reach[None, None, :, None] * direction[:, :, None, :]


def _last_seen(result: ReplayResult, before: np.ndarray | None) -> np.ndarray:
    """Per sample the platform's position as last known (reference, else cascade, else network), (N, 2), from
    `before` (the last known in earlier windows) on; NaN until anything is known."""
    seen = np.full((len(result) + 1, 2), np.nan)
    if before is not None:
        seen[0] = before
    for poses in (result.network, result.cascade, result.reference):
        if poses is not None:
            poses = np.asarray(poses, dtype=float)[:, :2]
            known = np.all(np.isfinite(poses), axis=1)
            seen[1:][known] = poses[known]
    carried = np.maximum.accumulate(np.where(np.all(np.isfinite(seen), axis=1), np.arange(len(seen)), 0))
    return seen[carried][1:]


def _send_no_pose(rec: rr.RecordingStream, verdict: np.ndarray, indexes: Indexes, seen: np.ndarray) -> None:
    """`scene/no_pose`: "no pose: <verdict>" where the platform was last seen (`seen`), at every sample the cascade
    gave no pose; `follow`: the transform that keeps the platform's last known position at the follow view's centre."""
    missing = verdict != Verdict.CONVERGED
    labels = NO_POSE_LABELS[np.asarray(verdict, dtype=np.int64)]
    send_batches(rec, "scene/no_pose", indexes, rr.Points2D, "positions", seen[:, None], missing, labels=labels)
    if len(verdict):
        translation = np.column_stack([seen * FLIP_Y[:2], np.zeros(len(seen))])
        rec.send_columns("follow", indexes=indexes.at(), columns=rr.Transform3D.columns(translation=translation), strict=True)


def _send_suspects(rec: rr.RecordingStream, result: ReplayResult, indexes: Indexes, anchors: np.ndarray) -> None:
    """`scene/suspect_cable`: a ring on the anchor of the cable a failed sample named (kinematics' suspect cable)."""
    suspects = _suspects(result)
    named = (suspects > 0) & finite_rows(anchors)
    positions = anchors[np.arange(len(result)), np.clip(suspects - 1, 0, 3)][:, None]
    labels = SUSPECT_LABELS[suspects]
    send_batches(rec, "scene/suspect_cable", indexes, rr.Points2D, "positions", positions, named, labels=labels)


def _suspects(result: ReplayResult | Digest) -> np.ndarray:
    """Per sample the suspect cable, 1-4, or 0 (none named, or not judged)."""
    if result.suspect_cable is None:
        return np.zeros(len(result), dtype=np.int64)
    return np.asarray(result.suspect_cable, dtype=np.int64)


Series = tuple[str, np.ndarray, tuple[int, int, int], str, rr.components.InterpolationMode | None]


def _series(robot: Robot, result: ReplayResult) -> Iterator[Series]:
    """Each scalar series of a window's samples: entity, values, colour, name and interpolation (`send_series`)."""
    cascade = ESTIMATE_COLOURS["cascade"]
    if result.reference is not None:
        for name, poses in _estimates(result):
            if name == "reference":
                continue
            position, phi = position_error(poses, result.reference), np.degrees(phi_error(poses, result.reference))
            colour = ESTIMATE_COLOURS[name]
            if name == "cascade":
                yield "series/cascade_error/position_um", position * 1e6, colour, "position (µm)", None
                yield "series/cascade_error/phi_mdeg", phi * 1e3, CASCADE_PHI_COLOUR, "phi (mdeg)", None
            else:
                yield f"series/position_error_mm/{name}", position * 1e3, colour, name, None
                yield f"series/phi_error_deg/{name}", phi, colour, name, None
    if result.threshold is not None:
        yield "series/acceptance/statistic", np.asarray(result.statistic, dtype=float), cascade, "T", None
        yield "series/acceptance/threshold", np.full(len(result), result.threshold), THRESHOLD_COLOUR, "threshold", None
    yield "series/residual_um", np.asarray(result.residual, dtype=float) * 1e6, cascade, "residual (µm)", None
    per_cable = cable_residuals(robot, result) * 1e6
    for cable, colour in enumerate(CABLE_RESIDUAL_COLOURS):
        yield f"series/cable_residual_um/l{cable + 1}", per_cable[:, cable], colour, f"l{cable + 1}", None
    std = np.sqrt(np.einsum("nkk->nk", np.asarray(result.covariance, dtype=float)))
    yield "series/std/position_um", np.hypot(std[:, 0], std[:, 1]) * 1e6, cascade, "position (µm)", None
    yield "series/std/phi_mdeg", np.degrees(std[:, 2]) * 1e3, CASCADE_PHI_COLOUR, "phi (mdeg)", None
    yield "series/iterations", np.asarray(result.iterations, dtype=float), cascade, "iterations", None
    yield "series/solve_time_us", np.asarray(result.solve_seconds, dtype=float) * 1e6, cascade, "solve time (µs)", None
    step = rr.components.InterpolationMode.StepAfter
    yield "series/verdict", np.asarray(result.verdict, dtype=float), cascade, VERDICT_TITLE, step


def cable_residuals(robot: Robot, result: ReplayResult) -> np.ndarray:
    """Per sample and cable (N, 4) the cascade pose's length minus the measured one (m); NaN where it has no pose."""
    q = np.asarray(result.q, dtype=float)
    poses = np.asarray(result.cascade, dtype=float)
    known = np.all(np.isfinite(poses), axis=1) & np.all(np.isfinite(q), axis=1)
    out = np.full((len(result), 4), np.nan)
    if known.any():
        out[known] = robot.inverse(poses[known], q[known, 4:]) - q[known, :4]
    return out


def _estimates(result: ReplayResult | Digest) -> list[tuple[str, np.ndarray]]:
    """The poses of each estimate, NaN where it has none: reference (if any), network, cascade, baseline (if run)."""
    pairs = [("network", result.network), ("cascade", result.cascade)]
    if result.reference is not None:
        pairs.insert(0, ("reference", result.reference))
    if result.baseline is not None:
        converged = np.asarray(result.baseline_verdict) == Verdict.CONVERGED
        pairs.append(("baseline", np.where(converged[:, None], np.asarray(result.baseline, dtype=float), np.nan)))
    return pairs


def _names(result: ReplayResult | Digest) -> list[str]:
    """The estimates `_estimates` gives, by name."""
    return ["reference"] * (result.reference is not None) + ["network", "cascade"] + ["baseline"] * (result.baseline is not None)


def _poses(result: ReplayResult) -> list[np.ndarray]:
    return [np.asarray(poses, dtype=float) for _, poses in _estimates(result)]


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
            [rerun_binary(), str(path)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
    return _serve(path) if serve else None


def _serve(path: Path) -> str:
    """Start `rerun --serve-web` on loopback, wait until its web port accepts connections, and serve `path` to it."""
    process, _, web_port = start_web_viewer(f"for {path}")
    _served.append(process)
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
    else:
        stop_process(served)


atexit.register(stop_serving)
