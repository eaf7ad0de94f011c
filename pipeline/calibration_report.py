"""What `pipeline calibrate` prints and writes about a fit: the parameter table, the acceptance
test, what the data could not determine and why, and the provenance comments of the robot file."""

from __future__ import annotations

import datetime
import math

import numpy as np
from rich.table import Table

from pipeline.calibrate import GROUP_OF, NAMES, UNITS, Calibration

WORST_SHOWN = 5


def display(value: float, group: str) -> tuple[float, str]:
    """A parameter in the unit a person reads: degrees for inclinometers, m otherwise."""
    return (math.degrees(value), "deg") if UNITS[group] == "rad" else (value, UNITS[group])


def parameter_table(result: Calibration, title: str) -> Table:
    """Drawing, fit, posterior and prior standard deviation, and what the data did, per parameter."""
    table = Table("parameter", "drawing", "fitted", "std", "prior std", "unit", "data", title=title)
    moved, at_prior, poor = set(result.moved), set(result.at_prior), set(result.poorly_determined)
    for k, name in enumerate(NAMES):
        group = GROUP_OF[k]
        (drawing, unit), (fitted, _), (std, _), (prior, _) = (
            display(v, group) for v in (result.drawing[k], result.parameters[k], result.std[k], result.prior_std[k])
        )
        if not result.free[k]:
            status = "held at the drawing"
        elif name in at_prior:
            status = "[yellow]stayed at its prior[/yellow]"
        elif name in poor:
            status = "[yellow]poorly determined[/yellow]"
        else:
            status = "moved" if name in moved else "determined, agrees with the drawing"
        table.add_row(name, f"{drawing:+.6f}", f"{fitted:+.6f}", f"{std:.2e}", f"{prior:.2e}", unit or "-", status)
    return table


def verdict_lines(result: Calibration) -> list[str]:
    """The acceptance test in words, and the worst samples when it fails."""
    lines = [
        f"noise-weighted residual T = {result.statistic:,.1f} for {result.dof:,} degrees of freedom "
        f"(accepted up to {result.threshold:,.1f}): " + ("accepted" if result.accepted else "REFUSED")
    ]
    if not result.accepted:
        worst = np.argsort(result.weighted_after)[::-1][:WORST_SHOWN]
        shown = ", ".join(f"{k + 1} ({result.residual_after[k]:.2e} m)" for k in worst)
        lines.append(
            f"no geometry within the priors explains these samples at their noise; RMS residual "
            f"{np.sqrt(np.mean(result.residual_after**2)):.2e} m; worst samples (1-based, RMS): {shown}"
        )
    return lines


def undetermined_lines(result: Calibration) -> list[str]:
    """For each freed parameter the data left undetermined, what it could not be told from, and the remedy."""
    lines = []
    for name in result.poorly_determined:
        partners = result.partners(name)
        why = f" (correlated with {', '.join(partners)})" if partners else ""
        lines.append(f"{name}: not determined by these samples{why}")
    if lines:
        lines.append("runs at other configurations (anchor travels, stay angles) and wider poses would determine them")
    return lines


def provenance(result: Calibration, inputs: list[dict]) -> list[str]:
    """Comments for the written robot file: where it came from and whether it was accepted."""
    rms = float(np.sqrt(np.mean(result.residual_after**2)))
    lines = [
        f"calibrated by pipeline calibrate on {datetime.datetime.now(datetime.UTC).isoformat(timespec='seconds')}",
        f"{'accepted' if result.accepted else 'NOT ACCEPTED (written with --force)'}: T = {result.statistic:.1f}, "
        f"threshold {result.threshold:.1f} for {result.dof} degrees of freedom; RMS residual {rms:.3e} m",
    ]
    lines += [f"input {i['path']} sha256 {i.get('sha256', '')} samples {i.get('samples', '')}" for i in inputs]
    return lines


def as_json(result: Calibration) -> dict:
    """The report as a JSON document (standard deviations of held parameters are 0)."""
    return {
        "accepted": result.accepted,
        "statistic": result.statistic,
        "dof": result.dof,
        "threshold": result.threshold,
        "parameters": {
            name: {
                "group": GROUP_OF[k],
                "unit": UNITS[GROUP_OF[k]],
                "drawing": float(result.drawing[k]),
                "after": float(result.parameters[k]),
                "std": float(result.std[k]),
                "prior_std": float(result.prior_std[k]),
                "free": bool(result.free[k]),
            }
            for k, name in enumerate(NAMES)
        },
        "moved": result.moved,
        "at_prior": result.at_prior,
        "poorly_determined": result.poorly_determined,
    }
