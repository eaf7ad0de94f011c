"""Training on the paper recipe (360k samples): `configs/train/default.yaml` against the
published hyperparameters (`paper.yaml`) given the same wall-clock budget, and the default
config on the envelope recipe. Both CPU cores (training is the one bench that uses them all)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch

from bench.common import Row
from cablesquad.paths import packaged_config
from kinematics.robot import Robot
from pipeline.recipe import load_recipe
from pipeline.store import BuildOptions, Store
from training.config import load_train_config
from training.fit import fit
from training.registry import WritableRegistry

PUBLISHED_VAL_R2 = 0.9431


def run() -> list[Row]:
    torch.set_num_threads(2)
    robot = Robot.from_yaml(packaged_config("robot", "paper-table3"))
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        store = Store(root / "datasets")
        paper, _ = store.build(load_recipe(packaged_config("dataset", "paper")), BuildOptions())
        envelope, _ = store.build(load_recipe(packaged_config("dataset", "envelope")), BuildOptions())
        registry = WritableRegistry(root / "models")

        def train(config_name: str, dataset: str, **trainer):
            config = load_train_config(packaged_config("train", config_name)).with_trainer(logger="none", **trainer)
            return fit(config, robot, store.root, dataset, registry, log_dir=root / "logs", progress=False)

        ours = train("default", paper["id"])
        budget = ours.seconds / 60
        published = train("paper", paper["id"], max_minutes=budget)
        wide = train("default", envelope["id"])
    r2, r2_paper, r2_env = (r.metrics["validation"]["r2"] for r in (ours, published, wide))
    conv, conv_env = ours.metrics["validation"]["cascade_convergence"], wide.metrics["validation"]["cascade_convergence"]
    return [
        Row(
            "training, paper recipe: validation R^2 (default.yaml)",
            f"{r2:.6f} in {ours.seconds / 60:.1f} min ({ours.epochs} epochs); cascade {conv:.2%}",
            f"paper.yaml, same {budget:.1f} min: {r2_paper:.6f} ({published.epochs} epochs); published {PUBLISHED_VAL_R2}",
            (1 - r2_paper) / (1 - r2),
            ">= 0.999 in <= 10 min",
            r2 >= 0.999 and ours.seconds <= 600,
        ),
        Row(
            "training, envelope recipe: validation R^2 (default.yaml)",
            f"{r2_env:.6f} in {wide.seconds / 60:.1f} min ({wide.epochs} epochs); cascade {conv_env:.2%}",
            f"published (one configuration): {PUBLISHED_VAL_R2}",
            (1 - PUBLISHED_VAL_R2) / (1 - r2_env),
            "state what it reaches; cascade 100%",
            conv_env == 1.0,
        ),
    ]
