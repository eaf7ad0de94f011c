"""Ids, names and manifests that try to leave the store or the registry: refused with a clear
message, and nothing outside those folders is read or written."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import yaml

from tests.conftest import PAPER_YAML

BIN = Path(sys.executable).parent


def cli(*args) -> subprocess.CompletedProcess:
    """A console command; tables as wide as they need (rich wraps at 80 columns off a terminal)."""
    return subprocess.run(
        [str(BIN / args[0]), *map(str, args[1:])],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "COLUMNS": "300"},
    )


def refused(done: subprocess.CompletedProcess, words: str) -> None:
    assert done.returncode != 0 and words in done.stderr and "Traceback" not in done.stderr, done.stderr


def tree(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*")}


@pytest.fixture
def copies(small_store, trained, tmp_path) -> dict:
    """A store and a registry of this test's own, inside tmp_path/inside, with a valid Parquet
    shard and a model folder lying just outside them (the bait a traversal would reach)."""
    store, dataset = small_store
    inside = tmp_path / "inside"
    shutil.copytree(store, inside / "store")
    shutil.copytree(trained["registry"], inside / "models")
    version_folder = inside / "store" / dataset
    shard = json.loads((version_folder / "manifest.json").read_text())["shards"][0]
    shutil.copy(version_folder / shard["file"], tmp_path / "outside.parquet")
    shutil.copytree(inside / "models" / trained["version"], tmp_path / "outside-model")
    return {
        "store": inside / "store",
        "registry": inside / "models",
        "dataset": dataset,
        "version": trained["version"],
        "folder": version_folder,
        "outside": tmp_path,
    }


NAMES = ["../store", "../../etc/passwd", "/etc/passwd", "..", "abc/../def"]


def test_ids_with_paths_in_them_are_refused(copies, tmp_path):
    before = tree(tmp_path)
    for name in NAMES:
        refused(cli("pipeline", "show", name, "--store", copies["store"]), "is not a dataset id")
        refused(
            cli("pipeline", "export", name, "--format", "csv", "--out", tmp_path / "x.csv", "--store", copies["store"]),
            "is not a dataset id",
        )
    # The training CLI starts slowly (torch): one hostile name per command.
    refused(cli("training", "show", "../outside-model", "--registry", copies["registry"]), "no version or alias")
    refused(cli("training", "promote", "/etc/passwd", "--registry", copies["registry"]), "no version or alias")
    refused(
        cli(
            "training",
            "evaluate",
            "..",
            "--dataset",
            copies["dataset"],
            "--store",
            copies["store"],
            "--registry",
            copies["registry"],
        ),
        "no version or alias",
    )
    assert tree(tmp_path) == before


HOSTILE_SHARDS = ["../../outside.parquet", "{outside}/outside.parquet", ".hidden.parquet", "x/../../outside.parquet", 7]


@pytest.mark.parametrize("shard", HOSTILE_SHARDS)
def test_a_manifest_pointing_outside_its_folder_is_refused(copies, shard, tmp_path):
    manifest_path = copies["folder"] / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["shards"][0]["file"] = shard.format(outside=copies["outside"]) if isinstance(shard, str) else shard
    manifest_path.write_text(json.dumps(manifest))
    out = tmp_path / "export.csv"
    refused(
        cli("pipeline", "export", copies["dataset"], "--format", "csv", "--out", out, "--store", copies["store"]),
        "is not a Parquet file name in the version folder",
    )
    assert not out.exists()


def test_a_shard_changed_after_the_build_is_refused_by_its_hash(copies, tmp_path):
    manifest = json.loads((copies["folder"] / "manifest.json").read_text())
    shard = copies["folder"] / manifest["shards"][0]["file"]
    pq.write_table(pq.read_table(shard).slice(1), shard)  # one sample quietly removed
    out = tmp_path / "x.csv"
    export = cli("pipeline", "export", copies["dataset"], "--format", "csv", "--out", out, "--store", copies["store"])
    refused(export, "does not match its hash")


def test_aliases_and_cards_naming_paths_are_not_followed(copies):
    (copies["registry"] / "aliases.json").write_text(json.dumps({"champion": "../outside-model"}))
    refused(cli("training", "show", "champion", "--registry", copies["registry"]), "not in the registry")
    card = copies["registry"] / "impostor" / "card.json"
    card.parent.mkdir()
    card.write_text(
        json.dumps(
            {**json.loads((copies["registry"] / copies["version"] / "card.json").read_text()), "version": "../outside-model"}
        )
    )
    listed = cli("training", "list", "--registry", copies["registry"])
    assert listed.returncode == 0 and "outside-model" not in listed.stdout and "impostor" not in listed.stdout


def test_a_recipe_named_like_a_path_builds_inside_the_store_only(tmp_path):
    recipe = {
        "name": "../../escaped",
        "robot": str(PAPER_YAML),
        "seed": 0,
        "configurations": {
            "kind": "random",
            "count": 4,
            "u_offset_m": [-0.25, 0.25],
            "alpha_deg": [28.0, 38.0],
            "beta_deg": [40.0, 50.0],
        },
        "poses": {"kind": "random", "per_configuration": 10, "min_tension_factor": 0.05, "min_cable_m": 0.05},
        "split": {"fractions": [0.8, 0.1, 0.1], "group": "configuration"},
    }
    (tmp_path / "recipes").mkdir()
    path = tmp_path / "recipes" / "recipe.yaml"
    path.write_text(yaml.safe_dump(recipe))
    store = tmp_path / "a" / "b" / "store"
    before = tree(tmp_path)
    built = cli("pipeline", "build-dataset", path, "--store", store, "--workers", "1")
    assert built.returncode == 0, built.stderr
    assert {p for p in tree(tmp_path) - before if store not in p.parents and p != store} == {tmp_path / "a", tmp_path / "a" / "b"}


def test_a_malformed_card_is_listed_as_such_and_the_others_still_are(copies):
    assert "malformed" not in cli("training", "list", "--registry", copies["registry"]).stdout
    bad = copies["registry"] / "badcafe"
    bad.mkdir()
    (bad / "card.json").write_text(json.dumps({"version": "badcafe", "created": 5, "dataset": "x", "metrics": []}))
    listed = cli("training", "list", "--registry", copies["registry"])
    assert listed.returncode == 0 and "Traceback" not in listed.stderr, listed.stderr
    assert "badcafe" in listed.stdout and "malformed card" in listed.stdout
    assert copies["version"] in listed.stdout and "%" in listed.stdout  # the good model keeps its accuracy columns
    refused(cli("training", "show", "badcafe", "--registry", copies["registry"]), "format None is not")


@pytest.mark.parametrize(
    "change",
    [{"id": 5}, {"recipe": 3}, {"rows": "many"}, {"inputs": [{"kind": "log"}]}, {"statistics": {"x": "high"}}, {"id": "0" * 64}],
)
def test_a_malformed_manifest_is_refused_by_field_and_left_out_of_the_listing(copies, change):
    manifest_path = copies["folder"] / "manifest.json"
    manifest_path.write_text(json.dumps({**json.loads(manifest_path.read_text()), **change}))
    refused(cli("pipeline", "show", copies["dataset"], "--store", copies["store"]), "not a valid manifest")
    listed = cli("pipeline", "list", "--store", copies["store"])
    assert listed.returncode == 0 and "left out" in listed.stderr and "Traceback" not in listed.stderr, listed.stderr
