"""Samples from outside the simulator: field logs with reference poses, and the paper's
13-column text format (cm and degrees)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cablesquad.errors import UserError
from kinematics.robot import Robot
from pipeline.table import file_sha256
from recorder.reader import read_log_noting_damage, synchronise

PAPER_COLUMNS = 13


class SourceError(UserError):
    """An input that cannot be used, naming the file and why."""


@dataclass(frozen=True)
class Samples:
    """Configurations q (N, 6), lengths (N, 4), poses (N, 3), per-sample times (ns; 0 when
    the source has none), and the input's lineage entry."""

    q: np.ndarray
    lengths: np.ndarray
    poses: np.ndarray
    time_ns: np.ndarray
    lineage: dict


def field_samples(path: Path, robot: Robot, max_gap_s: float, strict: bool, recalibrate: bool = False) -> Samples:
    """The log's configurations synchronised onto its reference-pose times, rows that would
    need interpolating across a gap dropped (lineage says `skipped` when the log has no
    reference pose). A log recorded with another robot file is refused, or, with
    `recalibrate`, read back to encoder counts with its recorded calibration and converted
    with `robot`'s (the case of a robot calibrated after the run)."""
    try:
        streams, damage = read_log_noting_damage(path)
    except (OSError, ValueError) as exc:
        raise SourceError(f"{path}: cannot read the log ({exc})") from None
    damaged = bool(damage)
    if damaged and strict:
        raise SourceError(f"{path}: log not closed properly (refused with --strict; `recorder recover` it first)")
    logged_hash = streams.run.get("robot_config_hash")
    converted = logged_hash != robot.content_hash
    if converted and not recalibrate:
        raise SourceError(
            f"{path}: recorded with robot config {str(logged_hash)[:12]}..., the recipe's robot is "
            f"{robot.content_hash[:12]}... (--recalibrate converts the log with the recipe's calibration)"
        )
    lineage = {
        "kind": "log",
        "path": str(path),
        "sha256": file_sha256(path),
        "damaged": damaged,
        "recalibrated_from": logged_hash if converted else None,
        "backwards": sum(count for count, _ in streams.backwards.values()),
    }
    if not streams.has_reference:
        return Samples(*_empty(), {**lineage, "skipped": "no reference pose in the log"})
    q10, valid = synchronise(streams, streams.reference_times, max_gap_s)
    finite = valid & np.all(np.isfinite(streams.reference_poses), axis=1)
    q10, poses, times = q10[finite], streams.reference_poses[finite], streams.reference_times[finite]
    if converted:
        q10 = _recalibrated(q10, _recorded_calibration(streams.run, path), robot.config.encoders)
    lineage.update(samples=int(finite.sum()), dropped=int((~finite).sum()))
    return Samples(q10[:, 4:], q10[:, :4], poses, times, lineage)


def _recorded_calibration(run: dict, path: Path) -> dict:
    try:
        return json.loads(run["calibration"])
    except (KeyError, json.JSONDecodeError):
        raise SourceError(f"{path}: the log does not record its calibration; it cannot be recalibrated") from None


def _recalibrated(q10: np.ndarray, recorded: dict, encoders) -> np.ndarray:
    """Columns l1..l4, u1..u4, alpha, beta converted from the recorded calibration to `encoders`."""
    out = q10.copy()
    for column, kind in ((slice(0, 4), "winch"), (slice(4, 8), "wheel")):
        old, new = recorded[kind], getattr(encoders, kind)
        ticks = q10[:, column] * np.array(old["ticks_per_m"]) + np.array(old["offset_ticks"])
        out[:, column] = (ticks - np.array(new.offset_ticks)) / np.array(new.ticks_per_m)
    shift = np.array(recorded["inclinometer_offset_deg"]) - np.array(encoders.inclinometer_offset_deg)
    out[:, 8:10] = q10[:, 8:10] + np.radians(shift)
    return out


def paper_text_samples(path: Path) -> Samples:
    """Rows of l1..l4, u1..u4, alpha, beta, x, y, phi in cm and degrees (whitespace or commas)."""
    try:
        table = np.loadtxt(path, delimiter=None if "," not in path.read_text()[:1000] else ",", ndmin=2)
    except (OSError, ValueError) as exc:
        raise SourceError(f"{path}: not a 13-column paper text file ({exc})") from None
    if table.shape[1] != PAPER_COLUMNS:
        raise SourceError(
            f"{path}: expected {PAPER_COLUMNS} columns (l1..l4, u1..u4, alpha, beta, x, y, phi), got {table.shape[1]}"
        )
    bad = ~np.all(np.isfinite(table), axis=1)
    if bad.any():
        raise SourceError(f"{path}: row {int(np.flatnonzero(bad)[0]) + 1} holds a non-finite value")
    lengths, u = table[:, 0:4] / 100.0, table[:, 4:8] / 100.0
    q = np.column_stack([u, np.radians(table[:, 8:10])])
    poses = np.column_stack([table[:, 10:12] / 100.0, np.radians(table[:, 12])])
    return Samples(
        q,
        lengths,
        poses,
        np.zeros(len(table), dtype=np.int64),
        {"kind": "paper-txt", "path": str(path), "sha256": file_sha256(path), "samples": len(table)},
    )


def to_paper_text(q: np.ndarray, lengths: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """The 13 paper columns in cm and degrees."""
    return np.column_stack(
        [lengths * 100.0, q[:, :4] * 100.0, np.degrees(q[:, 4:6]), poses[:, :2] * 100.0, np.degrees(poses[:, 2])]
    )


def _empty():
    return np.empty((0, 6)), np.empty((0, 4)), np.empty((0, 3)), np.empty(0, dtype=np.int64)
