"""PNG figure of a replay: error distributions per axis as in figure 9 of the paper, or, for a log
without reference, residual and verdict over time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from kinematics.accuracy import AXES, UNITS
from kinematics.fk import Verdict
from replay.results import Digest, ReplayResult

FIGSIZE_IN = (12.0, 4.0)
DPI = 100
COLOURS = {"network": "black", "cascade": "red"}
PER_SI_UNIT = {"mm": 1e3, "deg": float(np.degrees(1.0))}
BINS = 30


def error_figure(path: Path, result: ReplayResult | Digest) -> Path:
    """Write the figure for `result` to `path` (PNG, FIGSIZE_IN at DPI); returns `path`."""
    path = Path(path)
    fig = Figure(figsize=FIGSIZE_IN, dpi=DPI, layout="constrained")
    if result.reference is None:
        _residual_and_verdict(fig, result)
    else:
        _error_histograms(fig, result)
    fig.savefig(path, format="png", dpi=DPI)
    return path


def _error_histograms(fig: Figure, result: ReplayResult | Digest) -> None:
    """One histogram per axis, network black and cascade red, over the samples each estimate has."""
    reference = np.asarray(result.reference, dtype=float)
    errors = {}
    for name, poses in (("network", result.network), ("cascade", result.cascade)):
        error = np.asarray(poses, dtype=float) - reference
        errors[name] = error[np.all(np.isfinite(error), axis=1)]
    fig.suptitle(f"{result.name}: estimation error against the reference pose")
    for column, (ax, axis) in enumerate(zip(fig.subplots(1, 3), AXES)):
        values = {name: e[:, column] * PER_SI_UNIT[UNITS[axis]] for name, e in errors.items()}
        bins = _bins(np.concatenate(list(values.values())))
        for name, v in values.items():
            stats = f"{np.mean(v):.3g} ± {np.std(v):.3g}" if len(v) else "no samples"
            ax.hist(v, bins=bins, histtype="step", linewidth=1.5, color=COLOURS[name], label=f"{name}: {stats} (n={len(v)})")
        ax.set_xlabel(f"{axis} error ({UNITS[axis]})")
        ax.set_ylabel("samples")
        ax.legend(fontsize="small")


def _bins(values: np.ndarray) -> np.ndarray:
    """BINS equal bins over the values, widened to one unit where they (nearly) coincide."""
    lo, hi = (float(values.min()), float(values.max())) if len(values) else (0.0, 0.0)
    if hi - lo < 1e-9 * max(1.0, abs(lo)):
        lo, hi = lo - 0.5, hi + 0.5
    return np.linspace(lo, hi, BINS + 1)


def _residual_and_verdict(fig: Figure, result: ReplayResult | Digest) -> None:
    """Residual (log scale where positive) and verdict code against time since the first sample."""
    fig.suptitle(f"{result.name}: no reference pose in this log, residual and verdict over time")
    seconds = np.asarray(result.seconds, dtype=float)
    residual = np.asarray(result.residual, dtype=float)
    top, bottom = fig.subplots(2, 1, sharex=True)
    top.plot(seconds, residual, color=COLOURS["cascade"], linewidth=1)
    if np.any(residual[np.isfinite(residual)] > 0):
        top.set_yscale("log")
    top.set_ylabel("residual (m)")
    bottom.step(seconds, np.asarray(result.verdict, dtype=float), where="post", color=COLOURS["cascade"])
    bottom.set_yticks([v.value for v in Verdict], [v.name.lower() for v in Verdict])
    bottom.set_ylabel("verdict")
    bottom.set_xlabel("time (s)")
