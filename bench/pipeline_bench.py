"""Dataset builds: the paper recipe on all cores against the same build on one core, and a
10-million-sample build with its time and peak memory."""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from bench.common import Row
from pipeline.recipe import load_recipe
from pipeline.store import BuildOptions, Store

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
TEN_MILLION_CONFIGS = 55_556  # x 180 poses each = 10,000,080 samples


def timed_build(recipe_path: Path, workers: int | None) -> tuple[float, dict]:
    with tempfile.TemporaryDirectory() as store:
        start = time.perf_counter()
        manifest, _ = Store(Path(store)).build(load_recipe(recipe_path), BuildOptions(workers=workers))
        return time.perf_counter() - start, manifest


def run() -> list[Row]:
    rows = [ten_million()]  # first: the in-process builds below fork workers of this (large) process
    paper = ROOT / "configs" / "dataset" / "paper.yaml"
    parallel, manifest = timed_build(paper, None)
    serial, _ = timed_build(paper, 1)
    rows.insert(0, Row(f"paper recipe build ({manifest['rows']:,} samples)", f"{parallel:.1f} s, all cores",
                       f"{serial:.1f} s, one core", serial / parallel, "< 10 s", parallel < 10))
    return rows


def ten_million() -> Row:
    """The 10-million-sample build in a fresh process, so its peak memory is its own (ru_maxrss
    of children: the largest of the build's main process and its workers)."""
    with tempfile.TemporaryDirectory() as folder:
        recipe = yaml.safe_load((ROOT / "configs" / "dataset" / "envelope.yaml").read_text())
        recipe["robot"] = str(ROOT / "configs" / "robot" / "paper-table3.yaml")
        recipe["configurations"]["count"] = TEN_MILLION_CONFIGS
        path = Path(folder) / "ten-million.yaml"
        path.write_text(yaml.safe_dump(recipe))
        start = time.perf_counter()
        run = subprocess.run([str(BIN / "pipeline"), "build-dataset", str(path), "--store", str(Path(folder) / "store")],
                             capture_output=True, text=True, check=True)
        seconds = time.perf_counter() - start
        manifest = json.loads(next((Path(folder) / "store").glob("*/manifest.json")).read_text())
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return Row(f"envelope recipe, {manifest['rows']:,} samples ({run.stdout.strip()[:12]})",
               f"{seconds:.0f} s; peak RSS {peak:.0f} MB", "-", 180.0 / seconds, "< 180 s, flat memory",
               seconds < 180 and peak < 1024)
