"""Every command that writes, against a full disk, a nearly full one (room for the checks made before a job, not for its
result) and a read-only folder: exit 1 with one line naming the folder and the problem, no traceback, nothing partial
left and nothing that was there changed. The disk is a real 3 MB tmpfs (mounting needs root, as in CI and the dev VM)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cablesquad.errors import UserError
from kinematics.robot import Robot
from pipeline.recipe import load_recipe
from pipeline.sources import to_paper_text
from pipeline.store import BuildOptions, Store
from testkit import quick_model
from tests.conftest import PAPER_YAML
from tests.pipeline.helpers import record_run, write_recipe
from tests.training.helpers import add_quick_version, write_train_config
from training.artifact import write_artifact
from training.config import load_train_config
from training.model import PoseNet
from training.registry import WritableRegistry

BIN = Path(sys.executable).parent
FULL = "no space left on device: {}"
READ_ONLY = "cannot write to {}: read-only file system"
NEARLY_FULL_BYTES = 48 * 1024


class Disk:
    """A mounted tmpfs of 3 MB: filled up, or remounted read-only, once the test has put its files there."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def fill(self, leave: int = 0) -> None:
        """Write a filler file until the disk is full, then give back `leave` bytes."""
        with open(self.root / "filler", "wb", buffering=0) as filler:
            try:
                while filler.write(b"\0" * 4096):
                    pass
            except OSError:
                pass
        if leave:
            os.truncate(self.root / "filler", max(0, (self.root / "filler").stat().st_size - leave))

    def read_only(self) -> None:
        subprocess.run(["mount", "-o", "remount,ro", str(self.root)], check=True)

    def snapshot(self) -> dict[str, str]:
        """Every file and folder on the disk (hidden ones too), files by their sha256."""
        found = {}
        for folder, names, files in os.walk(self.root):
            for name in names:
                found[os.path.relpath(os.path.join(folder, name), self.root)] = "folder"
            for name in files:
                path = Path(folder, name)
                found[os.path.relpath(path, self.root)] = hashlib.sha256(path.read_bytes()).hexdigest()
        return found


@pytest.fixture
def disk(tmp_path):
    """A 3 MB tmpfs mounted for this test and unmounted after it; skipped where mounting is not permitted."""
    root = tmp_path / "disk"
    root.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(root)], capture_output=True, text=True)
    if mounted.returncode:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {mounted.stderr.strip()}")
    yield Disk(root)
    subprocess.run(["umount", str(root)], check=True)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> tuple[Path, str]:
    """A store with one dataset of 1,000 samples."""
    folder = tmp_path_factory.mktemp("disk-data")
    manifest, _ = Store(folder / "store").build(load_recipe(write_recipe(folder)), BuildOptions(workers=1))
    return folder / "store", manifest["id"]


@pytest.fixture(scope="module")
def registry(tmp_path_factory) -> tuple[Path, list[str]]:
    """A registry with two small trained versions, the first the champion."""
    root = tmp_path_factory.mktemp("disk-models") / "models"
    versions = [add_quick_version(root, seed) for seed in (0, 1)]
    (root / "aliases.json").write_text(json.dumps({"champion": versions[0]}))
    (root / ".lock").touch()  # as in every registry a fit has written to
    return root, versions


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    return record_run(tmp_path_factory.mktemp("disk-log"), "line", 1.0, 3, tracker=True)


@pytest.fixture(scope="module")
def paper_text(tmp_path_factory) -> Path:
    robot = Robot.from_yaml(PAPER_YAML)
    q, poses = quick_model.nominal_samples(robot, 20, seed=5)
    path = tmp_path_factory.mktemp("disk-paper") / "samples.txt"
    np.savetxt(path, to_paper_text(q[:, 4:], q[:, :4], poses))  # q: four lengths, then the configuration
    return path


def command(name: str, *args) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / name), *map(str, args)], capture_output=True, text=True, timeout=300)


def refused(done: subprocess.CompletedProcess, line: str) -> None:
    """Exit 1 with `line` as the whole error message, no traceback."""
    assert done.returncode == 1, done.stdout + done.stderr
    assert "Traceback" not in done.stderr
    assert f"Error: {line}" in done.stderr.splitlines(), done.stderr


def prepare(disk: Disk, state: str) -> dict[str, str]:
    """Make the disk full, nearly full or read-only; returns what is on it."""
    if state == "read-only":
        disk.read_only()
    else:
        disk.fill(NEARLY_FULL_BYTES if state == "nearly full" else 0)
    return disk.snapshot()


def expected(state: str, path: Path) -> str:
    return (READ_ONLY if state == "read-only" else FULL).format(path)


STATES = ("full", "nearly full", "read-only")


@pytest.mark.parametrize("state", STATES)
def test_build_dataset(disk, store, tmp_path, state):
    shutil.copytree(store[0], disk.root / "store")
    recipe = write_recipe(tmp_path, "other", seed=1)
    before = prepare(disk, state)
    done = command("pipeline", "build-dataset", recipe, "--store", disk.root / "store", "--workers", "1")
    refused(done, expected(state, disk.root / "store"))
    assert disk.snapshot() == before


@pytest.mark.parametrize("state", ("full-paper-txt", "full-csv", "full-parquet", "read-only"))
def test_export(disk, store, state):
    shutil.copytree(store[0], disk.root / "store")
    fmt = state.removeprefix("full-") if state != "read-only" else "csv"
    before = prepare(disk, "read-only" if state == "read-only" else "full")
    out = disk.root / f"out.{fmt}"
    done = command("pipeline", "export", store[1], "--format", fmt, "--store", disk.root / "store", "--out", out)
    refused(done, expected("read-only" if state == "read-only" else "full", out))
    assert disk.snapshot() == before


@pytest.mark.parametrize("state", ("full", "read-only"))
def test_fit_is_refused_before_training(disk, store, registry, tmp_path, state):
    shutil.copytree(registry[0], disk.root / "models")
    before = prepare(disk, state)
    done = command(
        "training", "fit", "--dataset", store[1], "--config", write_train_config(tmp_path), "--store", store[0],
        "--registry", disk.root / "models", "--logs", tmp_path / "logs", "--no-progress",
    )  # fmt: skip
    refused(done, expected(state, disk.root / "models"))
    assert not (tmp_path / "logs").exists(), "trained before finding the registry unwritable"
    assert disk.snapshot() == before


def test_a_registry_that_fills_up_while_training_is_refused_when_the_artifact_is_written(disk, tmp_path):
    registry = WritableRegistry(disk.root / "models")
    config = load_train_config(write_train_config(tmp_path, model__hidden=[256, 256]))  # 2 x 270 kB of weights
    with registry.locked():
        before = prepare(disk, "nearly full")

    def write(folder: Path) -> str:
        return write_artifact(folder, PoseNet(config.model), {})["version"]

    with registry.locked(), pytest.raises(UserError) as refusal:
        registry.add(write)
    assert str(refusal.value) == FULL.format(registry.root)
    assert disk.snapshot() == before


@pytest.mark.parametrize("state", ("full", "read-only"))
def test_promote(disk, registry, state):
    shutil.copytree(registry[0], disk.root / "models")
    before = prepare(disk, state)
    done = command("training", "promote", registry[1][1], "--registry", disk.root / "models")
    refused(done, expected(state, disk.root / "models"))
    assert disk.snapshot() == before


@pytest.mark.parametrize("state", STATES)
def test_replay_run(disk, registry, log, state):
    out = disk.root / "replays" / "last"
    out.mkdir(parents=True)
    (out / "summary.json").write_text("{}")  # a replay's output from before
    before = prepare(disk, state)
    done = command("replay", "run", log, "--registry", registry[0], "--out", out)
    refused(done, expected(state, out if state == "nearly full" else out.parent))
    assert disk.snapshot() == before


@pytest.mark.parametrize("state", STATES)
def test_replay_evaluate(disk, registry, paper_text, state):
    out = disk.root / "evaluation"
    before = prepare(disk, state)
    done = command("replay", "evaluate", "--data", paper_text, "--registry", registry[0], "--out", out)
    refused(done, expected(state, out if state == "nearly full" else disk.root))
    assert disk.snapshot() == before
