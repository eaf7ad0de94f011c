"""Paired bootstrap gates: champion and challenger measured on the same samples, the per-sample difference of
their network-alone error, their convergence and the cascade's cost (iterations, the wide or global fallback)
resampled by sample, so that what both find hard cancels and the interval says how sure the difference is, not how
hard the samples were."""

from __future__ import annotations

import numpy as np

from kinematics.cascade import CascadeResult
from kinematics.policy import WIDE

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
    key = _key(name)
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


def cost_gates(
    name: str, challenger: CascadeResult, champion: CascadeResult, *, iterations_margin: float, fallback_margin: float
) -> dict[str, dict]:
    """Two gates on the cascade's cost on the samples `name`: the challenger's mean iterations may exceed the
    champion's by at most `iterations_margin` of the champion's mean (relative), and its fallback share (samples
    settled by the wide retry or the global search) the champion's by at most `fallback_margin` (absolute), each at the
    interval's upper end."""
    key, means = _key(name), {"challenger": cascade_cost(challenger), "champion": cascade_cost(champion)}
    iterations = paired_bootstrap(challenger.iterations.astype(float) - champion.iterations.astype(float))
    allowed = iterations_margin * means["champion"]["iterations_mean"]
    fallback = paired_bootstrap(fell_back(challenger.stage).astype(float) - fell_back(champion.stage).astype(float))
    champion_cost = means["champion"]
    return {
        f"iterations_ci_{key}": {
            "passed": iterations["high"] <= allowed,
            "value": f"challenger - champion {_interval(iterations, '.3g', ' iterations')} "
            f"(champion {champion_cost['iterations_mean']:.3g} per sample)",
            "threshold": allowed,
            "ci": iterations,
            "means": {label: cost["iterations_mean"] for label, cost in means.items()},
        },
        f"fallback_ci_{key}": {
            "passed": fallback["high"] <= fallback_margin,
            "value": f"challenger - champion {_interval(fallback, '.2%')} (champion {champion_cost['fallback_share']:.2%})",
            "threshold": fallback_margin,
            "ci": fallback,
            "means": {label: cost["fallback_share"] for label, cost in means.items()},
        },
    }


def cascade_cost(result: CascadeResult) -> dict[str, float]:
    """What the cascade spent on some samples: mean iterations, and the share that fell back to the wide retry or
    the global search."""
    return {"iterations_mean": float(np.mean(result.iterations)), "fallback_share": float(np.mean(fell_back(result.stage)))}


def fell_back(stage: np.ndarray) -> np.ndarray:
    """Per sample whether the refinement needed the wide retry or the global search (kinematics.policy's stage)."""
    return np.asarray(stage) >= WIDE


def _key(name: str) -> str:
    """A set's name as a gate's suffix: `held-out field` -> `held_out_field`."""
    return name.replace(" ", "_").replace("-", "_")


def _interval(ci: dict, spec: str, unit: str = "") -> str:
    """`+0.12 mm, 95% CI [-0.03, +0.27] mm over 1,000 samples`."""
    low, mean, high = (format(ci[k], "+" + spec) for k in ("low", "mean", "high"))
    return f"{mean}{unit}, {ci['confidence']:.0%} CI [{low}, {high}]{unit} over {ci['samples']:,} samples"
