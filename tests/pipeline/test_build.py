"""Building dataset versions: synthetic and field samples, splits, ids, the store's guarantees."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

from kinematics.robot import Robot
from pipeline.recipe import load_recipe
from pipeline.sources import SourceError
from pipeline.store import BuildOptions, Store, StoreError
from pipeline.synthetic import EmptyWorkspace
from tests.conftest import PAPER_YAML
from tests.pipeline.helpers import as_format_1, write_recipe

BIN = __import__("pathlib").Path(sys.executable).parent


def columns(table, names):
    return np.column_stack([table.column(n).to_numpy() for n in names])


def test_synthetic_samples_are_exact_ik_inside_the_workspace(tmp_path):
    recipe = load_recipe(write_recipe(tmp_path))
    manifest, new = Store(tmp_path / "store").build(recipe, BuildOptions(workers=2))
    assert new and manifest["rows"] == 40 * 25
    table = Store(tmp_path / "store").table(manifest["id"])
    robot = Robot.from_yaml(PAPER_YAML)
    q = columns(table, ("u1", "u2", "u3", "u4", "alpha", "beta"))
    poses = columns(table, ("x", "y", "phi"))
    lengths = columns(table, ("l1", "l2", "l3", "l4"))
    assert np.array_equal(lengths, robot.inverse(poses, q))
    assert np.all(robot.in_workspace(poses, q, min_tension_factor=0.05, min_cable_m=0.05))
    assert np.all(np.abs(q[:, :4] - robot.nominal_configuration()[:4]) <= 0.25 + 1e-12)
    assert np.all((np.degrees(q[:, 4]) >= 28) & (np.degrees(q[:, 4]) <= 38))
    # No configuration straddles two splits, and the splits hold 8:1:1 of the configurations.
    groups = {}
    for group, split in zip(table.column("group").to_pylist(), table.column("split").to_pylist()):
        groups.setdefault(group, set()).add(split)
    assert all(len(s) == 1 for s in groups.values()) and len(groups) == 40
    assert manifest["counts"]["synthetic"] == {"train": 800, "validation": 100, "test": 100}


def test_same_inputs_same_id_bit_for_bit_and_seed_changes_it(tmp_path):
    path = write_recipe(tmp_path)
    first, _ = Store(tmp_path / "a").build(load_recipe(path), BuildOptions(workers=1))
    second, new = Store(tmp_path / "b").build(load_recipe(path), BuildOptions(workers=2))
    assert first["id"] == second["id"] and [s["sha256"] for s in first["shards"]] == [s["sha256"] for s in second["shards"]]
    again, new = Store(tmp_path / "a").build(load_recipe(path), BuildOptions())
    assert not new and again["id"] == first["id"]
    other, _ = Store(tmp_path / "a").build(load_recipe(write_recipe(tmp_path, "seeded", seed=1)), BuildOptions())
    assert other["id"] != first["id"]
    assert len(Store(tmp_path / "a").versions()) == 2


def test_grid_recipe_matches_its_lattice_and_splits_per_sample(tmp_path):
    path = write_recipe(
        tmp_path,
        "grid",
        configurations={"kind": "nominal"},
        poses={"kind": "grid", "step_m": 0.04, "step_deg": 10.0, "min_tension_factor": 0.0, "min_cable_m": 0.0, "limit": 300},
        split={"fractions": [0.8, 0.1, 0.1], "group": "sample"},
    )
    manifest, _ = Store(tmp_path / "s").build(load_recipe(path), BuildOptions())
    assert manifest["rows"] == 300 and manifest["counts"]["synthetic"] == {"train": 240, "validation": 30, "test": 30}
    poses = columns(Store(tmp_path / "s").table(manifest["id"]), ("x", "y"))
    assert np.allclose(poses / 0.04, np.round(poses / 0.04), atol=1e-9)


def test_a_version_of_format_1_reads_its_val_split_as_validation(tmp_path):
    store = Store(tmp_path / "s")
    manifest, _ = store.build(load_recipe(write_recipe(tmp_path)), BuildOptions(workers=1))
    assert manifest["format"] == "cablesquad-dataset/2" and set(store.table(manifest["id"]).column("split").to_pylist()) == {
        "train",
        "validation",
        "test",
    }
    as_format_1(tmp_path / "s" / manifest["id"])
    old = store.manifest(manifest["id"])
    assert old["format"] == "cablesquad-dataset/1" and old["counts"] == manifest["counts"]
    assert store.table(manifest["id"], "validation").num_rows == manifest["counts"]["synthetic"]["validation"] == 100
    assert store.table(manifest["id"], "test").num_rows == 100


def test_field_logs_become_samples_one_run_per_split(tmp_path, field_logs):
    recipe = load_recipe(write_recipe(tmp_path))
    options = BuildOptions(
        logs=(field_logs["walk"], field_logs["zigzag"], field_logs["untracked"]), synthetic=False, field_weight=2.0
    )
    manifest, _ = Store(tmp_path / "s").build(recipe, options)
    skipped = [i for i in manifest["inputs"] if i.get("skipped")]
    assert [i["path"] for i in skipped] == [str(field_logs["untracked"])] and "no reference pose" in skipped[0]["skipped"]
    table = Store(tmp_path / "s").table(manifest["id"])
    assert set(table.column("source").to_pylist()) == {"field"}
    assert set(table.column("weight").to_pylist()) == {2.0}
    robot = Robot.from_yaml(PAPER_YAML)
    q = columns(table, ("u1", "u2", "u3", "u4", "alpha", "beta"))
    poses = columns(table, ("x", "y", "phi"))
    lengths = columns(table, ("l1", "l2", "l3", "l4"))
    # Lengths paired with the poses of another run would be centimetres off (the timing bound: the test below).
    assert np.max(np.abs(lengths - robot.inverse(poses, q))) < 0.01
    per_run = {}
    for group, split in zip(table.column("group").to_pylist(), table.column("split").to_pylist()):
        per_run.setdefault(group, set()).add(split)
    assert len(per_run) == 2 and all(len(s) == 1 for s in per_run.values())
    assert np.all(np.diff(table.column("time_ns").to_numpy()[:10]) > 0)


@pytest.mark.xfail(
    strict=False,
    reason="sensitive to the test process's timing: in the full suite (2 of 2 fresh-clone runs on 2026-12-16) the "
    "error reached 1.6 mm though 0.4 mm alone; the bound is not yet derived from the recorder's clock-offset estimates",
)
def test_field_samples_agree_with_the_reference_within_the_clock_alignment(tmp_path, field_logs):
    """Clean runs: measured lengths agree with IK of the reference pose to quantisation (1e-5 m)
    plus the motion within a clock-offset estimate's error (a few ms at a few cm/s)."""
    options = BuildOptions(logs=(field_logs["walk"], field_logs["zigzag"]), synthetic=False)
    manifest, _ = Store(tmp_path / "s").build(load_recipe(write_recipe(tmp_path)), options)
    table = Store(tmp_path / "s").table(manifest["id"])
    q = columns(table, ("u1", "u2", "u3", "u4", "alpha", "beta"))
    poses, lengths = columns(table, ("x", "y", "phi")), columns(table, ("l1", "l2", "l3", "l4"))
    assert np.max(np.abs(lengths - Robot.from_yaml(PAPER_YAML).inverse(poses, q))) < 5e-4


def test_bad_inputs_are_refused_and_leave_no_partial_version(tmp_path, field_logs):
    store = Store(tmp_path / "s")
    recipe = load_recipe(write_recipe(tmp_path))
    nan_rows = tmp_path / "nan.txt"
    nan_rows.write_text("1 2 3 4 5 6 7 8 9 10 11 12 13\n1 2 3 nan 5 6 7 8 9 10 11 12 13\n")
    with pytest.raises(SourceError, match=r"line 2, column 4 \(l4\): nan is not a finite number"):
        store.build(recipe, BuildOptions(paper_files=(nan_rows,)))
    assert [p.name for p in (tmp_path / "s").iterdir()] == [".cablesquad-store"]
    other = tmp_path / "other-robot.yaml"
    other.write_text(PAPER_YAML.read_text().replace("platform_mass_kg: 2.0", "platform_mass_kg: 3.0"))
    with pytest.raises(SourceError, match="recorded with robot config"):
        store.build(load_recipe(write_recipe(tmp_path, "other", robot=str(other))), BuildOptions(logs=(field_logs["walk"],)))
    empty = write_recipe(tmp_path, "empty", poses__min_tension_factor=0.9999)
    with pytest.raises(EmptyWorkspace, match="workspace may be empty"):
        store.build(load_recipe(empty), BuildOptions(workers=1))
    assert [p.name for p in (tmp_path / "s").iterdir()] == [".cablesquad-store"]
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "file.txt").write_text("x")
    with pytest.raises(StoreError, match="is not a dataset store"):
        Store(tmp_path / "junk")
    with pytest.raises(StoreError, match="no dataset 'abc'"):
        store.manifest("abc")
    with pytest.raises(StoreError, match="not a dataset id"):
        store.manifest("../etc")


def test_a_damaged_log_is_used_with_a_warning_or_refused_when_strict(tmp_path, field_logs):
    cut = tmp_path / "cut.mcap"
    data = field_logs["walk"].read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.8)])
    recipe = load_recipe(write_recipe(tmp_path))
    with pytest.raises(SourceError, match="refused with --strict"):
        Store(tmp_path / "s").build(recipe, BuildOptions(logs=(cut,), synthetic=False, strict=True))
    manifest, _ = Store(tmp_path / "s").build(recipe, BuildOptions(logs=(cut,), synthetic=False))
    assert manifest["inputs"][0]["damaged"] and manifest["rows"] > 10


def test_two_builds_at_once_give_one_valid_version(tmp_path):
    path = write_recipe(tmp_path)
    command = [str(BIN / "pipeline"), "build-dataset", str(path), "--store", str(tmp_path / "s"), "--workers", "1"]
    runs = [subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outputs = [r.communicate(timeout=120) for r in runs]
    assert all(r.returncode == 0 for r in runs), outputs
    ids = {out.strip() for out, _ in outputs}
    assert len(ids) == 1
    folders = [p for p in (tmp_path / "s").iterdir() if p.is_dir()]
    assert [p.name for p in folders] == list(ids)
    manifest = json.loads((folders[0] / "manifest.json").read_text())
    assert sum(pq.read_metadata(folders[0] / s["file"]).num_rows for s in manifest["shards"]) == manifest["rows"]


def test_a_build_killed_halfway_leaves_the_store_as_it_was(tmp_path):
    """kill -9 during synthetic generation: the versions already there are untouched and still
    verify, no new one appears, and the next build clears what the killed one left."""
    store = tmp_path / "s"
    first = Store(store).build(load_recipe(write_recipe(tmp_path, "first")), BuildOptions(workers=1))[0]["id"]
    big = write_recipe(tmp_path, "big", configurations__count=400, poses__per_configuration=200)
    build = subprocess.Popen(
        [str(BIN / "pipeline"), "build-dataset", str(big), "--store", str(store), "--workers", "1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while not any(store.glob(".staging-*/synthetic-*.parquet")) and time.monotonic() < deadline:
        time.sleep(0.05)  # kill it once it has written part of its data
    build.kill()
    build.communicate(timeout=30)
    assert any(store.glob(".staging-*/synthetic-*.parquet")), "the build was not caught halfway"
    assert [v["id"] for v in Store(store).versions()] == [first]
    assert Store(store).table(first).num_rows == Store(store).manifest(first)["rows"]  # shards still match their hashes
    Store(store).build(load_recipe(write_recipe(tmp_path, "again")), BuildOptions(workers=1))
    assert not list(store.glob(".staging-*"))
