"""`make soak` (`python -m bench.soak --minutes 60`): the soak of testkit/soak.py for an hour,
with the demo model, printing the figures that docs/reliability.md quotes as JSON.
"""

from __future__ import annotations

import json
import subprocess
import tempfile
from dataclasses import asdict
from pathlib import Path

import click

from testkit.soak import BIN, ROOT, soak


def model_for_soak(folder: Path) -> Path:
    """A registry holding the demo model (`configs/train/demo.yaml` on the demo recipe's synthetic data)."""
    store, registry = folder / "train-store", folder / "models"
    build = [str(BIN / "pipeline"), "build-dataset", str(ROOT / "configs/dataset/demo.yaml"), "--store", str(store)]
    made = subprocess.run(build, capture_output=True, text=True, check=True)
    fit = [
        str(BIN / "training"),
        "fit",
        "--dataset",
        made.stdout.split()[-1],
        "--config",
        str(ROOT / "configs/train/demo.yaml"),
        "--store",
        str(store),
        "--registry",
        str(registry),
        "--logs",
        str(folder / "train-logs"),
        "--no-progress",
        "--promote",
    ]
    subprocess.run(fit, capture_output=True, text=True, check=True)
    return registry


@click.command()
@click.option("--minutes", default=60.0, show_default=True, help="Length of the simulated field run.")
@click.option("--out", type=click.Path(path_type=Path), help="Keep logs, replays and store here (default: a temporary folder).")
@click.option(
    "--registry",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="Model registry to replay with (default: train the demo model first).",
)
def main(minutes: float, out: Path | None, registry: Path | None) -> None:
    """Soak the recorder, replay and pipeline for MINUTES at twenty times the field rate; print the figures as JSON."""
    with tempfile.TemporaryDirectory() as scratch:
        folder = out or Path(scratch)
        report = soak(minutes, folder, registry or model_for_soak(folder))
    click.echo(json.dumps({**asdict(report), "recorder_growth_mb": round(report.recorder_growth_mb, 1)}, indent=2))


if __name__ == "__main__":
    main()
