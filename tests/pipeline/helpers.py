"""Small recipes and recorded field logs, for the pipeline tests and the others that need a dataset or a log."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import yaml

from kinematics.robot import Robot
from pipeline.table import file_sha256
from recorder.simulate import CLEAN, DEFAULT_RATES, Imperfections, Kind, make_truth, schedule
from tests.conftest import PAPER_YAML
from tests.recorder.helpers import record


def write_recipe(folder: Path, name: str = "small", **changes) -> Path:
    """A recipe small enough for a test: random configurations around the published one."""
    recipe = {
        "name": name,
        "robot": str(PAPER_YAML),
        "seed": 0,
        "configurations": {
            "kind": "random",
            "count": 40,
            "u_offset_m": [-0.25, 0.25],
            "alpha_deg": [28.0, 38.0],
            "beta_deg": [40.0, 50.0],
        },
        "poses": {"kind": "random", "per_configuration": 25, "min_tension_factor": 0.05, "min_cable_m": 0.05},
        "split": {"fractions": [0.8, 0.1, 0.1], "group": "configuration"},
    }
    for key, value in changes.items():
        section, _, field = key.partition("__")
        if field:
            recipe[section][field] = value
        else:
            recipe[section] = value
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(recipe))
    return path


def as_format_1(version: Path) -> None:
    """Rewrite a built version as format 1 wrote it: the validation split named `val` in its shards and manifest, each
    shard re-vouched for by its hash in the manifest (the id stays, as the folder's name)."""
    manifest_path = version / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    for entry in manifest["shards"]:
        path = version / entry["file"]
        table = pq.read_table(path)
        split = pc.if_else(pc.equal(table.column("split"), "validation"), "val", table.column("split"))
        pq.write_table(table.set_column(table.schema.get_field_index("split"), pa.field("split", pa.string()), split), path)
        entry["sha256"] = file_sha256(path)
        entry["splits"] = {_old_name(k): n for k, n in entry["splits"].items()}
    manifest["counts"] = {source: {_old_name(k): n for k, n in counts.items()} for source, counts in manifest["counts"].items()}
    manifest["format"] = "cablesquad-dataset/1"
    manifest_path.write_text(json.dumps(manifest, indent=2, sort_keys=True))


def _old_name(split: str) -> str:
    return "val" if split == "validation" else split


def record_run(
    folder: Path, trajectory: str, seconds: float, seed: int, tracker: bool = True, simulated_robot: Path = PAPER_YAML
) -> Path:
    """A run recorded with the drawing's robot file, played by `simulated_robot` (the real one)
    with clean clocks and links and one tick of encoder noise."""
    robot = Robot.from_yaml(simulated_robot)
    rates = {**DEFAULT_RATES, Kind.TRACKER: DEFAULT_RATES[Kind.TRACKER] if tracker else 0.0}
    imperfect = Imperfections(**{**vars(CLEAN), "noise_ticks": 1.0})
    frames = schedule(robot, make_truth(robot, trajectory, seconds, seed), imperfect, rates, seed, time.time_ns())
    return record(folder, frames)[0]
