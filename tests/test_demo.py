"""`make demo`'s script end to end with small sizes: a short recorded run, a small dataset, a
few epochs, the replay and the published experiment, and every output it promises."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tests.pipeline.helpers import write_recipe
from tests.training.helpers import write_train_config

ROOT = Path(__file__).resolve().parent.parent


def test_demo_script_runs_the_whole_flow(tmp_path):
    out = tmp_path / "demo"
    env = os.environ | {
        "BIN": str(Path(sys.executable).parent),
        "DEMO_OUT": str(out),
        "DEMO_DURATION": "4",
        "DEMO_PORT": "0",
        "DEMO_RECIPE": str(write_recipe(tmp_path, "demo", configurations__count=20)),
        "DEMO_TRAIN": str(write_train_config(tmp_path, trainer__max_epochs=5)),
    }
    done = subprocess.run(
        ["bash", str(ROOT / "scripts" / "demo.sh")], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    for path in (
        "replay/replay.rrd",
        "replay/estimates.mcap",
        "replay/samples.parquet",
        "replay/summary.json",
        "replay/errors.png",
        "paper/report.md",
    ):
        assert (out / path).is_file() and path in done.stdout, path
    summary = json.loads((out / "replay" / "summary.json").read_text())
    assert summary["has_reference"] and summary["samples"] > 50
    assert "done in" in done.stdout
