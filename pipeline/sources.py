"""Samples from outside the simulator: field logs with reference poses, and the paper's
13-column text format (cm and degrees) or the CSV that `pipeline export --format csv` writes."""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cablesquad.errors import UserError
from kinematics.names import INPUTS, POSE
from kinematics.robot import Robot
from pipeline.table import file_sha256
from recorder.reader import REFERENCE
from recorder.windows import WINDOW_S, Window, WindowedLog, open_windowed

PAPER_COLUMNS = 13
NAMES = INPUTS + POSE  # l1..l4, u1..u4, alpha, beta, x, y, phi: the paper's columns, and the dataset's
PAPER_UNITS = ("cm",) * 8 + ("deg",) * 2 + ("cm", "cm", "deg")
SI_UNITS = ("m",) * 8 + ("rad",) * 2 + ("m", "m", "rad")
PER_SI_UNIT = {"cm": 100.0, "deg": 180.0 / np.pi, "m": 1.0, "rad": 1.0}
# A stated plausibility bound in SI units, far wider than any robot file's limits: cable lengths 0..100 m,
# anchor travel and platform position within 100 m, angles within one turn either way.
LENGTH, REACH, TURN = (0.0, 100.0), (-100.0, 100.0), (-2.0 * np.pi, 2.0 * np.pi)
PLAUSIBLE = np.array([LENGTH] * 4 + [REACH] * 4 + [TURN] * 2 + [REACH] * 2 + [TURN])


class SourceError(UserError):
    """An input that cannot be used, naming the file and why."""


@dataclass(frozen=True)
class Samples:
    """Configurations q (N, 6), lengths (N, 4), poses (N, 3), per-sample times (ns; 0 when
    the source has none), and the input's lineage entry; a text source also says to what digit its
    columns were printed, a log how far its interpolated measurements may be off: their noise beyond the sensors'."""

    q: np.ndarray
    lengths: np.ndarray
    poses: np.ndarray
    time_ns: np.ndarray
    lineage: dict
    printed_step: np.ndarray | None = None  # (13,) SI: the coarsest printed digit of each column of a text source
    spread: np.ndarray | None = None  # (N, 10) SI: how far a log's interpolated measurements may be off (1 sigma)


def field_samples(path: Path, robot: Robot, max_gap_s: float, strict: bool, recalibrate: bool = False) -> Samples:
    """The log's configurations synchronised onto its reference-pose times (one sample per time: the first pose logged
    at it), rows that would need interpolating across a gap dropped (lineage says `skipped` when the log has no
    reference pose). The log is read a window at a time (recorder/windows.py, the replay's reader), so only the
    samples are held, not the log's readings. A log recorded with another robot file is refused, or, with
    `recalibrate`, read back to encoder counts with its recorded calibration and converted with `robot`'s (the case
    of a robot calibrated after the run)."""
    log, damage = _opened(Path(path), strict)
    logged_hash = log.run.get("robot_config_hash")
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
        "damaged": "; ".join(damage) or False,
        "recalibrated_from": logged_hash if converted else None,
    }
    if not log.has_reference:
        return Samples(*_empty(), {**lineage, "skipped": "no reference pose in the log"})
    none = (np.empty((0, 10)), np.empty((0, 3)), np.empty(0, dtype=np.int64), np.empty((0, 10)))
    kept = [none] + [_kept(window) for window in log.windows(WINDOW_S, max_gap_s, robot.noise.timing_s)]
    q10, poses, times, spread = (np.concatenate(part) for part in zip(*kept))
    del kept  # the windows' pieces: their memory is reused by what follows instead of held beside the samples
    if converted:
        q10 = _recalibrated(q10, _recorded_calibration(log.run, path), robot.config.encoders)
    tally = log.tally
    lineage.update(
        samples=len(times),
        dropped=tally.readings[REFERENCE] - tally.repeated_reference - len(times),
        backwards=sum(count for count, _ in tally.backwards.values()),
    )
    if tally.repeated_reference:
        lineage["repeated"] = tally.repeated_reference
    return Samples(q10[:, 4:], q10[:, :4], poses, times, lineage, spread=spread)


def _opened(path: Path, strict: bool) -> tuple[WindowedLog, list[str]]:
    """A log of `recorder record` opened to be read window by window, and its damage (refused with `strict`)."""
    log, damage = open_windowed(path, SourceError)
    if damage and strict:
        raise SourceError(f"{'; '.join(damage)} (refused with --strict; `recorder recover` it first)")
    return log, damage


def _kept(window: Window) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A window's q (n, 10), reference poses, times and spread where q is valid and the pose finite."""
    keep = window.valid & np.all(np.isfinite(window.reference), axis=1)
    return window.q[keep], window.reference[keep], window.times[keep], window.spread[keep]


def found_log_samples(path: Path, robot: Robot, max_gap_s: float, strict: bool, recalibrate: bool = False) -> Samples:
    """`field_samples` of a log a batch job found in a folder: one that cannot be used is skipped, its
    lineage saying why, so that the job goes on; `strict` refuses it instead."""
    try:
        return field_samples(path, robot, max_gap_s, strict, recalibrate)
    except UserError as exc:
        if strict:
            raise
        reason = str(exc).removeprefix(f"{path}: ")
        return Samples(*_empty(), {"kind": "log", "path": str(path), "sha256": readable_sha256(path), "skipped": reason})


def readable_sha256(path: Path) -> str:
    """The file's sha256, empty when it cannot be read (a folder named like a log, no permission)."""
    try:
        return file_sha256(path)
    except OSError:
        return ""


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
    """Rows of l1..l4, u1..u4, alpha, beta, x, y, phi in cm and degrees (whitespace or commas), or, after a
    header row naming those columns, the CSV `pipeline export --format csv` writes (SI units, other columns
    ignored). A value that is not a finite number within PLAUSIBLE is refused with its line and column."""
    lines = _data_lines(path)
    header = _header(path, *lines[0])
    if header is None:
        rows, columns, units = lines, list(range(PAPER_COLUMNS)), PAPER_UNITS
        table = _paper_rows(path, rows)
        si = _paper_si(table)
    else:
        rows, columns, units = lines[1:], [header.index(name) for name in NAMES], SI_UNITS
        if not rows:
            raise SourceError(f"{path}: no rows after the header row")
        table = si = _csv_rows(path, rows, columns, len(header))
    _check_plausible(path, table, si, [n for n, _ in rows], columns, units)
    return Samples(
        si[:, 4:10],
        si[:, 0:4],
        si[:, 10:13],
        np.zeros(len(table), dtype=np.int64),
        {"kind": "paper-txt" if header is None else "csv", "path": str(path), "sha256": file_sha256(path), "samples": len(table)},
        _printed_step([text for _, text in rows], columns, units),
    )


def _printed_step(rows: list[str], columns: list[int], units) -> np.ndarray:
    """The coarsest last printed digit of each paper column over the rows (13,), in SI units: 0.001
    for a value printed as 12.345 cm is 1e-5 m."""
    exponent = np.full(PAPER_COLUMNS, -400)
    for text in rows:
        fields = next(csv.reader([text])) if "," in text else text.split()
        for k, column in enumerate(columns):
            exponent[k] = max(exponent[k], _last_digit(fields[column].strip()))
    return np.array([10.0 ** float(e) / PER_SI_UNIT[unit] for e, unit in zip(exponent, units)])


def _last_digit(field: str) -> int:
    """The decimal exponent of a number's last printed digit: -3 for 12.345, 2 for 1.2e3."""
    mantissa, _, power = field.lower().partition("e")
    decimals = len(mantissa.partition(".")[2])
    return (int(power) if power else 0) - decimals


def within_robot(samples: Samples, robot: Robot) -> Samples:
    """`samples` of a paper text or CSV file, refused at the first row whose anchor travels, angles or cable lengths
    this robot cannot have (a file in mm read as cm lands there)."""
    outside = ~(robot.valid_configurations(samples.q) & robot.valid_lengths(samples.lengths))
    if outside.any():
        row = int(np.flatnonzero(outside)[0])
        values = ", ".join(f"{v:g}" for v in (*samples.lengths[row], *samples.q[row, :4]))
        raise SourceError(
            f"{samples.lineage['path']}: data row {row + 1}: lengths and travels {values} m are outside what robot "
            f"{robot.config.name} can have ({int(outside.sum())} of {len(outside)} rows): is the file in other units?"
        )
    return samples


def _data_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, text before any `#` comment) of every line that holds data; refuses an empty file."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise SourceError(f"{path}: cannot read it as text ({exc})") from None
    lines = [(n, data) for n, line in enumerate(text.splitlines(), 1) if (data := line.split("#", 1)[0]).strip()]
    if not lines:
        raise SourceError(f"{path}: empty: no rows of the {PAPER_COLUMNS} paper columns ({', '.join(NAMES)})")
    return lines


def _header(path: Path, number: int, text: str) -> list[str] | None:
    """The column names of a header row, None when the first line holds data; a header without every paper
    column is refused."""
    names = [name.strip() for name in next(csv.reader([text]))] if "," in text else text.split()
    if not set(names) & set(NAMES):
        return None
    missing = [name for name in NAMES if name not in names]
    if missing:
        raise SourceError(f"{path}: line {number}: the header row lacks the columns {', '.join(missing)}")
    return names


def _paper_rows(path: Path, rows: list[tuple[int, str]]) -> np.ndarray:
    """The 13 numbers of every row, read by numpy; the first bad row is refused by line (and column)."""
    try:
        table = np.loadtxt([text for _, text in rows], delimiter="," if "," in rows[0][1] else None, ndmin=2)
        if table.shape[1] == PAPER_COLUMNS:
            return table
    except ValueError:
        pass
    fields = [text.split("#", 1)[0] for _, text in rows]
    _refuse_first_bad(path, [n for n, _ in rows], [f.split(",") if "," in f else f.split() for f in fields], PAPER_COLUMNS)
    raise SourceError(f"{path}: not a {PAPER_COLUMNS}-column paper text file")


def _csv_rows(path: Path, rows: list[tuple[int, str]], columns: list[int], width: int) -> np.ndarray:
    """The numbers of `columns` in every CSV row; a row of another width or a field that is not a number is refused."""
    fields = list(csv.reader(text for _, text in rows))
    numbers = [n for n, _ in rows]
    if any(len(f) != width for f in fields):
        _refuse_first_bad(path, numbers, fields, width, columns)
    try:
        return np.array([[f[c] for c in columns] for f in fields], dtype=float).reshape(-1, len(columns))
    except ValueError:
        _refuse_first_bad(path, numbers, fields, width, columns)
        raise SourceError(f"{path}: not a CSV of the dataset's columns") from None


def _refuse_first_bad(
    path: Path, numbers: list[int], fields: list[list[str]], width: int, columns: list[int] | None = None
) -> None:
    """Raise for the first row of another width than `width` or with a field of `columns` that is not a number."""
    for number, row in zip(numbers, fields):
        if len(row) != width:
            raise SourceError(f"{path}: line {number}: expected {width} columns, got {len(row)}")
        for column in range(width) if columns is None else columns:
            try:
                float(row[column])
            except ValueError:
                raise SourceError(
                    f"{path}: line {number}, column {column + 1}: {row[column].strip()!r} is not a number"
                ) from None


def _paper_si(table: np.ndarray) -> np.ndarray:
    """Paper columns (cm, degrees) in SI units, column for column."""
    return np.column_stack([table[:, 0:8] / 100.0, np.radians(table[:, 8:10]), table[:, 10:12] / 100.0, np.radians(table[:, 12])])


def _check_plausible(path: Path, table: np.ndarray, si: np.ndarray, lines: list[int], columns: list[int], units) -> None:
    """Refuse the first value (in file order) that is not finite or lies outside PLAUSIBLE, naming its line and column."""
    finite = np.isfinite(table)
    bad = ~finite | (si < PLAUSIBLE[:, 0]) | (si > PLAUSIBLE[:, 1])
    if not bad.any():
        return
    row, k = divmod(int(np.flatnonzero(bad)[0]), PAPER_COLUMNS)
    where = f"{path}: line {lines[row]}, column {columns[k] + 1} ({NAMES[k]})"
    if not finite[row, k]:
        raise SourceError(f"{where}: {table[row, k]} is not a finite number")
    low, high = PLAUSIBLE[k] * PER_SI_UNIT[units[k]]
    raise SourceError(f"{where}: {table[row, k]:g} {units[k]} is outside the plausible range {low:g} to {high:g} {units[k]}")


def to_paper_text(q: np.ndarray, lengths: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """The 13 paper columns in cm and degrees."""
    return np.column_stack(
        [lengths * 100.0, q[:, :4] * 100.0, np.degrees(q[:, 4:6]), poses[:, :2] * 100.0, np.degrees(poses[:, 2])]
    )


def _empty() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return np.empty((0, 6)), np.empty((0, 4)), np.empty((0, 3)), np.empty(0, dtype=np.int64)
