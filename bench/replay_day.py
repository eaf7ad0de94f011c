"""`python -m bench.replay_day --hours 8`: a crew's whole day through `replay run`. An N-hour simulated walk is
written at speed (testkit/fieldlog.py, as the replay bench's logs), then replayed with every output by the bench's
model; prints the wall time, the peak memory and the seconds per hour of log. Not part of `make bench`: writing an
8-hour log took 21 minutes on the project's 2-core VM, replaying it 5.5."""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import click
from mcap.reader import make_reader

from bench.replay_bench import replayed
from kinematics.paper import PAPER_ROBOT
from kinematics.robot import Robot
from recorder.simulate import Imperfections
from testkit.fieldlog import write_field_log
from testkit.quick_model import champion_registry


@click.command()
@click.option("--hours", default=8.0, show_default=True, type=click.FloatRange(0.0, min_open=True), help="Length of the log.")
@click.option(
    "--log",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="Replay this log instead of writing one (e.g. one kept with --keep); its length is read from it.",
)
@click.option("--keep", type=click.Path(file_okay=False, path_type=Path), help="Keep the log, the model and the replay here.")
def main(hours: float, log: Path | None, keep: Path | None) -> None:
    """Write an HOURS-long walk log and replay it with every output; print the figures as JSON."""
    with tempfile.TemporaryDirectory() as scratch:
        folder = keep or Path(scratch)
        folder.mkdir(parents=True, exist_ok=True)
        written_s = None
        if log is None:
            started = time.perf_counter()
            log = write_field_log(folder / f"walk{hours:g}h.mcap", PAPER_ROBOT, hours * 3600.0, imperfections=Imperfections())
            written_s = time.perf_counter() - started
        hours = _hours_of(log)
        registry = champion_registry(folder / "models", Robot.from_yaml(PAPER_ROBOT), hidden=(64, 64), samples=40_000, steps=3000)
        wall_s, peak_kb = replayed(log, registry, folder / "replay", repeats=1)
        report = {
            "log": str(log),
            "log_hours": round(hours, 3),
            "log_mb": round(log.stat().st_size / 2**20),
            "written_s": None if written_s is None else round(written_s),
            "replay_s": round(wall_s, 1),
            "replay_s_per_hour": round(wall_s / hours, 1),
            "peak_mb": round(peak_kb / 1024),
        }
    click.echo(json.dumps(report, indent=2))


def _hours_of(log: Path) -> float:
    """The span of the log's messages, in hours, from its summary's statistics."""
    with open(log, "rb") as stream:
        summary = make_reader(stream).get_summary()
    if summary is None or summary.statistics is None:
        raise click.ClickException(f"{log}: no summary statistics to read its length from")
    statistics = summary.statistics
    return (statistics.message_end_time - statistics.message_start_time) / 3.6e12


if __name__ == "__main__":
    main()
