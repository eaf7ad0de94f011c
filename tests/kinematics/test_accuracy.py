"""The one evaluation report, from a real estimator's batch: fixed keys, the cascade measured only where it converged."""

from __future__ import annotations

import numpy as np

from kinematics.accuracy import CASCADE_KEYS, REPORT_COLUMNS, evaluate_estimator, evaluation_report, report_rows
from testkit.quick_model import nominal_samples

KEYS = {"samples", "nonfinite_predictions", "smae", "smse", "r2", "axes", *CASCADE_KEYS}


def test_the_report_counts_verdicts_and_measures_the_converged_only(estimator, robot):
    q, poses = nominal_samples(robot, 300, seed=41)
    q[:5, 2] += 0.05  # cable 3 reads 5 cm long: no pose explains these five
    result = estimator.estimate(q)
    report = evaluation_report(poses, result.guesses, result)
    assert set(report) == KEYS and report["samples"] == 300
    assert report["cascade_verdicts"] == result.counts() and report["cascade_verdicts"]["converged"] == 295
    assert report["cascade_convergence"] == 295 / 300
    assert report["cascade_axes"]["x"]["error_max"] < 1e-6  # mm: the five refused samples are not measured
    std = np.sqrt(result.covariance[result.converged][:, 0, 0]) * 1e3
    assert report["cascade_std"]["x_mm"] == {"median": float(np.median(std)), "worst": float(np.max(std))}
    assert set(report["cascade_suspect_cables"]) == {"1", "2", "3", "4"}
    assert report == evaluate_estimator(estimator, q, poses)
    rows = report_rows("test", report)
    assert [r[1] for r in rows] == ["network", "cascade"] and all(len(r) == len(REPORT_COLUMNS) for r in rows)
    assert "converged: 295" in rows[1][REPORT_COLUMNS.index("verdicts")]


def test_the_network_alone_has_the_same_keys_and_no_cascade(estimator, robot):
    q, poses = nominal_samples(robot, 100, seed=43)
    report = evaluate_estimator(estimator, q, poses, cascade=False)
    assert set(report) == KEYS and all(report[k] is None for k in CASCADE_KEYS)
    assert report["r2"] > 0.9 and [r[1] for r in report_rows("train", report)] == ["network"]
