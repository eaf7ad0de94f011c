"""Accuracy of pose estimates against reference poses, as the paper reports it.

SMAE = MAE / std of the targets, SMSE = MSE / variance of the targets, R^2 = 1 - SSE / SST,
each per output and averaged over (x, y, phi) (design brief, section 3); per-axis error
statistics in mm and degrees, the units a crew reads; and the one evaluation report (network alone and
cascade) that `training evaluate`, `replay evaluate`, the model card and the paper experiment give.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from kinematics.names import POSE as AXES

if TYPE_CHECKING:
    from kinematics.cascade import CascadeEstimator, CascadeResult

UNITS = {"x": "mm", "y": "mm", "phi": "deg"}
STD_AXES = ("x_mm", "y_mm", "phi_deg")
CASCADE_KEYS = ("cascade_convergence", "cascade_verdicts", "cascade_axes", "cascade_std", "cascade_suspect_cables")
REPORT_COLUMNS = (
    "set",
    "estimator",
    "samples",
    "converged",
    "SMAE",
    "SMSE",
    "R^2",
    *(f"{a} mean / std / max ({UNITS[a]})" for a in AXES),
    "std median / worst (x, y mm; phi deg)",
    "verdicts",
    "suspect cables",
)
CONSTANT_STD = 1e-6  # m or rad: a target this steady has no variance to standardise by
_SCALE = np.array([1000.0, 1000.0, 180.0 / np.pi])


def regression_metrics(predicted: np.ndarray, truth: np.ndarray) -> dict[str, float | None]:
    """SMAE, SMSE and R^2 averaged over the three outputs; None (undefined, never hidden) when a
    prediction is NaN or a target does not vary (std below CONSTANT_STD: nothing to standardise
    by, e.g. a field run at constant phi)."""
    predicted, truth = _checked(predicted, truth)
    error = predicted - truth
    variance = truth.var(axis=0)
    variance = np.where(variance > CONSTANT_STD**2, variance, np.nan)
    smae = np.abs(error).mean(axis=0) / np.sqrt(variance)
    smse = (error**2).mean(axis=0) / variance
    return {"smae": _finite(np.mean(smae)), "smse": _finite(np.mean(smse)), "r2": _finite(np.mean(1.0 - smse))}


def _finite(value: float) -> float | None:
    """JSON has no NaN: an undefined metric is None."""
    return float(value) if np.isfinite(value) else None


def axis_errors(predicted: np.ndarray, truth: np.ndarray) -> dict[str, dict[str, str | float | None]]:
    """Per axis: error (prediction - truth) mean, std and max |error|, in mm or degrees; None where a
    prediction is not finite (a diverged network: counted by `nonfinite_predictions`)."""
    predicted, truth = _checked(predicted, truth)
    error = (predicted - truth) * _SCALE
    out: dict[str, dict[str, str | float | None]] = {}
    for k, axis in enumerate(AXES):
        e = error[:, k]
        out[axis] = {
            "unit": UNITS[axis],
            "error_mean": _finite(e.mean()),
            "error_std": _finite(e.std()),
            "error_max": _finite(np.abs(e).max()),
        }
    return out


def _checked(predicted: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    predicted = np.asarray(predicted, dtype=float).reshape(-1, 3)
    truth = np.asarray(truth, dtype=float).reshape(-1, 3)
    if predicted.shape != truth.shape:
        raise ValueError(f"predicted {predicted.shape} and truth {truth.shape} differ in shape")
    if not len(truth):
        raise ValueError("no samples to measure")
    return predicted, truth


def evaluation_report(truth: np.ndarray, guesses: np.ndarray, cascade: CascadeResult | None = None) -> dict:
    """The one evaluation report (docs/kinematics.md, "Evaluation report"): the network alone on every sample and, given
    the cascade's batch result, its convergence, verdicts, errors and standard deviations where it converged."""
    guesses, truth = _checked(guesses, truth)
    report = {
        "samples": len(truth),
        "nonfinite_predictions": int(np.sum(~np.all(np.isfinite(guesses), axis=1))),
        **regression_metrics(guesses, truth),
        "axes": axis_errors(guesses, truth),
        **dict.fromkeys(CASCADE_KEYS),
    }
    return report if cascade is None else report | _cascade_report(cascade, truth)


def _cascade_report(cascade: CascadeResult, truth: np.ndarray) -> dict:
    converged = cascade.converged
    if len(converged) != len(truth):
        raise ValueError(f"the cascade estimated {len(converged)} samples, the truth has {len(truth)}")
    return {
        "cascade_convergence": float(converged.mean()),
        "cascade_verdicts": cascade.counts(),
        "cascade_axes": axis_errors(cascade.poses[converged], truth[converged]) if converged.any() else None,
        "cascade_std": std_summary(cascade.covariance[converged]),
        "cascade_suspect_cables": {str(c): int(np.sum(cascade.suspect_cable == c)) for c in range(1, 5)},
    }


def std_summary(covariance: np.ndarray) -> dict[str, dict[str, float]] | None:
    """Median and worst standard deviation per axis of converged poses' covariances (M, 3, 3), in mm, mm and deg;
    None for none."""
    if not len(covariance):
        return None
    std = np.sqrt(np.diagonal(covariance, axis1=1, axis2=2)) * _SCALE
    return {axis: {"median": float(np.median(std[:, k])), "worst": float(np.max(std[:, k]))} for k, axis in enumerate(STD_AXES)}


def evaluate_estimator(estimator: CascadeEstimator, q: np.ndarray, truth: np.ndarray, *, cascade: bool = True) -> dict:
    """`evaluation_report` of an estimator on samples q (N, 10) with known poses, the cascade solving them as one batch;
    without `cascade` the network alone (the cheap measure for a large training split)."""
    if not cascade:
        return evaluation_report(truth, estimator.network.predict(q))
    result = estimator.estimate(q)
    return evaluation_report(truth, result.guesses, result)


def report_rows(name: str, report: dict) -> list[tuple[str, ...]]:
    """A report as plain-text rows under REPORT_COLUMNS, one for the network and one for the cascade where it was
    measured: what `training` and `replay` print in a table and the paper experiment writes in Markdown."""
    samples, nonfinite = f"{report['samples']:,}", report["nonfinite_predictions"]
    outcome = f"non-finite: {nonfinite}" if nonfinite else "-"
    rows = [(name, "network", samples, "-", *_scores(report), *_axes_cells(report["axes"]), "-", outcome, "-")]
    convergence = report.get("cascade_convergence")
    if convergence is not None:
        cells = (*_axes_cells(report.get("cascade_axes")), _std_cell(report.get("cascade_std")))
        verdicts = _counts_cell(report.get("cascade_verdicts"), "{}")
        suspects = _counts_cell(report.get("cascade_suspect_cables"), "cable {}")
        rows.append((name, "cascade", samples, f"{convergence:.2%}", "-", "-", "-", *cells, verdicts, suspects))
    return rows


def _number(value: float | None, spec: str) -> str:
    return "undefined" if value is None else format(value, spec)


def _scores(report: dict) -> tuple[str, str, str]:
    return _number(report["smae"], ".4f"), _number(report["smse"], ".5f"), _number(report["r2"], ".6f")


def _axes_cells(axes: dict | None) -> tuple[str, ...]:
    """Per axis "mean / std / max" of the errors; "-" for each when nothing was measured."""
    if axes is None:
        return ("-",) * len(AXES)
    specs = (("error_mean", "+.3g"), ("error_std", ".3g"), ("error_max", ".3g"))
    return tuple(" / ".join(_number(axes[a][k], spec) for k, spec in specs) for a in AXES)


def _std_cell(std: dict | None) -> str:
    return "-" if std is None else ", ".join(f"{std[a]['median']:.3g} / {std[a]['worst']:.3g}" for a in STD_AXES)


def _counts_cell(counts: dict[str, int] | None, label: str) -> str:
    """The non-zero counts, "name n, ..."; "none" when all are zero, "-" when not in the report (a card from before)."""
    if counts is None:
        return "-"
    return ", ".join(f"{label.format(k)}: {n}" for k, n in counts.items() if n) or "none"
