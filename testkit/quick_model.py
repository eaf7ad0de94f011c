"""A real pose network in seconds: IK samples of the nominal configuration, a few thousand Adam
steps in plain torch, written as a model artifact (docs/model-artifact.md). For the tests and
the cascade benchmark, which need a trained network without the training package."""

from __future__ import annotations

import datetime
import hashlib
import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn

from kinematics.network import INPUTS, OUTPUTS
from kinematics.robot import Robot
from kinematics.workspace import random_poses

ACTIVATION = {"sigmoid": nn.Sigmoid, "tanh": nn.Tanh, "silu": nn.SiLU, "gelu": nn.GELU}


def nominal_samples(robot: Robot, count: int, seed: int, min_cable_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """q (count, 10) and poses (count, 3), poses uniform in the nominal configuration's workspace."""
    config = robot.nominal_configuration()
    poses = random_poses(robot, config, seed=seed, count=count, min_cable_m=min_cable_m)
    return np.column_stack([robot.inverse(poses, config), np.broadcast_to(config, (count, 6))]), poses


def initial_state(hidden: tuple[int, ...], seed: int = 0) -> dict[str, torch.Tensor]:
    """Xavier weights, biases 0.1 and identity normalisation, as float32 tensors."""
    generator = torch.Generator().manual_seed(seed)
    widths = [len(INPUTS), *hidden, len(OUTPUTS)]
    state = {}
    for i, (a, b) in enumerate(itertools.pairwise(widths)):
        bound = (6.0 / (a + b)) ** 0.5
        state[f"layers.{i}.weight"] = (torch.rand(b, a, generator=generator) * 2 - 1) * bound
        state[f"layers.{i}.bias"] = torch.full((b,), 0.1)
    return state | {
        "input_mean": torch.zeros(len(INPUTS)),
        "input_std": torch.ones(len(INPUTS)),
        "output_mean": torch.zeros(len(OUTPUTS)),
        "output_std": torch.ones(len(OUTPUTS)),
    }


def forward(state: dict[str, torch.Tensor], activation: str, q: torch.Tensor) -> torch.Tensor:
    """The artifact's network in torch, in the dtype of `q` (the reference the numpy reader must match)."""
    act = ACTIVATION[activation]()
    cast = {k: v.to(q.dtype) for k, v in state.items()}
    n = sum(k.endswith(".weight") for k in state)
    h = (q - cast["input_mean"]) / cast["input_std"]
    for i in range(n):
        h = h @ cast[f"layers.{i}.weight"].T + cast[f"layers.{i}.bias"]
        if i < n - 1:
            h = act(h)
    return h * cast["output_std"] + cast["output_mean"]


_TRAINED: dict[tuple, dict[str, torch.Tensor]] = {}


def train(
    robot: Robot,
    hidden: tuple[int, ...] = (64, 64),
    activation: str = "tanh",
    samples: int = 40_000,
    steps: int = 3000,
    batch: int = 2048,
    lr: float = 3e-3,
    seed: int = 0,
) -> dict[str, torch.Tensor]:
    """Adam with a one-cycle schedule on standardised inputs and targets; returns the artifact's
    tensors (not to be modified: a process trains each setting once, so fixtures share it)."""
    key = (robot.content_hash, tuple(hidden), activation, samples, steps, batch, lr, seed)
    if key not in _TRAINED:
        _TRAINED[key] = _train(robot, tuple(hidden), activation, samples, steps, batch, lr, seed)
    return _TRAINED[key]


def _train(robot, hidden, activation, samples, steps, batch, lr, seed) -> dict[str, torch.Tensor]:
    torch.manual_seed(seed)
    q, poses = nominal_samples(robot, samples, seed)
    std = q.std(axis=0)
    stats = {
        "input_mean": q.mean(axis=0),
        "input_std": np.where(std > 1e-12, std, 1.0),
        "output_mean": poses.mean(axis=0),
        "output_std": poses.std(axis=0),
    }
    z = torch.tensor((q - stats["input_mean"]) / stats["input_std"], dtype=torch.float32)
    target = torch.tensor((poses - stats["output_mean"]) / stats["output_std"], dtype=torch.float32)
    params = {k: v.clone().requires_grad_(k.startswith("layers.")) for k, v in initial_state(hidden, seed).items()}
    weights = [v for k, v in params.items() if k.startswith("layers.")]
    optimiser = torch.optim.Adam(weights, lr=lr)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=lr, total_steps=steps)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        rows = torch.randint(0, len(z), (batch,), generator=generator)
        loss = ((forward(params, activation, z[rows]) - target[rows]) ** 2).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
    state = {k: v.detach().clone() for k, v in params.items()}
    return state | {k: torch.tensor(v, dtype=torch.float32) for k, v in stats.items()}


def nominal_envelope(robot: Robot, samples: int = 40_000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The range per input (low, high) of `train`'s samples: the nominal configuration, and the
    lengths its workspace gives."""
    q, _ = nominal_samples(robot, samples, seed)
    return q.min(axis=0), q.max(axis=0)


def write_artifact(
    folder: Path,
    state: dict[str, torch.Tensor],
    activation: str,
    robot: Robot,
    envelope: tuple[np.ndarray, np.ndarray] | None = None,
) -> Path:
    """model.safetensors, model.pth and card.json in `folder` (created), as the contract says;
    the card records the training `envelope` (low, high per input) where one is given."""
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().float().contiguous() for k, v in state.items()}
    save_file(state, folder / "model.safetensors")
    torch.save(state, folder / "model.pth")
    hashes = {name: hashlib.sha256((folder / name).read_bytes()).hexdigest() for name in ("model.safetensors", "model.pth")}
    n = sum(k.endswith(".weight") for k in state)
    card = {
        "format": "cablesquad-model/1",
        "version": hashes["model.safetensors"][:12],
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "code_version": "tests",
        "architecture": {
            "inputs": list(INPUTS),
            "outputs": list(OUTPUTS),
            "hidden": [state[f"layers.{i}.bias"].numel() for i in range(n - 1)],
            "activation": activation,
            "normalisation": "standardise",
        },
        "normalisation": {k: state[k].tolist() for k in ("input_mean", "input_std", "output_mean", "output_std")},
        "robot": {"name": robot.config.name, "content_hash": robot.content_hash},
        "dataset": {"id": "quick-nominal", "recipe": "tests"},
        "config": {},
        "metrics": {},
        "files": hashes,
    }
    if envelope is not None:
        card["envelope"] = {"low": envelope[0].tolist(), "high": envelope[1].tolist()}
    (folder / "card.json").write_text(json.dumps(card, indent=2))
    return folder


def champion_registry(folder: Path, robot: Robot, **training: Any) -> Path:
    """A registry at `folder` whose champion is a tiny network trained in seconds, for the tests that
    only need a model to get past loading one (its poses are poor); `training` (train's options) makes another."""
    options: dict[str, Any] = {"hidden": (16,), "samples": 2000, "steps": 50} | training
    state = train(robot, **options)
    staged = write_artifact(folder / "staged", state, training.get("activation", "tanh"), robot)
    version = json.loads((staged / "card.json").read_text())["version"]
    staged.rename(folder / version)
    (folder / "aliases.json").write_text(json.dumps({"champion": version}))
    return folder
