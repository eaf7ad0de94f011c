"""`replay paper-experiment`: the published evaluation (design brief, section 3) run with our
code — the 50-point trajectory of the published configuration (all of it, then its points inside
and outside the wrench-closure workspace apart), and optionally a whole validation split —
comparing random-start Newton-Raphson, the network alone and the cascade (the paper's table 4:
convergence, uniqueness, accuracy), next to the published numbers."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from cablesquad.jsonfile import to_json
from kinematics.accuracy import AXES, REPORT_COLUMNS, UNITS, axis_errors, evaluation_report, report_rows
from kinematics.cascade import CascadeEstimator, CascadeResult
from kinematics.fk import FKResult, Verdict
from kinematics.paper import published_trajectory
from pipeline.arrays import Arrays
from replay.figure import error_figure
from replay.results import ReplayResult, as_replay

TRAJECTORY = "published trajectory (50 points)"
GROUP = "published trajectory, {} the WCW ({} points)"  # its points inside / outside the wrench-closure workspace
RIGHT_ROOT_M = 1e-6  # a converged pose this close to the truth (m, and rad for phi) is the right root
PUBLISHED: dict[str, dict[str, Any]] = {
    "random-start NR": {"converged": "<= 49 / 50", "axes": None},
    "network alone": {"converged": "-", "axes": {"x": (1.43, 1.88), "y": (-2.72, 4.05), "phi": (2.32, 2.51)}},
    "cascade": {"converged": "50 / 50", "axes": {"x": (0.16, 0.73), "y": (-0.46, 0.85), "phi": (-0.65, 0.6)}},
}


Result = TypeVar("Result", CascadeResult, FKResult)


def trajectory_samples(estimator: CascadeEstimator) -> Arrays:
    """The published trajectory at the published configuration, lengths from exact IK."""
    robot = estimator.robot
    poses = published_trajectory()
    config = robot.nominal_configuration()
    return Arrays(np.column_stack([robot.inverse(poses, config), np.tile(config, (len(poses), 1))]), poses)


def trajectory_groups(estimator: CascadeEstimator, trajectory: Arrays) -> dict[str, np.ndarray]:
    """The trajectory's points inside and outside the WCW of the published configuration (tension factor > 0,
    every cable within its limits: the `wrench-closure` region of a recipe), as masks; a group without points is
    left out."""
    inside = estimator.robot.in_workspace(trajectory.poses, trajectory.q[:, 4:])
    groups = {GROUP.format(where, mask.sum()): mask for where, mask in (("inside", inside), ("outside", ~inside))}
    return {name: mask for name, mask in groups.items() if mask.any()}


def compare(
    estimator: CascadeEstimator, samples: Arrays, seed: int, groups: dict[str, np.ndarray]
) -> tuple[dict[str, dict], CascadeResult]:
    """Table 4 for each of `groups` (name: mask over the samples), all from one solve of the set: the evaluation
    report of the network and the cascade (the one every command gives), the random-start baseline's convergence and
    accuracy, and each method's right-root count; and the cascade's result on the whole set."""
    cascade = estimator.estimate(samples.q)
    baseline = estimator.robot.forward_random_start(samples.q[:, :4], samples.q[:, 4:], seed=seed)
    tables = {name: _table(samples.poses[mask], _rows(cascade, mask), _rows(baseline, mask)) for name, mask in groups.items()}
    return tables, cascade


def _rows(result: Result, mask: np.ndarray) -> Result:
    """The samples of a batch result that `mask` selects (every field of both results holds one row per sample)."""
    return type(result)(**{f.name: getattr(result, f.name)[mask] for f in fields(result)})


def _table(truth: np.ndarray, cascade: CascadeResult, baseline: FKResult) -> dict:
    converged = baseline.verdict == Verdict.CONVERGED
    return {
        "evaluation": evaluation_report(truth, cascade.guesses, cascade),
        "baseline": {
            "samples": len(truth),
            "converged": int(converged.sum()),
            "axes": axis_errors(baseline.poses[converged], truth[converged]) if converged.any() else None,
        },
        "right_root": {
            "random-start NR": _right_roots(baseline.poses, converged, truth),
            "cascade": _right_roots(cascade.poses, cascade.converged, truth),
        },
    }


def _right_roots(poses: np.ndarray, converged: np.ndarray, truth: np.ndarray) -> int:
    """Converged poses within RIGHT_ROOT_M (and rad) of the truth."""
    return int(np.sum(converged & np.all(np.abs(poses - truth) <= RIGHT_ROOT_M, axis=1)))


def paper_experiment(folder: Path, estimator: CascadeEstimator, validation: Arrays | None, *, seed: int = 0) -> dict[str, Path]:
    """Run the comparison, write report.md, results.json and the figures into `folder`."""
    trajectory = trajectory_samples(estimator)
    everything = {TRAJECTORY: np.ones(len(trajectory.q), dtype=bool)}
    tables, cascade = compare(estimator, trajectory, seed, everything | trajectory_groups(estimator, trajectory))
    if validation is not None:
        name = f"validation split ({len(validation.q):,} samples)"
        tables |= compare(estimator, validation, seed, {name: np.ones(len(validation.q), dtype=bool)})[0]
    seconds = np.arange(len(trajectory.q)) * 1_000_000_000
    replay = as_replay("paper-trajectory", seconds, trajectory.q, cascade, trajectory.poses)
    paths = {
        "figure": error_figure(folder / "errors.png", replay),
        "trajectory": _trajectory_figure(folder / "trajectory.png", replay),
    }
    record = {"model": estimator.network.version, "seed": seed, "results": tables}
    (folder / "results.json").write_text(to_json(record))
    (folder / "report.md").write_text(_report(estimator, tables))
    return {"report": folder / "report.md", "results": folder / "results.json", **paths}


TABLE_4_COLUMNS = (
    "method",
    "converged",
    "right root",
    *(f"{a} ({UNITS[a]})" for a in AXES),
    "published converged (50 points)",
    f"published {' / '.join(AXES)} (50 points)",
)


def table_4_rows(table: dict) -> list[tuple[str, ...]]:
    """Table 4 of one set as plain-text rows under TABLE_4_COLUMNS, each method next to its published all-50 numbers:
    what the report writes in Markdown and `replay paper-experiment` prints."""
    samples = table["evaluation"]["samples"]
    rows = []
    for method, (converged, right, errors) in _methods(table).items():
        cells = [f"{errors[a]['error_mean']:+.3g} +- {errors[a]['error_std']:.3g}" if errors else "-" for a in AXES]
        published = PUBLISHED[method]
        pub_axes = " / ".join(f"{m:+g} +- {s:g}" for m, s in published["axes"].values()) if published["axes"] else "-"
        right_cell = "-" if right is None else f"{right} / {samples}"
        rows.append((method, f"{converged} / {samples}", right_cell, *cells, published["converged"], pub_axes))
    return rows


def _methods(table: dict) -> dict[str, tuple[int, int | None, dict | None]]:
    """Per method of table 4: converged samples, right roots (None for the network alone) and its per-axis errors."""
    report, baseline, right = table["evaluation"], table["baseline"], table["right_root"]
    return {
        "random-start NR": (baseline["converged"], right["random-start NR"], baseline["axes"]),
        "network alone": (report["samples"] - report["nonfinite_predictions"], None, report["axes"]),
        "cascade": (report["cascade_verdicts"]["converged"], right["cascade"], report["cascade_axes"]),
    }


def _report(estimator: CascadeEstimator, tables: dict[str, dict]) -> str:
    lines = [
        "# The published experiment, reproduced",
        "",
        f"Model `{estimator.network.version}` (trained on dataset `{estimator.network.card['dataset']['id'][:16]}`), robot "
        f"`{estimator.robot.config.name}`. Noise-free lengths from exact inverse kinematics; a converged pose counts as "
        f"the right root when it is within {RIGHT_ROOT_M:g} m (and rad) of the truth. Errors are prediction - truth, "
        "mean +- std, over the samples each method converged on.",
        "",
    ]
    for name, table in tables.items():
        lines += [f"## {name}", "", *_markdown_rows([TABLE_4_COLUMNS, *table_4_rows(table)])]
        lines += ["", "The evaluation report, as `training evaluate` and `replay evaluate` print it:", ""]
        lines += _markdown_report(name, table)
    lines += [
        "Figures: `errors.png` (error distributions on the trajectory, as the paper's figure 9), "
        "`trajectory.png` (reference blue, network black, cascade red).",
        "",
    ]
    return "\n".join(lines)


def _markdown_report(name: str, table: dict) -> list[str]:
    """The shared evaluation report's rows as a Markdown table."""
    return [*_markdown_rows([REPORT_COLUMNS, *report_rows(name, table["evaluation"])]), ""]


def _markdown_rows(rows: list[tuple[str, ...]]) -> list[str]:
    """A header row and its rows as a Markdown table."""
    rows = [rows[0], tuple("---" for _ in rows[0]), *rows[1:]]
    return ["| " + " | ".join(row) + " |" for row in rows]


def _trajectory_figure(path: Path, result: ReplayResult) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 6))
    for poses, colour, label in (
        (result.reference, "tab:blue", "reference"),
        (result.network, "black", "network"),
        (result.cascade, "tab:red", "cascade"),
    ):
        axis.plot(poses[:, 0] * 100, poses[:, 1] * 100, ".-" if label != "cascade" else "x", color=colour, label=label)
    axis.set(xlabel="x (cm)", ylabel="y (cm)", title="published trajectory", aspect="equal")
    axis.legend()
    figure.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(figure)
    return path
