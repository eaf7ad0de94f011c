"""`training fit`: train the pose network on a dataset version and register the artifact.

The metrics in the model card are measured on the exported artifact through the numpy
runtime, i.e. on exactly what a control computer will run.
"""

from __future__ import annotations

import datetime
import logging
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.callbacks import Timer
from safetensors.torch import load_file

from cablesquad.errors import UserError
from kinematics.accuracy import evaluate_estimator
from kinematics.cascade import CascadeEstimator
from kinematics.network import PoseNetwork
from kinematics.robot import Robot
from pipeline.arrays import require_robot
from pipeline.store import Store
from training.artifact import WEIGHTS, write_artifact, write_card
from training.config import TrainConfig
from training.data import DatasetModule, sample_weights
from training.model import PoseRegressor, standardised_mse
from training.registry import WritableRegistry


@dataclass(frozen=True)
class Trained:
    """A trained network with what its card needs, before export."""

    module: PoseRegressor
    data: DatasetModule
    robot: Robot
    card: dict
    epochs: int


@dataclass(frozen=True)
class FitResult:
    version: str
    new: bool
    folder: Path
    metrics: dict
    epochs: int
    seconds: float
    training: dict  # the card's `training` section: epochs, max_epochs, why it stopped, weights and losses


def train(
    config: TrainConfig,
    robot: Robot,
    store_dir: Path,
    dataset: str,
    *,
    log_dir: Path,
    progress: bool = True,
    init_from: Path | None = None,
) -> Trained | None:
    """Seeded Lightning fit on the dataset's train split; None on the non-zero ranks of DDP."""
    started = time.perf_counter()
    _quiet_lightning()
    L.seed_everything(config.seed, workers=True, verbose=False)
    require_robot(Store(store_dir), dataset, robot.content_hash, repr(robot.config.name))  # before the data is read
    data = DatasetModule(store_dir, dataset, config.optim.batch_size, config.seed)
    module = PoseRegressor(config.model, config.optim)
    module.net.set_statistics(data.train.q, data.train.poses)
    if init_from is not None:
        module.net.load_state_dict(_fine_tune_start(init_from, module, robot))
    cap = config.trainer.max_minutes
    timer = Timer(duration=datetime.timedelta(minutes=cap), interval="step") if cap else None  # Lightning's `max_time`
    trainer = L.Trainer(**_trainer_options(config, log_dir, progress), callbacks=[timer] if timer else [])
    trainer.fit(module, datamodule=data)
    if not trainer.is_global_zero:
        return None
    module.net.eval()
    weights = sample_weights(data.train)
    card = {
        "robot": {"name": robot.config.name, "content_hash": robot.content_hash},
        "dataset": {"id": data.dataset, "recipe": data.store.manifest(data.dataset)["recipe"]["name"]},
        "config": config.to_dict(),
        "metrics": {},
        "envelope": {"low": data.train.q.min(axis=0).tolist(), "high": data.train.q.max(axis=0).tolist()},
        "training": {
            "epochs": trainer.current_epoch,
            "max_epochs": config.trainer.max_epochs,
            "stopped": _stop_reason(trainer, config, timer),
            "seconds": round(time.perf_counter() - started, 1),
            "fine_tuned_from": init_from.name if init_from else None,
            "sample_weights": {"min": float(weights.min()), "max": float(weights.max()), "mean": data.weight_scale},
            "loss": {name: _split_loss(module, data, name) for name in ("train", "validation")},
        },
    }
    return Trained(module, data, robot, card, trainer.current_epoch)


def _stop_reason(trainer: L.Trainer, config: TrainConfig, timer: Timer | None) -> str:
    """Why the fit ended (training/stopping.py): `max_epochs` (every epoch ran), `max_minutes` (the wall-clock cap
    stopped it first: the result then depends on the machine's speed and load), or `other`."""
    if trainer.current_epoch >= config.trainer.max_epochs:
        return "max_epochs"
    if timer is not None and timer.time_elapsed() >= config.trainer.max_minutes * 60:
        return "max_minutes"
    return "other"


def _split_loss(module: PoseRegressor, data: DatasetModule, split: str) -> dict[str, float]:
    """The trained network's standardised MSE on a split, plain and weighted by the training weights."""
    samples = data.splits[split]
    with torch.no_grad():
        predicted = module.net(torch.as_tensor(samples.q, dtype=torch.float32)).double().numpy()
    scale = module.net.output_std.double().numpy()
    return standardised_mse(predicted, samples.poses, sample_weights(samples), scale)


def export(trained: Trained, folder: Path) -> tuple[str, dict]:
    """Write the weights into `folder`, measure them through the numpy runtime on every split, and write the card
    once, metrics included; returns the version and the metrics."""
    card = write_artifact(folder, trained.module.net, trained.card)
    estimator = CascadeEstimator(trained.robot, PoseNetwork(folder, card=card))
    metrics = {
        name: evaluate_estimator(estimator, s.q, s.poses, cascade=name != "train") for name, s in trained.data.splits.items()
    }
    _check_finite(metrics)
    write_card(folder, card | {"metrics": metrics})
    return card["version"], metrics


def fit(
    config: TrainConfig,
    robot: Robot,
    store_dir: Path,
    dataset: str,
    registry: WritableRegistry,
    *,
    log_dir: Path,
    progress: bool = True,
    init_from: Path | None = None,
) -> FitResult | None:
    """Train, export, measure and register; None on the non-zero ranks of a DDP run."""
    started = time.perf_counter()
    trained = train(config, robot, store_dir, dataset, log_dir=log_dir, progress=progress, init_from=init_from)
    if trained is None:
        return None
    metrics: dict = {}

    def write(folder: Path) -> str:
        version, measured = export(trained, folder)
        metrics.update(measured)
        return version

    with registry.locked():
        version, new = registry.add(write)
    seconds = time.perf_counter() - started
    return FitResult(version, new, registry.resolve(version), metrics, trained.epochs, seconds, trained.card["training"])


def _check_finite(metrics: dict) -> None:
    for split, values in metrics.items():
        if values["nonfinite_predictions"]:
            raise UserError(f"the trained network gives non-finite predictions on the {split} split; nothing registered")


def _quiet_lightning() -> None:
    """Drop Lightning's advertisement and a deprecation inside Lightning itself: noise a crew cannot act on."""
    logging.getLogger("lightning.pytorch.utilities.rank_zero").addFilter(lambda record: "litlogger" not in record.getMessage())
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")


def _trainer_options(config: TrainConfig, log_dir: Path, progress: bool) -> dict:
    """Everything but the callbacks: the time cap is a `Timer` that `train` keeps, to tell why the fit stopped."""
    t = config.trainer
    options = {
        "max_epochs": t.max_epochs,
        "accelerator": t.accelerator,
        "devices": t.devices,
        "num_nodes": t.num_nodes,
        "strategy": t.strategy,
        "logger": _logger(t.logger, log_dir, config.name),
        "enable_progress_bar": progress,
        "enable_model_summary": progress,
        "enable_checkpointing": False,
        "deterministic": True,
        "use_distributed_sampler": False,
        "num_sanity_val_steps": 0,
        "log_every_n_steps": 50,
    }
    return options


def _logger(kind: str, log_dir: Path, name: str):
    if kind == "none":
        return False
    if kind == "csv":
        return L.pytorch.loggers.CSVLogger(log_dir, name=name)
    package = {"tensorboard": "tensorboard", "mlflow": "mlflow"}[kind]
    try:
        __import__(package)
    except ImportError:
        raise UserError(f"logger {kind!r} needs the {package!r} package: .venv/bin/pip install {package}") from None
    if kind == "tensorboard":
        return L.pytorch.loggers.TensorBoardLogger(log_dir, name=name)
    return L.pytorch.loggers.MLFlowLogger(experiment_name=name, tracking_uri=f"file:{log_dir / 'mlruns'}")


def _fine_tune_start(folder: Path, module: PoseRegressor, robot: Robot) -> dict[str, torch.Tensor]:
    """The champion's weights and normalisation as the starting point (its statistics are
    kept, so the weights mean what they meant); refused when the architectures or robots differ."""
    if PoseNetwork(folder).robot_hash != robot.content_hash:  # verifies format and hashes before the weights are read
        raise UserError(
            f"cannot fine-tune from {folder.name}: it was trained for another robot config than "
            f"{robot.config.name!r} ({robot.content_hash[:12]})"
        )
    state = load_file(folder / WEIGHTS)
    own = module.net.export_state()
    if set(state) != set(own) or any(state[k].shape != own[k].shape for k in own) or module.net.input_norm is not None:
        raise UserError(
            f"cannot fine-tune from {folder.name}: its architecture differs from the config's "
            "(or the config uses batch normalisation, which the artifact has folded away)"
        )
    return state
