"""Dataset builds: the paper recipe on all cores against the same build on one core, and a
10-million-sample build with its time and peak memory."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from bench.common import Row
from cablesquad.paths import packaged_config
from pipeline.recipe import load_recipe
from pipeline.store import BuildOptions, Store

BIN = Path(sys.executable).parent
TEN_MILLION_CONFIGS = 55_556  # x 180 poses each = 10,000,080 samples


def timed_build(recipe_path: Path, workers: int | None) -> tuple[float, dict]:
    with tempfile.TemporaryDirectory() as store:
        start = time.perf_counter()
        manifest, _ = Store(Path(store)).build(load_recipe(recipe_path), BuildOptions(workers=workers))
        return time.perf_counter() - start, manifest


def run() -> list[Row]:
    rows = [ten_million()]  # first: the in-process builds below fork workers of this (large) process
    paper = packaged_config("dataset", "paper")
    parallel, manifest = timed_build(paper, None)
    serial, _ = timed_build(paper, 1)
    rows.insert(
        0,
        Row(
            f"paper recipe build ({manifest['rows']:,} samples)",
            f"{parallel:.1f} s, all cores",
            f"{serial:.1f} s, one core",
            serial / parallel,
            "< 10 s",
            parallel < 10,
        ),
    )
    return rows


def ten_million() -> Row:
    """The 10-million-sample build as a user runs it (`pipeline build-dataset`), its resident
    memory sampled twice a second: the main process and the largest worker."""
    with tempfile.TemporaryDirectory() as folder:
        recipe = yaml.safe_load(packaged_config("dataset", "envelope").read_text())
        recipe["robot"] = str(packaged_config("robot", "paper-table3"))
        recipe["configurations"]["count"] = TEN_MILLION_CONFIGS
        path = Path(folder) / "ten-million.yaml"
        path.write_text(yaml.safe_dump(recipe))
        start = time.perf_counter()
        build = subprocess.Popen(
            [str(BIN / "pipeline"), "build-dataset", str(path), "--store", str(Path(folder) / "store")],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        main_peak = 0.0
        worker_samples = []
        while build.poll() is None:
            main_peak = max(main_peak, _rss_mb(build.pid))
            worker_samples += [_rss_mb(child) for child in _children(build.pid)]
            time.sleep(0.5)
        seconds = time.perf_counter() - start
        dataset = build.stdout.read().strip()
        manifest = json.loads(next((Path(folder) / "store").glob("*/manifest.json")).read_text())
    typical = float(np.median(worker_samples)) if worker_samples else 0.0
    peak = max(worker_samples, default=0.0)
    flat = bool(worker_samples) and peak < 1.25 * typical
    return Row(
        f"envelope recipe, {manifest['rows']:,} samples ({dataset[:12]})",
        f"{seconds:.0f} s; RSS main {main_peak:.0f} MB peak, workers {typical:.0f} MB median, {peak:.0f} MB peak",
        "-",
        180.0 / seconds,
        "< 180 s, flat memory",
        seconds < 180 and flat,
    )


def _rss_mb(pid: int) -> float:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return 0.0
    for line in text.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []
