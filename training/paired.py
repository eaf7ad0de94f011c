"""Paired bootstrap gates: champion and challenger measured on the same samples, the per-sample difference of
their network-alone error and of their convergence resampled by sample, so that what both find hard cancels and the
interval says how sure the difference is, not how hard the samples were."""

from __future__ import annotations

import numpy as np

from kinematics.cascade import CascadeResult

RESAMPLES = 2000
CONFIDENCE = 0.95
SEED = 0  # the same inputs give the same interval (and verdict), as the retraining's "nothing new" assumes
CHUNK = 100  # resamples drawn at once: CHUNK x N indices in memory


def paired_bootstrap(difference: np.ndarray, *, resamples: int = RESAMPLES, confidence: float = CONFIDENCE) -> dict:
    """The mean of per-sample differences and its percentile bootstrap interval at `confidence`, resampling samples."""
    n = len(difference)
    if not n:
        raise ValueError("no paired samples to compare")
    rng = np.random.default_rng(SEED)
    means = np.concatenate(
        [difference[rng.integers(0, n, (min(CHUNK, resamples - k), n))].mean(axis=1) for k in range(0, resamples, CHUNK)]
    )
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(means, [tail, 1.0 - tail])
    return {
        "mean": float(difference.mean()),
        "low": float(low),
        "high": float(high),
        "samples": n,
        "confidence": confidence,
        "resamples": resamples,
    }


def paired_gates(
    name: str,
    truth: np.ndarray,
    challenger: CascadeResult,
    champion: CascadeResult,
    *,
    error_margin_mm: float,
    convergence_margin: float,
) -> dict[str, dict]:
    """Two gates on the samples `name`: the challenger's network-alone position error may exceed the champion's by at
    most `error_margin_mm` at the interval's upper end, and its convergence rate fall short of the champion's by at most
    `convergence_margin` at the interval's lower end."""
    error = {label: np.hypot(*(r.guesses[:, :2] - truth[:, :2]).T) * 1e3 for label, r in (("ch", challenger), ("cp", champion))}
    finite = np.isfinite(error["ch"]) & np.isfinite(error["cp"])  # a non-finite guess fails the no_nans gate
    key = name.replace(" ", "_").replace("-", "_")
    gates = {}
    if finite.any():
        ci = paired_bootstrap(error["ch"][finite] - error["cp"][finite])
        gates[f"network_error_ci_{key}"] = {
            "passed": ci["high"] <= error_margin_mm,
            "value": f"challenger - champion {_interval(ci, '.3g', ' mm')}",
            "threshold": error_margin_mm,
            "ci": ci,
        }
    ci = paired_bootstrap(challenger.converged.astype(float) - champion.converged.astype(float))
    gates[f"convergence_ci_{key}"] = {
        "passed": ci["low"] >= -convergence_margin,
        "value": f"challenger - champion {_interval(ci, '.2%')}",
        "threshold": -convergence_margin,
        "ci": ci,
    }
    return gates


def _interval(ci: dict, spec: str, unit: str = "") -> str:
    """`+0.12 mm, 95% CI [-0.03, +0.27] mm over 1,000 samples`."""
    low, mean, high = (format(ci[k], "+" + spec) for k in ("low", "mean", "high"))
    return f"{mean}{unit}, {ci['confidence']:.0%} CI [{low}, {high}]{unit} over {ci['samples']:,} samples"
