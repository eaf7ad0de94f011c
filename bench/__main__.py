"""`python -m bench`: run every benchmark on one core and rewrite BENCHMARKS.md."""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import datetime  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from bench import cascade_bench, kinematics_bench, pipeline_bench, recorder_bench, replay_bench, training_bench  # noqa: E402

SUITES = {
    "kinematics": kinematics_bench.run,
    "cascade": cascade_bench.run,
    "recorder": recorder_bench.run,
    "pipeline": pipeline_bench.run,
    "replay": replay_bench.run,
    "training": training_bench.run,
}
REPORT = Path(__file__).resolve().parent.parent / "BENCHMARKS.md"


def main() -> None:
    """All suites rewrite BENCHMARKS.md; `python -m bench NAME ...` runs some and only prints them."""
    chosen = sys.argv[1:] or list(SUITES)
    unknown = sorted(set(chosen) - set(SUITES))
    if unknown:
        sys.exit(f"unknown suite {unknown[0]!r}; choose from {', '.join(SUITES)}")
    console = Console()
    rows = []
    for name, run in ((n, SUITES[n]) for n in chosen):
        with console.status(f"running {name} benchmarks"):
            rows += run()
    table = Table(title="Benchmarks (one core)")
    for column in ("benchmark", "ours", "baseline", "ratio", "goal", "met"):
        table.add_column(column)
    lines = [
        "# Benchmarks",
        "",
        "Written by `make bench` (`python -m bench`); every figure is measured against its baseline in the same run, "
        "on one core (thread pools pinned to 1) except training, which uses every core. "
        f"Last run: {datetime.date.today()}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, Python {platform.python_version()}.",
        "",
        "| benchmark | ours | baseline | ratio | goal | met |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        ratio = f"{row.ratio:.3g}x"
        met = "yes" if row.met else "NO"
        table.add_row(row.name, row.ours, row.baseline, ratio, row.goal, met)
        lines.append(f"| {row.name} | {row.ours} | {row.baseline} | {ratio} | {row.goal} | {met} |")
    lines += ["", (Path(__file__).parent / "NOTES.md").read_text().strip(), ""]
    console.print(table)
    if chosen != list(SUITES):
        return
    REPORT.write_text("\n".join(lines))
    console.print(f"wrote {REPORT}")


if __name__ == "__main__":
    main()
