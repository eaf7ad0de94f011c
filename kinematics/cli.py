"""`kinematics`: check robot configs and run the published trajectory demo."""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np
from rich.table import Table

from cablesquad.cli import CONTEXT_SETTINGS, ConfigFile, json_option, print_json, reported, wide_console
from kinematics.fk import FKResult, Verdict
from kinematics.paper import perturbed_guesses, published_trajectory
from kinematics.robot import Robot

console = wide_console()


@click.group(context_settings=CONTEXT_SETTINGS)
def main() -> None:
    """Robot model and forward kinematics of the cable-climbing squad (numpy only)."""


@main.command()
@click.argument("robot_yaml", type=ConfigFile("robot"))
@json_option
@reported
def check(robot_yaml: Path, as_json: bool) -> None:
    """Validate a robot config (a file, or the name of a packaged one such as paper-table3) and print its content hash."""
    robot = Robot.from_yaml(robot_yaml)
    if as_json:
        print_json({"ok": True, "path": str(robot_yaml), "name": robot.config.name, "content_hash": robot.content_hash})
        return
    console.print(f"[green]ok[/green] {robot_yaml}: robot [bold]{robot.config.name}[/bold]")
    console.print(f"content hash {robot.content_hash}")


@main.command()
@click.option(
    "--robot",
    "robot_yaml",
    type=ConfigFile("robot"),
    default="paper-table3",
    show_default=True,
    help="Robot config with a nominal configuration (a file or a packaged name).",
)
@click.option(
    "--points", default=50, show_default=True, type=click.IntRange(2, 100_000), help="Points along the published trajectory."
)
@click.option("--seed", default=0, show_default=True, help="Seed of the initial guesses.")
@json_option
@reported
def demo(robot_yaml: Path, points: int, seed: int, as_json: bool) -> None:
    """Solve FK along the published trajectory: refinement from guesses within 2 cm / 5 deg,
    against the published baseline (Gauss-Newton from random starts)."""
    robot = Robot.from_yaml(robot_yaml)
    config = robot.nominal_configuration()
    truth = published_trajectory(points)
    lengths = robot.inverse(truth, config)
    rng = np.random.default_rng(seed)
    refined = robot.forward(lengths, config, perturbed_guesses(truth, rng))
    baseline = robot.forward_random_start(lengths, config, seed=seed)
    tf = robot.tension_factor(truth, config)
    inside = points - int(np.sum(~(tf > 0)))
    figures = {"refinement": _figures(refined, truth), "baseline": _figures(baseline, truth)}
    if as_json:
        print_json({"robot": robot.config.name, "points": points, "seed": seed, "inside_workspace": inside, **figures})
        return
    table = Table(title=f"FK along the published trajectory ({robot.config.name}), |pose error| in m / rad")
    for column in ("t", "x cm", "y cm", "TF", "refinement", "baseline"):
        table.add_column(column, justify="right")
    t = np.linspace(0.0, 50.0, points)
    for i in range(points):
        table.add_row(
            f"{t[i]:.1f}",
            f"{truth[i, 0] * 100:.2f}",
            f"{truth[i, 1] * 100:.2f}",
            f"{tf[i]:.3f}",
            _outcome(refined, i, truth[i]),
            _outcome(baseline, i, truth[i]),
        )
    console.print(table)
    console.print(f"{inside}/{points} points inside the wrench-closure workspace (TF > 0)")
    for name, f in figures.items():
        console.print(
            f"{name:<10}: {f['converged']}/{points} converged, max error {f['max_position_error_m']:.1e} m, "
            f"{f['max_angle_error_rad']:.1e} rad; {f['verdicts']}"
        )


def _figures(result: FKResult, truth: np.ndarray) -> dict:
    """A solver's summary along the trajectory: converged samples, its worst error where converged, its verdicts."""
    ok = result.converged
    return {
        "converged": int(ok.sum()),
        "max_position_error_m": float(np.abs(result.poses[ok, :2] - truth[ok, :2]).max(initial=0.0)),
        "max_angle_error_rad": float(np.abs(result.poses[ok, 2] - truth[ok, 2]).max(initial=0.0)),
        "verdicts": result.counts(),
    }


def _outcome(result: FKResult, i: int, truth: np.ndarray) -> str:
    """The pose error where converged, else the verdict, in red."""
    if result.verdict[i] == Verdict.CONVERGED:
        return f"[green]{np.abs(result.poses[i] - truth).max():.1e}[/green]"
    return f"[red]{Verdict(result.verdict[i]).name.lower()}[/red]"
