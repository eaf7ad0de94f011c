"""Shared fixtures: the published robot and random samples around its configuration."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kinematics.robot import Robot
from kinematics.workspace import random_poses

ROOT = Path(__file__).resolve().parent.parent
PAPER_YAML = ROOT / "configs" / "robot" / "paper-table3.yaml"


@pytest.fixture(autouse=True)
def data_home(tmp_path_factory, monkeypatch) -> Path:
    """A data home of the test's own ($CABLESQUAD_HOME, inherited by CLI subprocesses), so no test
    writes into ~/.local/share or the checkout; beside tmp_path, so tests that watch tmp_path see only their own files."""
    home = tmp_path_factory.mktemp("cablesquad-home")
    monkeypatch.setenv("CABLESQUAD_HOME", str(home))
    return home


@pytest.fixture(autouse=True, scope="module")
def no_recorder_left_running():
    """A failing test must not leave a `recorder record` subprocess behind."""
    from tests.recorder.helpers import RecorderProcess

    yield
    for recorder in RecorderProcess.running:
        if recorder.process.poll() is None:
            recorder.process.kill()
            recorder.process.communicate(timeout=30)
    RecorderProcess.running.clear()


@pytest.fixture(scope="session")
def robot() -> Robot:
    return Robot.from_yaml(PAPER_YAML)


def random_configs(robot: Robot, n: int, rng: np.random.Generator) -> np.ndarray:
    """Configurations around the published one, as the squad sees while it climbs: each u_i
    within 0.25 m of it, alpha 28..38 deg, beta 40..50 deg."""
    nominal = robot.nominal_configuration()
    u = np.clip(nominal[:4] + rng.uniform(-0.25, 0.25, (n, 4)), 0.0, None)
    alpha = np.radians(rng.uniform(28.0, 38.0, n))
    beta = np.radians(rng.uniform(40.0, 50.0, n))
    return np.column_stack([u, alpha, beta])


def random_samples(robot: Robot, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n (poses, configs) pairs, each pose uniform in its configuration's WCW, cables >= 5 cm."""
    rng = np.random.default_rng(seed)
    configs = random_configs(robot, n, rng)
    return random_poses(robot, configs, seed=rng, min_cable_m=0.05), configs


def perturb(poses: np.ndarray, rng: np.random.Generator, metres: float = 0.02, degrees: float = 5.0) -> np.ndarray:
    """Initial guesses within `metres` and `degrees` of each pose."""
    n = len(poses)
    return poses + np.column_stack([rng.uniform(-metres, metres, (n, 2)), np.radians(rng.uniform(-degrees, degrees, n))])


@pytest.fixture(scope="session")
def small_store(tmp_path_factory) -> tuple[Path, str]:
    """A store holding one small dataset: 40 configurations x 100 poses around the published one."""
    from pipeline.recipe import load_recipe
    from pipeline.store import BuildOptions, Store
    from tests.pipeline.helpers import write_recipe

    folder = tmp_path_factory.mktemp("training-data")
    recipe = write_recipe(folder, "small", poses__per_configuration=100)
    manifest, _ = Store(folder / "store").build(load_recipe(recipe), BuildOptions(workers=1))
    return folder / "store", manifest["id"]


@pytest.fixture(scope="session")
def trained(small_store, tmp_path_factory) -> dict:
    """One `training fit` run: its registry, version and output."""
    from tests.training.helpers import training, write_train_config

    store, dataset = small_store
    folder = tmp_path_factory.mktemp("trained")
    config = write_train_config(folder)
    done = training(
        "fit",
        "--dataset",
        dataset[:10],
        "--config",
        config,
        "--store",
        store,
        "--registry",
        folder / "models",
        "--logs",
        folder / "logs",
        "--no-progress",
        "--robot",
        PAPER_YAML,
    )
    assert done.returncode == 0, done.stderr
    return {
        "registry": folder / "models",
        "version": done.stdout.split()[-1],
        "config": config,
        "stderr": done.stderr,
        "logs": folder / "logs",
        "store": store,
        "dataset": dataset,
    }
