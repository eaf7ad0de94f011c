"""Rerun recording of a replay: the robot in the paper's frame {g} (y up) per sample, an overview with fixed
bounds beside a view that follows the platform, the error, residual and verdict series, the worst moments as a
table, and the blueprint that lays them out.

Everything per sample goes through `send_columns` (one chunk per entity), so a replay of thousands of samples writes
in well under a second. The scene's context (stay cables, anchors, driving cables) has a row only where it is known,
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
import shutil
import subprocess
import threading
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from cablesquad.atomic import write_file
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
    log_frame_and_legend,
    log_static,
    overview,
    plot,
    px,
    rerun_binary,
    scene_bounds,
    send_batches,
    send_context,
    send_estimate,
    send_series,
    start_web_viewer,
    stop_process,
    style_context,
    style_estimate,
    verdict_plot,
)
from replay.results import ReplayResult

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
ELLIPSE_POINTS = 33  # points of each drawn ellipse (and of each orientation ray, so they batch together)
CABLE_RESIDUAL_COLOURS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189))  # l1..l4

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
        indexes = _indexes(result)
        _log_scene(rec, robot, result, indexes, bounds)
        _log_series(rec, robot, result, indexes)
        log_static(rec, "audit/worst_moments", rr.TextDocument(moments_markdown(result), media_type=rr.MediaType.MARKDOWN))
        if result.reference is None:
            log_static(rec, "audit/note", rr.TextDocument(NO_REFERENCE_NOTE))
        data = stream.read(flush=True)
    finally:
        rec.disconnect()
    return write_file(path, data or b"")


def blueprint(result: ReplayResult, bounds: np.ndarray, follow_half_width_m: float) -> rrb.Blueprint:
    """The overview of {g} above the follow view and the worst moments, beside a column of taller plots; the blueprint
    and selection panels collapsed to give them room."""
    names = [name for name, _ in _estimates(result)]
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


def _plots(result: ReplayResult) -> list[rrb.View | rrb.Container]:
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


def workspace_bounds(robot: Robot, result: ReplayResult) -> np.ndarray:
    """[[x_min, y_min], [x_max, y_max]] in {g}: every anchor, stay-cable end and platform corner of the replay, with a
    margin; fixed for the whole recording, so the overview does not jump from frame to frame."""
    configs = np.asarray(result.q, dtype=float)[:, 4:]
    return scene_bounds(robot, configs, [poses for _, poses in _estimates(result)])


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


def _indexes(result: ReplayResult) -> Indexes:
    """The two timelines of a replay, "time" (seconds since the first sample) and "sample"."""
    return Indexes(
        time=("duration", np.asarray(result.seconds, dtype=float)), sample=("sequence", np.arange(len(result), dtype=np.int64))
    )


def _log_scene(rec: rr.RecordingStream, robot: Robot, result: ReplayResult, indexes: Indexes, bounds: np.ndarray) -> None:
    log_frame_and_legend(rec, [name for name, _ in _estimates(result)], bounds)
    configs = np.asarray(result.q, dtype=float)[:, 4:]
    driven = result.reference if result.reference is not None else result.cascade
    anchors = send_context(rec, robot, configs, np.asarray(driven, dtype=float), indexes)
    style_context(rec)
    for name, poses in _estimates(result):
        send_estimate(rec, robot, name, np.asarray(poses, dtype=float), indexes)
        style_estimate(rec, name)
    _send_uncertainty(rec, robot, result, indexes)
    _send_no_pose(rec, result, indexes, _last_seen(result, bounds))
    _send_suspects(rec, result, indexes, anchors)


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
    log_static(
        rec,
        "scene/cascade/uncertainty",
        rr.LineStrips2D.from_fields(colors=ESTIMATE_COLOURS["cascade"], radii=px(LINE_PX / 2), draw_order=DRAW_ORDER["cascade"]),
    )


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


def _send_no_pose(rec: rr.RecordingStream, result: ReplayResult, indexes: Indexes, seen: np.ndarray) -> None:
    """`scene/no_pose`: "no pose: <verdict>" where the platform was last seen, at every sample the cascade gave no
    pose; `follow`: the transform that keeps the platform's last known position at the follow view's centre."""
    verdict = np.asarray(result.verdict)
    missing = verdict != Verdict.CONVERGED
    labels = np.array([f"no pose: {Verdict(v).name.lower().replace('_', ' ')}" for v in verdict], dtype=object)
    send_batches(rec, "scene/no_pose", indexes, rr.Points2D, "positions", seen[:, None], missing, labels=labels)
    log_static(
        rec,
        "scene/no_pose",
        rr.Points2D.from_fields(colors=ESTIMATE_COLOURS["cascade"], radii=px(POINT_PX * 2), show_labels=True, draw_order=50.0),
    )
    if len(result):
        translation = np.column_stack([seen * FLIP_Y[:2], np.zeros(len(seen))])
        rec.send_columns("follow", indexes=indexes.at(), columns=rr.Transform3D.columns(translation=translation), strict=True)


def _send_suspects(rec: rr.RecordingStream, result: ReplayResult, indexes: Indexes, anchors: np.ndarray) -> None:
    """`scene/suspect_cable`: a ring on the anchor of the cable a failed sample named (kinematics' suspect cable)."""
    suspects = _suspects(result)
    named = (suspects > 0) & finite_rows(anchors)
    positions = anchors[np.arange(len(result)), np.clip(suspects - 1, 0, 3)][:, None]
    labels = np.array([f"suspect cable {c}" for c in suspects], dtype=object)
    send_batches(rec, "scene/suspect_cable", indexes, rr.Points2D, "positions", positions, named, labels=labels)
    log_static(
        rec,
        "scene/suspect_cable",
        rr.Points2D.from_fields(colors=SUSPECT_COLOUR, radii=px(POINT_PX * 2.5), show_labels=True, draw_order=60.0),
    )


def _suspects(result: ReplayResult) -> np.ndarray:
    """Per sample the suspect cable, 1-4, or 0 (none named, or not judged)."""
    if result.suspect_cable is None:
        return np.zeros(len(result), dtype=np.int64)
    return np.asarray(result.suspect_cable, dtype=np.int64)


def _log_series(rec: rr.RecordingStream, robot: Robot, result: ReplayResult, indexes: Indexes) -> None:
    if result.reference is not None:
        for name, poses in _estimates(result):
            if name == "reference":
                continue
            position, phi = _position_error(poses, result.reference), np.degrees(_phi_error(poses, result.reference))
            colour = ESTIMATE_COLOURS[name]
            if name == "cascade":
                send_series(rec, "series/cascade_error/position_um", indexes, position * 1e6, colour, "position (µm)")
                send_series(rec, "series/cascade_error/phi_mdeg", indexes, phi * 1e3, CASCADE_PHI_COLOUR, "phi (mdeg)")
            else:
                send_series(rec, f"series/position_error_mm/{name}", indexes, position * 1e3, colour, name)
                send_series(rec, f"series/phi_error_deg/{name}", indexes, phi, colour, name)
    cascade = ESTIMATE_COLOURS["cascade"]
    if result.threshold is not None:
        statistic = np.asarray(result.statistic, dtype=float)
        send_series(rec, "series/acceptance/statistic", indexes, statistic, cascade, "T")
        threshold = np.full(len(result), result.threshold)
        send_series(rec, "series/acceptance/threshold", indexes, threshold, THRESHOLD_COLOUR, "threshold")
    send_series(rec, "series/residual_um", indexes, np.asarray(result.residual, dtype=float) * 1e6, cascade, "residual (µm)")
    for cable, colour in enumerate(CABLE_RESIDUAL_COLOURS):
        per_cable = cable_residuals(robot, result)[:, cable] * 1e6
        send_series(rec, f"series/cable_residual_um/l{cable + 1}", indexes, per_cable, colour, f"l{cable + 1}")
    std = np.sqrt(np.einsum("nkk->nk", np.asarray(result.covariance, dtype=float)))
    send_series(rec, "series/std/position_um", indexes, np.hypot(std[:, 0], std[:, 1]) * 1e6, cascade, "position (µm)")
    send_series(rec, "series/std/phi_mdeg", indexes, np.degrees(std[:, 2]) * 1e3, CASCADE_PHI_COLOUR, "phi (mdeg)")
    send_series(rec, "series/iterations", indexes, np.asarray(result.iterations, dtype=float), cascade, "iterations")
    solve_us = np.asarray(result.solve_seconds, dtype=float) * 1e6
    send_series(rec, "series/solve_time_us", indexes, solve_us, cascade, "solve time (µs)")
    send_series(
        rec,
        "series/verdict",
        indexes,
        np.asarray(result.verdict, dtype=float),
        cascade,
        VERDICT_TITLE,
        rr.components.InterpolationMode.StepAfter,
    )


def cable_residuals(robot: Robot, result: ReplayResult) -> np.ndarray:
    """Per sample and cable (N, 4) the cascade pose's length minus the measured one (m); NaN where it has no pose."""
    q = np.asarray(result.q, dtype=float)
    poses = np.asarray(result.cascade, dtype=float)
    known = np.all(np.isfinite(poses), axis=1) & np.all(np.isfinite(q), axis=1)
    out = np.full((len(result), 4), np.nan)
    if known.any():
        out[known] = robot.inverse(poses[known], q[known, 4:]) - q[known, :4]
    return out


def _estimates(result: ReplayResult) -> list[tuple[str, np.ndarray]]:
    """The poses of each estimate, NaN where it has none: reference (if any), network, cascade, baseline (if run)."""
    pairs = [("network", result.network), ("cascade", result.cascade)]
    if result.reference is not None:
        pairs.insert(0, ("reference", result.reference))
    if result.baseline is not None:
        converged = np.asarray(result.baseline_verdict) == Verdict.CONVERGED
        pairs.append(("baseline", np.where(converged[:, None], np.asarray(result.baseline, dtype=float), np.nan)))
    return pairs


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
