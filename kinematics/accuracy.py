"""Accuracy of pose estimates against reference poses, as the paper reports it.

SMAE = MAE / std of the targets, SMSE = MSE / variance of the targets, R^2 = 1 - SSE / SST,
each per output and averaged over (x, y, phi) (design brief, section 3); per-axis error
statistics in mm and degrees, the units a crew reads.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from kinematics.names import POSE as AXES

if TYPE_CHECKING:
    from kinematics.cascade import CascadeEstimator

UNITS = {"x": "mm", "y": "mm", "phi": "deg"}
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


def split_report(guesses: np.ndarray, refined: np.ndarray, converged: np.ndarray, truth: np.ndarray) -> dict:
    """Metrics of one split: the network alone, the cascade's convergence rate, and the error
    of the cascade over the samples it converged on (the others have no pose to measure)."""
    report = {
        **regression_metrics(guesses, truth),
        "axes": axis_errors(guesses, truth),
        "samples": len(truth),
        "nonfinite_predictions": int(np.sum(~np.all(np.isfinite(guesses), axis=1))),
        "cascade_convergence": float(np.mean(converged)),
    }
    if converged.any():
        report["cascade_axes"] = axis_errors(refined[converged], truth[converged])
    return report


def evaluate_estimator(estimator: CascadeEstimator, q: np.ndarray, truth: np.ndarray, *, cascade: bool = True) -> dict:
    """`split_report` of an estimator on samples q (N, 10) with known poses; without `cascade`
    the network alone (the cheap measure for a large training split)."""
    if not cascade:
        guesses = estimator.network.predict(q)
        return split_report(guesses, guesses, np.zeros(len(guesses), bool), truth) | {"cascade_convergence": None}
    result = estimator.estimate(q)
    return split_report(result.guesses, result.poses, result.converged, truth)
