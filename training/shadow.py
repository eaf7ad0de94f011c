"""Shadow replay: the retraining's new logs replayed with the champion and with the challenger (replay/run.py's
`replay_log`, the field samples' acceptance as the gates judge it), summarised per log and model for the report and
drawn together in one Rerun recording, so that a person can look before trusting a promotion. It informs; it gates
nothing.

The recording lays the logs end to end on its timelines ("time": seconds since the first log's first sample, SHADOW_GAP_S
between logs; "sample"), under `scene/reference`, `scene/champion` and `scene/challenger` (each model's cascade pose)
and `series/<what>/<model>`; `shadow/logs` says where each log starts. Its drawing is recorder/rerun_scene.py's.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from cablesquad.atomic import write_file
from cablesquad.errors import UserError
from kinematics.cascade import CascadeEstimator
from kinematics.fk import Verdict
from kinematics.network import PoseNetwork
from kinematics.robot import Robot
from recorder.rerun_scene import (
    COLOUR_NAMES,
    ESTIMATE_COLOURS,
    Indexes,
    log_frame_and_legend,
    log_static,
    overview,
    plot,
    scene_bounds,
    send_context,
    send_estimate,
    send_scalars,
    style_context,
    style_estimate,
    style_series,
    verdict_plot,
)
from replay.results import ReplayResult, phi_error, position_error
from replay.run import replay_log
from training.paired import fell_back

MODELS = ("champion", "challenger")
SHADOW_GAP_S = 1.0  # between one log's last sample and the next one's first on the recording's time line
TIMELINES = ("time", "sample")
STEP = rr.components.InterpolationMode.StepAfter


@dataclass(frozen=True)
class Shadow:
    """The replays by log and model, each replay's wall time (s), the logs that could not be replayed (why), the new
    logs beyond the cap, and the cap."""

    models: dict[str, str]  # model -> version
    max_logs: int
    replays: dict[str, dict[str, ReplayResult]] = field(default_factory=dict)
    seconds: dict[str, dict[str, float]] = field(default_factory=dict)
    failed: dict[str, str] = field(default_factory=dict)
    left_out: list[str] = field(default_factory=list)


def shadow_replay(
    logs: Sequence[Path], robot: Robot, models: dict[str, Path], *, residual_tol: float | None, max_logs: int
) -> Shadow:
    """The first `max_logs` of `logs` replayed (batch) with each of `models` (champion and challenger folders);
    a log that cannot be replayed is named with why, and the rest goes on."""
    networks = {label: PoseNetwork(folder) for label, folder in models.items()}
    estimators = {label: CascadeEstimator(robot, net, residual_tol=residual_tol) for label, net in networks.items()}
    shadow = Shadow({label: net.version for label, net in networks.items()}, max_logs, left_out=[str(p) for p in logs[max_logs:]])
    for path in logs[:max_logs]:
        try:
            runs = {label: _timed(path, robot, estimator) for label, estimator in estimators.items()}
        except UserError as exc:  # replay's ReplayError: unreadable, damaged beyond use, no samples
            shadow.failed[str(path)] = str(exc).removeprefix(f"{path}: ")
            continue
        shadow.replays[str(path)] = {label: result for label, (result, _) in runs.items()}
        shadow.seconds[str(path)] = {label: seconds for label, (_, seconds) in runs.items()}
    return shadow


def _timed(path: Path, robot: Robot, estimator: CascadeEstimator) -> tuple[ReplayResult, float]:
    began = time.perf_counter()
    result = replay_log(path, robot, estimator).result
    return result, time.perf_counter() - began


def shadow_section(shadow: Shadow) -> dict:
    """The report's `shadow`: the models, the cap, per log and model `replay_summary` (and the replay's wall time),
    the logs not replayed and those left out."""
    logs = {
        log: {label: replay_summary(result) | {"replay_seconds": shadow.seconds[log][label]} for label, result in runs.items()}
        for log, runs in shadow.replays.items()
    }
    return {
        "models": shadow.models,
        "max_logs": shadow.max_logs,
        "logs": logs,
        "failed": shadow.failed,
        "left_out": shadow.left_out,
    }


def replay_summary(result: ReplayResult) -> dict:
    """One replay as the shadow table shows it: samples, the converged share, every verdict's count, median
    iterations, the fallback share, the median solve time (µs per sample, a batch's share), and with a reference the
    network's and the cascade's (converged samples) errors. A replayed log has samples (`replay_log` refuses one
    without)."""
    converged = result.verdict == Verdict.CONVERGED
    summary: dict = {
        "samples": len(result),
        "converged": float(converged.mean()),
        "verdicts": {v.name.lower(): int(np.sum(result.verdict == v)) for v in Verdict},
        "iterations_median": float(np.median(result.iterations)),
        "fallback_share": float(fell_back(result.stage).mean()),
        "solve_us_median": float(np.median(result.solve_seconds) * 1e6),
        "network": None,
        "cascade": None,
    }
    if result.reference is not None:
        summary["network"] = pose_errors(result.network, result.reference)
        summary["cascade"] = pose_errors(np.where(converged[:, None], result.cascade, np.nan), result.reference)
    return summary


def pose_errors(poses: np.ndarray, reference: np.ndarray) -> dict | None:
    """RMS and largest position error (mm) and phi error (deg) over the samples where both are known; None where
    there are none."""
    position, phi = position_error(poses, reference), phi_error(poses, reference)
    known = np.isfinite(position) & np.isfinite(phi)
    if not known.any():
        return None
    position, phi = position[known] * 1e3, np.degrees(np.abs(phi[known]))
    return {
        "samples": int(known.sum()),
        "position_rms_mm": float(np.sqrt(np.mean(position**2))),
        "position_max_mm": float(position.max()),
        "phi_rms_deg": float(np.sqrt(np.mean(phi**2))),
        "phi_max_deg": float(phi.max()),
    }


# series/<key>/<model>, drawn where the log has a reference: (title, error, its scale from m or rad, of which estimate)
ERROR_SERIES = {
    "network_position_error_mm": ("network alone: position error (mm)", position_error, 1e3, "network"),
    "network_phi_error_deg": ("network alone: phi error (deg)", phi_error, np.degrees(1.0), "network"),
    "cascade_position_error_um": ("cascade: position error (µm)", position_error, 1e6, "cascade"),
    "cascade_phi_error_mdeg": ("cascade: phi error (mdeg)", phi_error, np.degrees(1.0) * 1e3, "cascade"),
}


def shadow_markdown(section: dict | None, recording: str | None) -> list[str]:
    """The report's "Shadow replay" section: the table per log and model, the logs not replayed or left out, and the
    recording's name; without a champion, that there is none to replay against."""
    lines = ["## Shadow replay", ""]
    if section is None:
        return [*lines, "No champion: nothing to replay the new logs against."]
    models = section["models"]
    shown = len(section["logs"]) + len(section["failed"])
    if not shown:
        lines.append(f"No new log replayed (`shadow.max_logs` = {section['max_logs']}).")
    else:
        lines += [
            f"The first {shown} of the new logs (at most `shadow.max_logs` = {section['max_logs']}) replayed with the champion "
            f"{models['champion']} and with the challenger {models['challenger']}, as `replay run` replays a log (batch), "
            "a field pose accepted as the gates accept one. It informs; it gates nothing."
            + (f" Recording: `{recording}` (both models, the reference and their errors over time)." if recording else ""),
            "",
        ]
    if section["logs"]:
        lines += [
            "| log | model | samples | converged | ambiguous | not converged | other verdicts | network position RMS (mm) "
            "| cascade position RMS (mm) | cascade phi RMS (deg) | median iterations | wide/global | solve (µs/sample) |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        lines += [_row(Path(log).name, label, s) for log, runs in section["logs"].items() for label, s in runs.items()]
    if section["failed"]:
        lines += ["", f"Not replayed ({len(section['failed'])}):", *[f"- `{p}`: {why}" for p, why in section["failed"].items()]]
    if section["left_out"]:
        lines += ["", f"Left out by the cap ({len(section['left_out'])}):", *[f"- `{p}`" for p in section["left_out"]]]
    return lines


def _row(log: str, label: str, s: dict) -> str:
    verdicts = s["verdicts"]
    other = s["samples"] - verdicts["converged"] - verdicts["ambiguous"] - verdicts["not_converged"]
    errors = [
        _number(s["network"], "position_rms_mm"),
        _number(s["cascade"], "position_rms_mm"),
        _number(s["cascade"], "phi_rms_deg"),
    ]
    return (
        f"| {log} | {label} | {s['samples']:,} | {s['converged']:.2%} | {verdicts['ambiguous']} | {verdicts['not_converged']} "
        f"| {other} | {' | '.join(errors)} | {s['iterations_median']:g} | {s['fallback_share']:.2%} "
        f"| {s['solve_us_median']:,.0f} |"
    )


def _number(errors: dict | None, key: str) -> str:
    return "no reference" if errors is None else format(errors[key], ".3g")


def write_shadow_recording(path: Path, robot: Robot, shadow: Shadow) -> Path:
    """Every replayed log as one `.rrd` with its blueprint: the reference, each model's cascade pose, the context, and
    per model the errors, iterations and verdicts as series; written atomically, as replay/view.py writes its own."""
    rec = rr.RecordingStream("cablesquad-shadow")
    stream = rr.binary_stream(recording=rec)
    runs = list(shadow.replays.values())
    referenced = any(models["champion"].reference is not None for models in runs)
    names = ["reference", *MODELS] if referenced else list(MODELS)
    try:
        rec.send_recording_name(f"shadow replay: champion {shadow.models['champion']}, challenger {shadow.models['challenger']}")
        bounds = _bounds(robot, runs)
        rec.send_blueprint(_blueprint(names, bounds, referenced))
        log_frame_and_legend(rec, names, bounds)
        style_context(rec)
        for name in names:
            style_estimate(rec, name)
        _style_series(rec, referenced)
        starts = _send_logs(rec, robot, shadow)
        log_static(rec, "shadow/logs", rr.TextDocument(_starts_markdown(starts), media_type=rr.MediaType.MARKDOWN))
        data = stream.read(flush=True)
    finally:
        rec.disconnect()
    return write_file(path, data or b"")


def _bounds(robot: Robot, runs: list[dict[str, ReplayResult]]) -> np.ndarray:
    """The fixed bounds of every log's scene: its anchors and stay cables and every pose drawn."""
    configs = np.concatenate([np.asarray(models["champion"].q, dtype=float)[:, 4:] for models in runs])
    poses = [np.asarray(r.cascade, dtype=float) for models in runs for r in models.values()]
    poses += [
        np.asarray(models["champion"].reference, dtype=float) for models in runs if models["champion"].reference is not None
    ]
    return scene_bounds(robot, configs, poses)


def _send_logs(rec: rr.RecordingStream, robot: Robot, shadow: Shadow) -> list[tuple[str, float, int, int]]:
    """Each log's scene and series, end to end on the timelines; returns (log, start s, first sample, samples)."""
    starts, offset, first = [], 0.0, 0
    for log, models in shadow.replays.items():
        some = models["champion"]
        indexes = Indexes(
            time=("duration", offset + some.seconds), sample=("sequence", first + np.arange(len(some), dtype=np.int64))
        )
        reference = None if some.reference is None else np.asarray(some.reference, dtype=float)
        driven = reference if reference is not None else np.asarray(some.cascade, dtype=float)
        send_context(rec, robot, np.asarray(some.q, dtype=float)[:, 4:], driven, indexes)
        if reference is not None:
            send_estimate(rec, robot, "reference", reference, indexes)
        for label, result in models.items():
            _send_model(rec, robot, label, result, reference, indexes)
        starts.append((Path(log).name, offset, first, len(some)))
        offset += float(some.seconds[-1]) + SHADOW_GAP_S
        first += len(some)
    return starts


def _send_model(
    rec: rr.RecordingStream, robot: Robot, label: str, result: ReplayResult, reference: np.ndarray | None, indexes: Indexes
) -> None:
    """One model's cascade pose in the scene, and its errors (with a reference), iterations and verdicts as series."""
    estimates = {"network": np.asarray(result.network, dtype=float), "cascade": np.asarray(result.cascade, dtype=float)}
    send_estimate(rec, robot, label, estimates["cascade"], indexes)
    if reference is not None:
        for key, (_, error, scale, which) in ERROR_SERIES.items():
            send_scalars(rec, f"series/{key}/{label}", indexes, error(estimates[which], reference) * scale)
    send_scalars(rec, f"series/iterations/{label}", indexes, np.asarray(result.iterations, dtype=float))
    send_scalars(rec, f"series/verdict/{label}", indexes, np.asarray(result.verdict, dtype=float))


def _style_series(rec: rr.RecordingStream, referenced: bool) -> None:
    """Each series' colour (its model's) and name."""
    keys = [*(ERROR_SERIES if referenced else ()), "iterations", "verdict"]
    for key in keys:
        for label in MODELS:
            style_series(rec, f"series/{key}/{label}", ESTIMATE_COLOURS[label], label, STEP if key == "verdict" else None)


def _blueprint(names: list[str], bounds: np.ndarray, referenced: bool) -> rrb.Blueprint:
    """The overview of {g} above the logs' starts, beside the errors (as tabs), the iterations and the verdicts."""
    colours = ", ".join(f"{label} ({COLOUR_NAMES[label]})" for label in MODELS)
    plots: list[rrb.View | rrb.Container] = []
    if referenced:
        titles = {key: f"{title}: {colours}" for key, (title, *_) in ERROR_SERIES.items()}
        plots += [
            rrb.Tabs(*(plot(f"series/{key}", titles[key]) for key in ERROR_SERIES if key.startswith("network"))),
            rrb.Tabs(*(plot(f"series/{key}", titles[key]) for key in ERROR_SERIES if key.startswith("cascade"))),
        ]
    plots += [plot("series/iterations", f"iterations: {colours}"), verdict_plot()]
    left = rrb.Vertical(
        overview(names, bounds, TIMELINES), rrb.TextDocumentView(origin="shadow/logs", name="logs"), row_shares=[4, 1]
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(*plots), column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def _starts_markdown(starts: list[tuple[str, float, int, int]]) -> str:
    """Where each log starts on the recording's timelines."""
    lines = ["| log | starts at time (s) | first sample | samples |", "| --- | --- | --- | --- |"]
    return "\n".join(lines + [f"| {log} | {start:.3f} | {first} | {count:,} |" for log, start, first, count in starts])
