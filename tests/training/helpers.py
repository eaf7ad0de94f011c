"""A small dataset, a small training config and a registry for the training tests."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pipeline.recipe import load_recipe
from pipeline.store import BuildOptions, Store
from tests.conftest import PAPER_YAML
from tests.pipeline.conftest import write_recipe

BIN = Path(sys.executable).parent
SMALL_TRAIN = {
    "name": "small", "seed": 0,
    "model": {"hidden": [32, 32], "activation": "silu", "normalisation": "standard", "bias_init": 0.1},
    "optim": {"lr": 5e-3, "weight_decay": 0.0, "batch_size": 256, "loss": "mse", "schedule": "onecycle"},
    "trainer": {"max_epochs": 20, "max_minutes": 0, "accelerator": "cpu", "devices": 1, "num_nodes": 1,
                "strategy": "auto", "logger": "csv"},
}


def write_train_config(folder: Path, name: str = "small", **changes) -> Path:
    """SMALL_TRAIN with `section__field=value` changes."""
    config = {k: dict(v) if isinstance(v, dict) else v for k, v in SMALL_TRAIN.items()}
    for key, value in changes.items():
        section, _, field = key.partition("__")
        config[section][field] = value
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def training(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """The `training` console command in a subprocess."""
    return subprocess.run([str(BIN / "training"), *map(str, args)], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="session")
def small_store(tmp_path_factory) -> tuple[Path, str]:
    """A store holding one small dataset: 40 configurations x 100 poses around the published one."""
    folder = tmp_path_factory.mktemp("training-data")
    recipe = write_recipe(folder, "small", poses__per_configuration=100)
    manifest, _ = Store(folder / "store").build(load_recipe(recipe), BuildOptions(workers=1))
    return folder / "store", manifest["id"]


@pytest.fixture(scope="session")
def trained(small_store, tmp_path_factory) -> dict:
    """One `training fit` run: its registry, version and output."""
    store, dataset = small_store
    folder = tmp_path_factory.mktemp("trained")
    config = write_train_config(folder)
    done = training("fit", "--dataset", dataset[:10], "--config", config, "--store", store, "--registry", folder / "models",
                    "--logs", folder / "logs", "--no-progress", "--robot", PAPER_YAML)
    assert done.returncode == 0, done.stderr
    return {"registry": folder / "models", "version": done.stdout.split()[-1], "config": config, "stderr": done.stderr,
            "logs": folder / "logs", "store": store, "dataset": dataset}
