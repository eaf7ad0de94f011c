"""Registry commands, evaluation, and refusal of bad input with nothing half-written."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from pipeline.recipe import load_recipe
from pipeline.store import BuildOptions, Store
from pipeline.table import file_sha256
from tests.conftest import PAPER_YAML
from tests.pipeline.helpers import as_format_1, write_recipe
from tests.training.helpers import BIN, add_quick_version, training, write_train_config
from training.registry import LOCK, WritableRegistry


def _registry_copy(trained, tmp_path):
    target = tmp_path / "models"
    shutil.copytree(trained["registry"], target)
    return target


def test_list_show_and_promote(trained, tmp_path):
    registry, version = _registry_copy(trained, tmp_path), trained["version"]
    listed = training("list", "--registry", registry)
    assert listed.returncode == 0 and version in listed.stdout
    assert training("show", "champion", "--registry", registry).returncode == 1
    promoted = training("promote", version[:6], "--registry", registry)
    assert promoted.returncode == 0, promoted.stderr
    assert json.loads((registry / "aliases.json").read_text()) == {"champion": version}
    assert json.loads((registry / "history.jsonl").read_text())["version"] == version
    shown = training("show", "champion", "--json", "--registry", registry)
    assert json.loads(shown.stdout)["version"] == version
    assert "champion" in training("list", "--registry", registry).stdout
    assert not list(registry.glob(".aliases.json.*"))


def test_two_promotions_at_once_claim_only_what_happened(tmp_path):
    """Five rounds of two real `training promote` of different versions, both past reading the champion before either
    may take the lock: one succeeds naming the champion it replaced, the other is refused, and the registry agrees."""
    registry = WritableRegistry(tmp_path / "models")
    versions = [add_quick_version(registry.root, seed) for seed in (0, 1, 2)]
    (registry.root / "aliases.json").write_text(json.dumps({"champion": versions[0]}))
    champion = versions[0]
    for _ in range(5):
        with registry.locked():
            started = [_promote(v, registry.root) for v in versions if v != champion]
            _wait_until_waiting_for_the_lock(started, registry.root / LOCK)
        claims, refusals = [], []
        for process in started:
            err = process.communicate(timeout=120)[1]
            assert "Traceback" not in err
            claim = re.search(r"champion is now (\w+) \(was (\w+)\)", err)
            (claims if process.returncode == 0 and claim else refusals).append((claim[2], claim[1]) if claim else err)
        assert len(claims) == 1 and claims[0][0] == champion, claims
        assert len(refusals) == 1 and "champion changed meanwhile" in refusals[0], refusals
        champion = claims[0][1]
        assert json.loads((registry.root / "aliases.json").read_text()) == {"champion": champion}


def _promote(version: str, registry: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [str(BIN / "training"), "promote", version, "--registry", str(registry)], stderr=subprocess.PIPE, text=True
    )


def _wait_until_waiting_for_the_lock(processes: list[subprocess.Popen], lock: Path) -> None:
    """Until each process holds `lock` open (it opens it after reading the champion) or has exited."""
    deadline = time.monotonic() + 120
    while not all(process.poll() is not None or _has_open(process.pid, lock) for process in processes):
        assert time.monotonic() < deadline, "the promotions never reached the registry's lock"
        time.sleep(0.02)


def _has_open(pid: int, path: Path) -> bool:
    try:
        return any(os.readlink(fd) == str(path) for fd in Path(f"/proc/{pid}/fd").iterdir())
    except FileNotFoundError:  # the process (or one of its descriptors) went away meanwhile
        return False


def test_unknown_version_is_refused_with_what_exists(trained):
    done = training("show", "ffff", "--registry", trained["registry"])
    assert done.returncode == 1 and "ffff" in done.stderr and trained["version"] in done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize("name", ["model.safetensors", "model.pth"])
def test_tampered_artifact_is_refused(trained, tmp_path, name):
    registry = _registry_copy(trained, tmp_path)
    path = registry / trained["version"] / name
    data = bytearray(path.read_bytes())
    data[-5] ^= 0xFF
    path.write_bytes(bytes(data))
    done = training("show", trained["version"], "--registry", registry)
    assert done.returncode == 1 and name in done.stderr and "hash" in done.stderr
    assert "Traceback" not in done.stderr


def test_evaluate_on_a_split_and_on_paper_text(trained, tmp_path):
    card = json.loads((trained["registry"] / trained["version"] / "card.json").read_text())
    on_split = training(
        "evaluate",
        trained["version"],
        "--dataset",
        trained["dataset"],
        "--split",
        "test",
        "--json",
        "--store",
        trained["store"],
        "--registry",
        trained["registry"],
    )
    assert on_split.returncode == 0, on_split.stderr
    assert json.loads(on_split.stdout) == card["metrics"]["test"]
    text = tmp_path / "test.txt"
    Store(trained["store"]).export(trained["dataset"], "paper-txt", text, "test")
    on_text = training("evaluate", trained["version"], "--paper-txt", text, "--json", "--registry", trained["registry"])
    assert on_text.returncode == 0, on_text.stderr
    report = json.loads(on_text.stdout)
    assert report["samples"] == card["metrics"]["test"]["samples"]
    assert report["cascade_convergence"] == card["metrics"]["test"]["cascade_convergence"]
    assert report["r2"] == pytest.approx(card["metrics"]["test"]["r2"], abs=1e-9)  # the text keeps 12 significant digits


def _fit(store, dataset, tmp_path, config=None):
    return training(
        "fit",
        "--dataset",
        dataset,
        "--config",
        config or write_train_config(tmp_path),
        "--store",
        store,
        "--registry",
        tmp_path / "models",
        "--logs",
        tmp_path / "logs",
        "--no-progress",
    )


def _refused(done, *words):
    assert done.returncode == 1, done.stdout + done.stderr
    assert "Traceback" not in done.stderr
    for word in words:
        assert word in done.stderr


def test_unknown_dataset_is_refused(small_store, tmp_path):
    _refused(_fit(small_store[0], "abcdef", tmp_path), "no dataset 'abcdef'")
    assert not (tmp_path / "models").exists()


def test_dataset_of_another_robot_is_refused(tmp_path):
    other = yaml.safe_load(PAPER_YAML.read_text())
    other["name"], other["platform_mass_kg"] = "heavier", other["platform_mass_kg"] * 2
    (tmp_path / "heavier.yaml").write_text(yaml.safe_dump(other))
    recipe = write_recipe(tmp_path, "other", robot=str(tmp_path / "heavier.yaml"), configurations__count=4)
    manifest, _ = Store(tmp_path / "store").build(load_recipe(recipe), BuildOptions(workers=1))
    _refused(_fit(tmp_path / "store", manifest["id"], tmp_path), "built for robot 'heavier'", "paper-table3")
    assert not (tmp_path / "models").exists()


def test_empty_split_is_refused(tmp_path):
    recipe = write_recipe(tmp_path, "noval", configurations__count=4, split__fractions=[1.0, 0.0, 0.0])
    manifest, _ = Store(tmp_path / "store").build(load_recipe(recipe), BuildOptions(workers=1))
    _refused(_fit(tmp_path / "store", manifest["id"], tmp_path), "validation split is empty")


def test_fit_finds_the_validation_split_of_a_format_1_dataset(small_store, tmp_path):
    shutil.copytree(small_store[0], tmp_path / "store")
    dataset = small_store[1]
    validation = Store(small_store[0]).manifest(dataset)["counts"]["synthetic"]["validation"]
    as_format_1(tmp_path / "store" / dataset)  # its shards and manifest say `val`
    done = _fit(tmp_path / "store", dataset, tmp_path, write_train_config(tmp_path, trainer__max_epochs=1))
    assert done.returncode == 0, done.stderr
    card = json.loads((tmp_path / "models" / done.stdout.split()[-1] / "card.json").read_text())
    assert card["metrics"]["validation"]["samples"] == validation > 0


def test_nan_in_data_is_refused(small_store, tmp_path):
    shutil.copytree(small_store[0], tmp_path / "store")
    dataset = small_store[1]
    shard = next((tmp_path / "store" / dataset).glob("*.parquet"))
    table = pq.read_table(shard)
    x = table.column("x").to_numpy().copy()
    x[3] = np.nan
    pq.write_table(table.set_column(table.schema.get_field_index("x"), "x", [x]), shard)
    manifest_path = shard.parent / "manifest.json"  # vouched for by its manifest, as a buggy writer would
    manifest = json.loads(manifest_path.read_text())
    next(entry for entry in manifest["shards"] if entry["file"] == shard.name)["sha256"] = file_sha256(shard)
    manifest_path.write_text(json.dumps(manifest))
    _refused(_fit(tmp_path / "store", dataset, tmp_path), "non-finite", "'x'")
    assert not (tmp_path / "models").exists()


def test_config_with_unknown_key_is_refused(small_store, tmp_path):
    config = write_train_config(tmp_path, optim__momentum=0.9)
    _refused(_fit(*small_store, tmp_path, config), "optim.momentum", "unknown key")
    assert not (tmp_path / "models").exists()


def test_a_model_for_another_robot_is_refused_by_evaluate(trained, tmp_path):
    registry = _registry_copy(trained, tmp_path)
    card_path = registry / trained["version"] / "card.json"
    card = json.loads(card_path.read_text())
    card["robot"]["content_hash"] = "f" * 64
    card_path.write_text(json.dumps(card))
    done = training(
        "evaluate", trained["version"], "--dataset", trained["dataset"], "--store", trained["store"], "--registry", registry
    )
    _refused(done, "trained for robot", "paper-table3")
