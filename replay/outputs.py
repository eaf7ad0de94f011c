"""What a replay leaves behind besides the Rerun recording: the estimated poses and the scene as MCAP (to
overlay in Foxglove), a Parquet row per sample, and the summary a crew reads first. The MCAP and the
Parquet files are written a window of the log at a time (`EstimatesWriter`, `SamplesWriter`), the
summary from the whole log's `Digest`."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cablesquad.jsonfile import to_json
from kinematics.accuracy import AXES, axis_errors, std_summary
from kinematics.fk import Verdict
from kinematics.names import INPUTS
from kinematics.robot import Robot
from recorder.cdr import encode_columns, layout
from recorder.log_format import (
    ESTIMATE_TOPIC_SCHEMAS,
    POSE_FRAME,
    TOPIC_ESTIMATED,
    TOPIC_NETWORK,
    TOPIC_REFERENCE,
    TOPIC_SCENE,
    pose_floats,
    pose_message,
)
from recorder.mcap_log import LogWriter
from replay.foxglove_scene import encoded, scene
from replay.results import Digest, ReplayResult, digest

STAGES = ("first", "near", "wide", "global")  # kinematics.policy FIRST .. GLOBAL
STAGE_NAMES = np.array(STAGES, dtype=object)  # by stage code, so a window's are looked up at once
VERDICT_NAMES = np.array([v.name.lower() for v in sorted(Verdict)], dtype=object)  # by verdict code (0..5)
POSE_SCHEMA = "geometry_msgs/msg/PoseStamped"
ROW_GROUP = 65_536  # samples per Parquet row group (about an hour at the tracker's 20 Hz)
COVARIANCE_ENTRIES = tuple((a, b) for a, b in itertools.combinations_with_replacement(enumerate(("x", "y", "phi")), 2))


def summary(replayed: ReplayResult | Digest) -> dict:
    """Convergence, verdict counts, suspect cables, latency, and with a reference the per-axis
    errors of the network alone and of the cascade (over the samples it converged on)."""
    result = digest(replayed)
    converged = result.verdict == Verdict.CONVERGED
    out: dict = {
        "name": result.name,
        "solve": result.solve,
        "samples": len(result),
        "has_reference": result.reference is not None,
        "cascade_convergence": float(converged.mean()) if len(result) else 0.0,
        "verdicts": {v.name.lower(): int(np.sum(result.verdict == v)) for v in Verdict},
        "warm_starts": int(np.sum(result.start == 1)),
        "stages": {name: int(np.sum(result.stage == k)) for k, name in enumerate(STAGES)},
        "suspect_cables": {str(cable): int(np.sum(_suspects(result) == cable)) for cable in range(1, 5)},
        "std": std_summary(_diagonal(result.variance[converged])),
        "latency_us": {
            "p50": _percentile(result.solve_seconds, 50),
            "p99": _percentile(result.solve_seconds, 99),
            "max": _percentile(result.solve_seconds, 100),
        },
    }
    if result.reference is not None:
        truth = np.all(np.isfinite(result.reference), axis=1)
        usable = truth & np.all(np.isfinite(result.network), axis=1)
        refined = truth & converged
        out["network"] = axis_errors(result.network[usable], result.reference[usable]) if usable.any() else None
        out["cascade"] = axis_errors(result.cascade[refined], result.reference[refined]) if refined.any() else None
        if result.baseline is not None:
            ok = np.asarray(result.baseline_verdict) == Verdict.CONVERGED
            out["baseline_convergence"] = float(ok.mean())
            ok &= truth
            out["baseline"] = axis_errors(result.baseline[ok], result.reference[ok]) if ok.any() else None
    return out


def _diagonal(variance: np.ndarray) -> np.ndarray:
    """Covariances (M, 3, 3) with `variance` (M, 3) on their diagonals."""
    out = np.zeros((len(variance), 3, 3))
    out[:, [0, 1, 2], [0, 1, 2]] = variance
    return out


def _suspects(result: ReplayResult | Digest) -> np.ndarray:
    """Per sample the suspect cable, 1-4, or 0 (none named, or not judged)."""
    return np.zeros(len(result), dtype=np.int8) if result.suspect_cable is None else result.suspect_cable


def _percentile(seconds: np.ndarray, q: float) -> float | None:
    return float(np.percentile(seconds, q) * 1e6) if len(seconds) else None


def write_summary(path: Path, report: dict) -> Path:
    path.write_text(to_json(report))
    return path


def write_parquet(path: Path, result: ReplayResult) -> Path:
    """`result` as samples.parquet (`SamplesWriter`); returns `path`."""
    with SamplesWriter(path) as samples:
        samples.write(result)
    return path


class SamplesWriter:
    """samples.parquet, one row per sample: time, q, network and cascade poses, verdict, residual,
    iterations, solve time, start used, the acceptance test's T, the policy stage, the suspect cable
    (1-4, null where none was named), the pose covariance (`cov_xx` ... `cov_phiphi`, SI units; NaN
    unless converged), and reference and baseline where present. Written a window of replay at a
    time (`write`), a row group per window (or per ROW_GROUP samples), so the table is never held whole."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.writer: pq.ParquetWriter | None = None

    def __enter__(self) -> SamplesWriter:
        return self

    def __exit__(self, *error: object) -> None:
        if self.writer is not None:
            self.writer.close()

    def write(self, result: ReplayResult) -> None:
        """One window's samples, after those of the windows before."""
        for first in range(0, max(len(result), 1), ROW_GROUP):
            table = pa.table(_sample_columns(result, slice(first, first + ROW_GROUP)))
            self.writer = self.writer or pq.ParquetWriter(self.path, table.schema, compression="zstd")
            self.writer.write_table(table)


def _sample_columns(result: ReplayResult, rows: slice) -> dict[str, np.ndarray | pa.Array]:
    """The Parquet columns of the samples `rows`."""
    columns: dict[str, np.ndarray | pa.Array] = {"time_ns": result.time_ns[rows]}
    columns |= {name: result.q[rows, k] for k, name in enumerate(INPUTS)}
    estimates = {"network": result.network, "cascade": result.cascade, "reference": result.reference, "baseline": result.baseline}
    for label, poses in estimates.items():
        if poses is not None:
            columns |= {f"{label}_{axis}": poses[rows, k] for k, axis in enumerate(AXES)}
    suspects = _suspects(result)[rows]
    columns |= {
        "verdict": pa.array(VERDICT_NAMES[np.asarray(result.verdict[rows], dtype=np.int64)], type=pa.string()),
        "residual_m": result.residual[rows],
        "iterations": result.iterations[rows],
        "solve_us": result.solve_seconds[rows] * 1e6,
        "start": pa.array(np.where(result.start[rows] == 1, "warm", "network").astype(object), type=pa.string()),
        "statistic": result.statistic[rows],
        "stage": pa.array(STAGE_NAMES[np.asarray(result.stage[rows], dtype=np.int64)], type=pa.string()),
        "suspect_cable": pa.array(suspects, type=pa.int8(), mask=suspects == 0),
    }
    columns |= {f"cov_{a}{b}": result.covariance[rows, i, j] for (i, a), (j, b) in COVARIANCE_ENTRIES}
    return columns


def write_mcap(path: Path, robot: Robot, result: ReplayResult, robot_yaml: bytes, run: dict[str, str]) -> Path:
    """`result` as estimates.mcap (`EstimatesWriter`); returns `path`."""
    with EstimatesWriter(path, robot, robot_yaml, run) as estimates:
        estimates.write(result)
    return path


class EstimatesWriter:
    """estimates.mcap: the poses as PoseStamped, all in the one frame POSE_FRAME so Foxglove overlays them: the
    cascade's on /squad/estimated_pose only where it converged, the network's guess on /squad/network_pose, and the
    reference copied over; /tf_static first, and per sample the scene on /squad/scene (replay/foxglove_scene.py). Each
    window's messages (`write`) are encoded as columns (recorder/cdr.py `encode_columns`) and written at once, in
    sample order (`LogWriter.write_batch`); the end-of-run metadata counts the samples and the converged ones."""

    def __init__(self, path: Path, robot: Robot, robot_yaml: bytes, run: dict[str, str]) -> None:
        self.path, self.robot, self.robot_yaml, self.run = path, robot, robot_yaml, run
        self.writer: LogWriter | None = None
        self.samples = self.converged = 0

    def __enter__(self) -> EstimatesWriter:
        return self

    def __exit__(self, *error: object) -> None:
        self._opened(0).close({"samples": str(self.samples), "converged": str(self.converged)})

    def write(self, result: ReplayResult) -> None:
        """One window's samples, in time order."""
        writer = self._opened(int(result.time_ns[0]) if len(result) else 0)
        converged = result.verdict == Verdict.CONVERGED
        poses = {TOPIC_NETWORK: result.network, TOPIC_ESTIMATED: np.where(converged[:, None], result.cascade, np.nan)}
        if result.reference is not None:
            poses[TOPIC_REFERENCE] = result.reference
        streams: list[tuple[int, Sequence[bytes | None]]] = [
            (writer.channels[topic][0], _pose_columns(result.time_ns, values)) for topic, values in poses.items()
        ]
        streams.append((writer.channels[TOPIC_SCENE][0], encoded(scene(self.robot, result))))
        messages = np.empty((len(result), len(streams)), dtype=object)  # a row per sample, a column per stream
        for column, (_, data) in enumerate(streams):
            messages[:, column] = data
        kept = np.not_equal(messages, None)
        shape = messages.shape
        channels = np.broadcast_to(np.array([channel for channel, _ in streams]), shape)[kept]
        writer.write_batch(channels, np.broadcast_to(result.time_ns[:, None], shape)[kept], messages[kept].tolist())
        self.samples += len(result)
        self.converged += int(converged.sum())

    def _opened(self, start_ns: int) -> LogWriter:
        """The log writer, opened at the first window (its start time the first sample's)."""
        if self.writer is None:
            self.writer = LogWriter(self.path, self.robot_yaml, self.run, start_ns, topics=ESTIMATE_TOPIC_SCHEMAS)
        return self.writer


def _pose_columns(times_ns: np.ndarray, poses: np.ndarray) -> list[bytes | None]:
    """Per sample its pose as PoseStamped in POSE_FRAME, or None where the pose is not finite (none is written)."""
    out: list[bytes | None] = [None] * len(times_ns)
    known = np.flatnonzero(np.all(np.isfinite(poses), axis=1))
    shape = layout(POSE_SCHEMA, pose_message(0, POSE_FRAME, 0.0, 0.0, 0.0))
    for k, data in zip(known.tolist(), encode_columns(shape, times_ns[known, None], pose_floats(poses[known]))):
        out[k] = data
    return out
