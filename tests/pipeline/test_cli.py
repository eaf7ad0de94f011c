"""The pipeline commands as a user runs them, and the paper text round trip."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kinematics.yamlconfig import ConfigError
from pipeline.recipe import load_recipe
from tests.pipeline.helpers import write_recipe

BIN = Path(sys.executable).parent


def pipeline(*args):
    return subprocess.run([str(BIN / "pipeline"), *map(str, args)], capture_output=True, text=True, timeout=300)


def test_build_list_show_diff_export_and_reimport(tmp_path):
    store = tmp_path / "store"
    first = pipeline("build-dataset", write_recipe(tmp_path), "--store", store)
    assert first.returncode == 0, first.stderr
    a = first.stdout.strip()
    second = pipeline("build-dataset", write_recipe(tmp_path, "bigger", configurations__count=60), "--store", store)
    b = second.stdout.strip()
    listed = pipeline("list", "--store", store)
    assert a[:16] in listed.stdout and b[:16] in listed.stdout
    shown = pipeline("show", a[:10], "--store", store)
    assert shown.returncode == 0 and "synthetic" in shown.stdout and "alpha" in shown.stdout
    changes = json.loads(pipeline("diff", a, b, "--store", store).stdout)
    assert changes["rows"] == [1000, 1500] and "configurations" in changes["recipe"]

    text = tmp_path / "a.txt"
    exported = pipeline("export", a, "--format", "paper-txt", "--out", text, "--store", store)
    assert exported.returncode == 0, exported.stderr
    rows = np.loadtxt(text)
    assert rows.shape == (1000, 13)
    table = json.loads(pipeline("show", a, "--json", "--store", store).stdout)
    assert rows[:, 10].mean() == pytest.approx(table["statistics"]["x"]["mean"] * 100, rel=1e-6)
    reimported = pipeline("build-dataset", write_recipe(tmp_path), "--no-synthetic", "--paper-txt", text, "--store", store)
    assert reimported.returncode == 0, reimported.stderr
    c = reimported.stdout.strip()
    csv_a, csv_c = tmp_path / "a.csv", tmp_path / "c.csv"
    assert pipeline("export", a, "--format", "csv", "--out", csv_a, "--store", store).returncode == 0
    assert pipeline("export", c, "--format", "csv", "--out", csv_c, "--store", store).returncode == 0
    numeric = slice(0, 13)
    original = np.loadtxt(csv_a, delimiter=",", skiprows=1, usecols=range(13))
    back = np.loadtxt(csv_c, delimiter=",", skiprows=1, usecols=range(13))
    # %.12g in cm and degrees keeps 12 significant digits: at most 5e-12 relative.
    assert np.allclose(np.sort(back[:, numeric], axis=0), np.sort(original[:, numeric], axis=0), rtol=5e-12, atol=1e-15)
    parquet = tmp_path / "a.parquet"
    assert (
        pipeline("export", a, "--format", "parquet", "--split", "validation", "--out", parquet, "--store", store).returncode == 0
    )
    again = pipeline("export", a, "--format", "csv", "--out", csv_a, "--store", store)
    assert again.returncode == 1 and "exists" in again.stderr


def test_user_mistakes_are_clear_errors(tmp_path):
    unknown = pipeline("show", "deadbeef", "--store", tmp_path / "none")
    assert unknown.returncode == 1 and "no dataset 'deadbeef'" in unknown.stderr and "Traceback" not in unknown.stderr
    missing = pipeline("build-dataset", write_recipe(tmp_path), "--log", tmp_path / "nope.mcap", "--store", tmp_path / "s")
    assert missing.returncode == 1 and "no such log file or folder" in missing.stderr
    bad = pipeline(
        "build-dataset",
        write_recipe(tmp_path, "bad", split={"fractions": [0.5, 0.1, 0.1], "group": "sample"}),
        "--store",
        tmp_path / "s",
    )
    assert bad.returncode == 1 and "split.fractions: expected three non-negative fractions summing to 1" in bad.stderr


@pytest.mark.parametrize(
    "change, message",
    [
        ({"poses__kind": "spiral"}, "poses.kind: expected one of grid, random"),
        ({"seed": -1}, "seed: expected a non-negative integer"),
        ({"robot": "missing.yaml"}, "robot: no robot file"),
        ({"configurations__count": 2.5}, "configurations.count: expected a whole number"),
        ({"poses__min_tension_factor": 1.5}, "poses.min_tension_factor: expected a value in [0, 1)"),
        ({"configurations__alpha_deg": [38.0, 28.0]}, "configurations.alpha_deg: expected [min, max] with min < max"),
    ],
)
def test_bad_recipes_are_refused(tmp_path, change, message):
    with pytest.raises(ConfigError) as info:
        load_recipe(write_recipe(tmp_path, **change))
    assert message in str(info.value)


def test_shipped_recipes_load():
    root = Path(__file__).resolve().parents[2] / "configs" / "dataset"
    paper, envelope = load_recipe(root / "paper.yaml"), load_recipe(root / "envelope.yaml")
    assert paper.poses.step_m == 0.005 and paper.poses.step_deg == 0.5 and paper.poses.limit == 360_000
    assert envelope.configurations.u_offset_m == (-0.25, 0.25) and envelope.poses.min_cable_m == 0.05


def test_a_build_whose_field_logs_all_land_in_train_says_so_and_records_it(tmp_path, field_logs):
    """Two field runs, each whole in one split, both in train: the build notes that validation and test hold none."""
    store = tmp_path / "store"
    built = pipeline(
        "build-dataset",
        write_recipe(tmp_path),
        "--no-synthetic",
        "--log",
        field_logs["walk"],
        "--log",
        field_logs["zigzag"],
        "--store",
        store,
    )
    assert built.returncode == 0, built.stderr
    manifest = json.loads((store / built.stdout.strip() / "manifest.json").read_text())
    assert manifest["counts"]["field"]["validation"] == manifest["counts"]["field"]["test"] == 0
    [note] = manifest["notes"]
    assert note.startswith("no field rows in validation and test: each log lands whole in one split")
    assert f"train ({manifest['counts']['field']['train']:,} rows)" in note
    assert f"note: {note}" in " ".join(built.stderr.split())
