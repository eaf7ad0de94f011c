"""Drift and coverage: how new field logs' samples sit against a model's training data.

Per input column, the share of samples outside the training split's range (by more than the
sensor's noise allows); jointly, the share farther from every training sample (in normalised units)
than the held-out samples of the model's own dataset are; the network-alone error and the share
of samples that needed the refinement's wide or global retries on the new logs against a
benchmark; all per bridge and stay cables as the logs' metadata records them, with a verdict in
words and a figure. The ranges are the card's `envelope` (the train split's), as the estimator's
second look uses them, or for an older card the train split's of the dataset it names; the
distances need that dataset's samples (docs/training.md, "Drift and coverage")."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from scipy.spatial import cKDTree

from cablesquad.errors import UserError
from kinematics.cascade import CascadeEstimator, CascadeResult
from kinematics.names import INPUTS
from kinematics.network import PoseNetwork
from kinematics.policy import GLOBAL, TRAINED_MARGIN_SIGMA, WIDE
from kinematics.robot import Robot
from pipeline.arrays import Arrays, load_splits
from pipeline.sources import found_log_samples
from pipeline.store import BuildOptions, Store
from recorder.log_format import METADATA_RUN
from recorder.reader import open_log_file

ENVELOPE_QUANTILE = 0.99  # of the held-out samples' distances to the nearest training sample: the joint envelope
UNRECORDED = "not recorded"
FIGSIZE_IN = (15.0, 4.5)
DPI = 100
BINS = 40


@dataclass(frozen=True)
class LogSamples:
    """One log's samples (q in INPUTS order, reference poses) and where it was recorded (run metadata; "" unrecorded)."""

    path: Path
    bridge: str
    cables: str
    samples: Arrays


@dataclass(frozen=True)
class Envelope:
    """The training inputs' range per column (SI), the margin the sensors' noise allows past it, the normalisation of
    distances (training std, at least the noise), a tree of the training samples and the joint threshold."""

    dataset: str
    ranges_from: str
    low: np.ndarray
    high: np.ndarray
    margin: np.ndarray
    scale: np.ndarray
    tree: cKDTree
    threshold: float
    held_out_median: float

    def distance(self, q: np.ndarray) -> np.ndarray:
        """Each sample's distance to the nearest training sample, in normalised units."""
        return self.tree.query(q / self.scale)[0]


def log_samples(path: Path, samples: Arrays, run: dict[str, str] | None = None) -> LogSamples:
    """A log's samples with the bridge and cables its run metadata (read from `path` unless given) records."""
    run = run_metadata(path) if run is None else run
    return LogSamples(path, run.get("bridge_id", ""), run.get("cable_ids", ""), samples)


def run_metadata(path: Path) -> dict[str, str]:
    """A log's run metadata (robot, bridge, cables), empty when the file is not a readable log (the extraction then
    says why)."""
    try:
        log = open_log_file(path)
        return dict(next((m.metadata for m in log.metadata if m.name == METADATA_RUN), {}))
    except (UserError, OSError, ValueError, EOFError):
        return {}


def read_logs(folder: Path, robot: Robot) -> tuple[list[LogSamples], dict[str, str]]:
    """The samples of every log in `folder` (searched recursively) through the pipeline's field-log extraction, and
    why each log that gives none was skipped; a log of another robot config is refused, as is a folder without
    logs or without any usable sample."""
    if not folder.is_dir():
        raise UserError(f"log folder {folder} does not exist")
    paths = sorted(folder.glob("**/*.mcap"))
    if not paths:
        raise UserError(f"no logs (*.mcap) in {folder}")
    logs, skipped = [], {}
    for path in paths:
        run = run_metadata(path)
        logged = run.get("robot_config_hash")
        if logged is not None and logged != robot.content_hash:
            raise UserError(
                f"{path}: a log of robot {run.get('robot_name', '?')!r} (config {logged[:12]}), not of "
                f"{robot.config.name!r} ({robot.content_hash[:12]}), the robot the model serves; drift compares logs "
                "of that robot only"
            )
        found = found_log_samples(path, robot, BuildOptions.max_gap_s, strict=False)
        if "skipped" in found.lineage or not len(found.poses):
            skipped[str(path)] = found.lineage.get("skipped", "no sample where the streams overlap")
            continue
        logs.append(log_samples(path, Arrays(np.column_stack([found.lengths, found.q]), found.poses), run))
    if not logs:
        reasons = "; ".join(f"{p}: {why}" for p, why in skipped.items())
        raise UserError(f"no usable samples in {folder}: {reasons}")
    return logs, skipped


def joined(logs: list[LogSamples]) -> Arrays:
    """The samples of several logs as one set, in the logs' order."""
    weights = [log.samples.weights for log in logs]
    return Arrays(
        np.vstack([log.samples.q for log in logs]),
        np.vstack([log.samples.poses for log in logs]),
        None if any(w is None for w in weights) else np.concatenate(weights),  # type: ignore[arg-type]
    )


def training_envelope(store: Store, network: PoseNetwork, robot: Robot) -> Envelope:
    """The ranges the card records (`envelope`: the train split's), or for a card written before it recorded them those
    of the train split of the dataset it names; the joint threshold is the ENVELOPE_QUANTILE of that dataset's
    validation and test samples' distances to its train split, plus the noise margin."""
    dataset = network.card["dataset"]["id"]
    try:
        splits = load_splits(store, dataset)
    except UserError as exc:
        raise UserError(
            f"model {network.version}: its training data, dataset {dataset[:16]}, cannot be read ({exc}); drift needs "
            "its samples for the distances to them"
        ) from None
    train = splits["train"].q
    low, high = network.envelope or (train.min(axis=0), train.max(axis=0))
    ranges_from = (
        "the model card's envelope (the train split's range of each input)"
        if network.envelope is not None
        else f"the train split of dataset {dataset[:16]} (the card, written before cards recorded the envelope, has none)"
    )
    noise = robot.noise
    sigma = noise.input_std()
    scale = np.maximum(train.std(axis=0), sigma)
    tree = cKDTree(train / scale)
    held_out = np.vstack([splits["validation"].q, splits["test"].q])
    distances = tree.query(held_out / scale)[0]
    threshold = float(np.quantile(distances, ENVELOPE_QUANTILE) + TRAINED_MARGIN_SIGMA * np.linalg.norm(sigma / scale))
    margin = TRAINED_MARGIN_SIGMA * sigma
    return Envelope(dataset, ranges_from, low, high, margin, scale, tree, threshold, float(np.median(distances)))


def drift_report(
    network: PoseNetwork,
    robot: Robot,
    envelope: Envelope,
    logs: list[LogSamples],
    benchmark: Arrays,
    *,
    estimates: tuple[CascadeResult, CascadeResult] | None = None,
) -> dict:
    """Coverage of the logs' samples by the envelope, and the network's error and the refinement's retries on them
    against `benchmark`, overall and per bridge and cables, with the verdict. `estimates`: the network's cascade results
    on the logs' samples (in the logs' order) and on the benchmark where the caller has them (the retraining's gates);
    otherwise they are estimated here, against the noise model."""
    samples = joined(logs)
    q = samples.q
    below, above = q < envelope.low - envelope.margin, q > envelope.high + envelope.margin
    outside = below | above
    distance = envelope.distance(q)
    far = distance > envelope.threshold
    if estimates is None:
        estimator = CascadeEstimator(robot, network)
        estimates = (estimator.estimate(q), estimator.estimate(benchmark.q))
    field, bench = _per_sample(estimates[0], samples), _per_sample(estimates[1], benchmark)
    owner = np.concatenate([np.full(len(log.samples.q), k) for k, log in enumerate(logs)])
    groups = {}
    for key in dict.fromkeys((log.bridge, log.cables) for log in logs):
        members = [k for k, log in enumerate(logs) if (log.bridge, log.cables) == key]
        mask = np.isin(owner, members)
        groups[_group_name(*key)] = {
            "bridge": key[0] or None,
            "cables": key[1] or None,
            "logs": [str(logs[k].path) for k in members],
            "samples": int(mask.sum()),
            "outside": float(outside[mask].any(axis=1).mean()),
            "outside_columns": [INPUTS[c] for c in np.flatnonzero(outside[mask].any(axis=0))],
            "beyond_joint": float(far[mask].mean()),
            **_summary({k: v[mask] for k, v in field.items()}),
        }
    report = {
        "model": network.version,
        "dataset": envelope.dataset,
        "ranges_from": envelope.ranges_from,
        "samples": len(q),
        "logs": len(logs),
        "margin_sigma": TRAINED_MARGIN_SIGMA,
        "columns": {name: _column(k, envelope, q, below[:, k], above[:, k]) for k, name in enumerate(INPUTS)},
        "outside": float(outside.any(axis=1).mean()),
        "joint": {
            "quantile": ENVELOPE_QUANTILE,
            "threshold": envelope.threshold,
            "beyond": float(far.mean()),
            "median_distance": float(np.median(distance)),
            "held_out_median_distance": envelope.held_out_median,
            "histogram": _histogram(distance, envelope.threshold),
        },
        "new_logs": _summary(field),
        "benchmark": _summary(bench),
        "groups": groups,
    }
    report["verdict"] = verdict(report)
    return report


def _histogram(distance: np.ndarray, threshold: float) -> dict[str, list]:
    """BINS equal bins of the distances, from 0 to past the farthest and the threshold, for the figure."""
    counts, edges = np.histogram(distance, bins=BINS, range=(0.0, 1.05 * max(float(distance.max()), threshold)))
    return {"edges": edges.tolist(), "counts": counts.tolist()}


def _per_sample(result: CascadeResult, samples: Arrays) -> dict[str, np.ndarray]:
    """Per sample: the network's position error (mm) and angle error (deg), the refinement's stage and whether it
    converged."""
    error = result.guesses - samples.poses
    return {
        "position_mm": np.hypot(error[:, 0], error[:, 1]) * 1e3,
        "phi_deg": np.degrees(np.abs(error[:, 2])),
        "stage": np.asarray(result.stage),
        "converged": result.converged,
    }


def _summary(per_sample: dict[str, np.ndarray]) -> dict:
    """RMS network errors, the shares of wide and global retries, and convergence, of some samples."""
    stage = per_sample["stage"]
    return {
        "network_position_rms_mm": _finite(np.sqrt(np.mean(per_sample["position_mm"] ** 2))),
        "network_phi_rms_deg": _finite(np.sqrt(np.mean(per_sample["phi_deg"] ** 2))),
        "wide_retries": float(np.mean(stage == WIDE)),
        "global_retries": float(np.mean(stage == GLOBAL)),
        "wide_or_global": float(np.mean(stage >= WIDE)),
        "cascade_convergence": float(np.mean(per_sample["converged"])),
    }


def _finite(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def _column(k: int, envelope: Envelope, q: np.ndarray, below: np.ndarray, above: np.ndarray) -> dict:
    """One input's training range and how far the samples go past it, in the column's unit (m or deg)."""
    to_unit = 1.0 if k < 8 else float(np.degrees(1.0))
    return {
        "unit": "m" if k < 8 else "deg",
        "train_min": float(envelope.low[k] * to_unit),
        "train_max": float(envelope.high[k] * to_unit),
        "min": float(q[:, k].min() * to_unit),
        "max": float(q[:, k].max() * to_unit),
        "below": float(below.mean()),
        "above": float(above.mean()),
        "outside": float((below | above).mean()),
        "past_below": float(max(envelope.low[k] - q[:, k].min(), 0.0) * to_unit),
        "past_above": float(max(q[:, k].max() - envelope.high[k], 0.0) * to_unit),
    }


def _group_name(bridge: str, cables: str) -> str:
    if not bridge and not cables:
        return f"bridge and cables {UNRECORDED}"
    return f"bridge {bridge or UNRECORDED}, cables {cables or UNRECORDED}"


def verdict(report: dict) -> str:
    """The report in plain words: how many samples lie outside, which inputs went how far past their range, how many
    are far from every training sample, where, and what it did to the network and the refinement."""
    columns, joint = report["columns"], report["joint"]
    words = [_past(columns, direction) for direction in ("above", "below")]
    past = "; ".join(w for w in words if w)
    if report["outside"] > 0:
        lines = [f"{_share(report['outside'])} of the new samples lie outside the training envelope: {past}."]
    else:
        lines = ["Every new sample lies within the training range of every input."]
    lines.append(
        f"{_share(joint['beyond'])} lie farther from every training sample than {joint['quantile']:.0%} of the held-out "
        f"samples do (distance {joint['threshold']:.3g} in normalised units; median {joint['median_distance']:.3g} here, "
        f"{joint['held_out_median_distance']:.3g} held out)."
    )
    worst_name, worst = max(report["groups"].items(), key=lambda item: item[1]["outside"])
    if len(report["groups"]) > 1 and worst["outside"] > 0:
        lines.append(f"Most of them on {worst_name} ({_share(worst['outside'])} of its {worst['samples']:,} samples).")
    new, bench = report["new_logs"], report["benchmark"]
    lines.append(
        f"The network alone is off by {_mm(new['network_position_rms_mm'])} RMS on the new logs against "
        f"{_mm(bench['network_position_rms_mm'])} on the benchmark; {_share(new['wide_or_global'])} of the new samples "
        f"needed wide or global retries ({_share(bench['wide_or_global'])} on the benchmark)."
    )
    return " ".join(lines)


KINDS = (
    ("cable", "cables", {"above": "paid out {} m more than trained", "below": "ran {} m shorter than trained"}),
    ("anchor", "anchors", {"above": "climbed {} m past it", "below": "went {} m below it"}),
    ("stay cable inclination", "stay cable inclinations", {"above": "rose {} deg past it", "below": "fell {} deg below it"}),
)


def _past(columns: dict, direction: str) -> str:
    """Which inputs went past their range in `direction` and how far (the farthest of each kind)."""
    names = list(columns)
    parts = []
    for (one, many, how), members in zip(KINDS, (names[0:4], names[4:8], names[8:10])):
        beyond = [n for n in members if columns[n][direction] > 0]
        if not beyond:
            continue
        labels = [n if one.startswith("stay") else n[1:] for n in beyond]
        listed = labels[0] if len(labels) == 1 else ", ".join(labels[:-1]) + " and " + labels[-1]
        farthest = max(columns[n][f"past_{direction}"] for n in beyond)
        parts.append(f"{one if len(beyond) == 1 else many} {listed} {how[direction].format(f'{farthest:.2g}')}")
    return "; ".join(parts)


def _share(value: float) -> str:
    """A share as a percentage, with a decimal where it is small but not zero (0.4%, never a misleading 0%)."""
    return f"{value:.1%}" if 0 < value < 0.01 else f"{value:.0%}"


def _mm(value: float | None) -> str:
    return "an undefined amount (non-finite guesses)" if value is None else f"{value:.3g} mm"


def drift_markdown(report: dict, figure: str | None = None) -> list[str]:
    """The report's lines in Markdown: the verdict, the columns that went past their range, the groups."""
    lines = ["## Drift and coverage", "", report["verdict"], "", f"Training ranges: {report['ranges_from']}.", ""]
    lines += ["| input | trained | new logs | outside |", "| --- | --- | --- | --- |"]
    for name, c in report["columns"].items():
        lines.append(
            f"| {name} | {c['train_min']:.4g} .. {c['train_max']:.4g} {c['unit']} | {c['min']:.4g} .. {c['max']:.4g} "
            f"{c['unit']} | {_share(c['outside'])} |"
        )
    lines += [
        "",
        "| samples of | logs | samples | outside a range | far from training | network RMS (mm) | wide or global "
        "retries | cascade |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, g in report["groups"].items():
        lines.append(_group_row(name, len(g["logs"]), g["samples"], f"{_share(g['outside'])} | {_share(g['beyond_joint'])}", g))
    coverage = f"{_share(report['outside'])} | {_share(report['joint']['beyond'])}"
    lines.append(_group_row("all new logs", report["logs"], report["samples"], coverage, report["new_logs"]))
    lines.append(_group_row("benchmark", "", "", " | ", report["benchmark"]))
    if figure:
        lines += ["", f"![drift and coverage]({figure})"]
    return lines + [""]


def _group_row(name: str, logs: object, samples: object, coverage: str, summary: dict) -> str:
    return (
        f"| {name} | {logs} | {samples} | {coverage} | {_number(summary['network_position_rms_mm'])} | "
        f"{_share(summary['wide_or_global'])} | {summary['cascade_convergence']:.2%} |"
    )


def _number(value: float | None) -> str:
    return "undefined" if value is None else f"{value:.3g}"


def drift_figure(path: Path, report: dict) -> Path:
    """Write the figure (PNG): the share of samples outside each input's range, the distances to the nearest training
    sample against the joint threshold, and the network's error and wide or global retries per group and on the
    benchmark."""
    fig = Figure(figsize=FIGSIZE_IN, dpi=DPI, layout="constrained")
    fig.suptitle(f"model {report['model']}: {report['samples']:,} samples of {report['logs']} new logs against its training data")
    columns, distance, errors = fig.subplots(1, 3)
    names = list(report["columns"])
    columns.bar(names, [100 * report["columns"][n]["outside"] for n in names], color="tab:red")
    columns.set_ylabel("samples outside the training range (%)")
    columns.set_ylim(0, 100)
    joint = report["joint"]
    edges = np.asarray(joint["histogram"]["edges"])
    distance.stairs(joint["histogram"]["counts"], edges, fill=True, color="tab:blue")
    distance.axvline(joint["threshold"], color="black", linestyle="--", label=f"envelope ({joint['quantile']:.0%} of held out)")
    distance.set_xlabel("distance to the nearest training sample (normalised)")
    distance.set_ylabel("samples")
    distance.legend(fontsize="small")
    groups = {**report["groups"], "benchmark": report["benchmark"]}
    labels = list(groups)
    rms = [groups[n]["network_position_rms_mm"] or 0.0 for n in labels]
    bars = errors.bar(range(len(labels)), rms, color=["tab:orange"] * (len(labels) - 1) + ["tab:gray"])
    errors.set_xticks(range(len(labels)), labels, rotation=15, ha="right", fontsize="small")
    errors.set_ylabel("network-alone position error, RMS (mm)")
    for bar, name in zip(bars, labels):
        share = groups[name]["wide_or_global"]
        errors.annotate(
            f"{_share(share)} wide/global",
            (bar.get_x() + bar.get_width() / 2, bar.get_height()),
            ha="center",
            va="bottom",
            fontsize="small",
        )
    fig.savefig(path, format="png", dpi=DPI)
    return Path(path)
