"""Training configs (`configs/train/*.yaml`): the network, the optimiser, the schedule and the
trainer, read through the project's strict YAML loader so a typo is refused, not ignored."""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass
from pathlib import Path

from kinematics import yamlconfig as cfg
from kinematics.yamlconfig import load_yaml

ACTIVATIONS = ("sigmoid", "tanh", "silu", "gelu")
NORMALISATIONS = ("standard", "batchnorm")
LOSSES = ("mse", "half_sse")
SCHEDULES = ("constant", "onecycle", "cosine")
LOGGERS = ("csv", "tensorboard", "mlflow", "none")
MAX_PARAMETERS = 10_000_000  # 57 times the published network (175,171); a control loop needs far less
MAX_BATCH = 1 << 20
MAX_EPOCHS = 1_000_000
MAX_PROCESSES = 1024  # devices per node, and nodes
MAX_WIDTH = 65536


def _small_enough(hidden: tuple[int, ...]) -> str | None:
    """Widths in range, and a network small enough to train and to run in a control loop."""
    if not hidden or min(hidden) < 1 or max(hidden) > MAX_WIDTH:
        return f"expected a non-empty list of widths in 1..{MAX_WIDTH}, got {list(hidden)}"
    widths = [10, *hidden, 3]
    parameters = sum((a + 1) * b for a, b in itertools.pairwise(widths))
    if parameters > MAX_PARAMETERS:
        return f"{list(hidden)} makes {parameters:,} parameters, at most {MAX_PARAMETERS:,}"
    return None


@dataclass(frozen=True)
class ModelConfig:
    """The MLP: hidden widths, activation, and how inputs are normalised (`batchnorm` as
    published, `standard`: fixed training-set statistics only)."""

    hidden: tuple[int, ...] = cfg.int_list(check=_small_enough)
    activation: str = cfg.choice(*ACTIVATIONS)
    normalisation: str = cfg.choice(*NORMALISATIONS)
    bias_init: float = cfg.number()


@dataclass(frozen=True)
class OptimConfig:
    """Adam with L2 weight decay; `loss` is `mse` or the published 1/2 sum of squared errors."""

    lr: float = cfg.number(positive=True)
    weight_decay: float = cfg.number(minimum=0.0)
    batch_size: int = cfg.count(maximum=MAX_BATCH)
    loss: str = cfg.choice(*LOSSES)
    schedule: str = cfg.choice(*SCHEDULES)


@dataclass(frozen=True)
class TrainerConfig:
    """How long and where: epochs, an optional wall-clock cap, devices and strategy."""

    max_epochs: int = cfg.count(maximum=MAX_EPOCHS)
    max_minutes: float = cfg.number(minimum=0.0, expected="0 (no cap) or a positive number of minutes")
    accelerator: str = cfg.choice("cpu", "gpu", "auto")
    devices: int = cfg.count(maximum=MAX_PROCESSES)
    num_nodes: int = cfg.count(maximum=MAX_PROCESSES)
    strategy: str = cfg.choice("auto", "ddp", "ddp_spawn")
    logger: str = cfg.choice(*LOGGERS)


@dataclass(frozen=True)
class TrainConfig:
    name: str = cfg.string()
    seed: int = cfg.count(minimum=0)
    model: ModelConfig = cfg.section(ModelConfig)
    optim: OptimConfig = cfg.section(OptimConfig)
    trainer: TrainerConfig = cfg.section(TrainerConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    def with_trainer(self, **changes) -> TrainConfig:
        """A copy with trainer fields replaced (command-line overrides)."""
        trainer = asdict(self.trainer) | {k: v for k, v in changes.items() if v is not None}
        return TrainConfig(self.name, self.seed, self.model, self.optim, TrainerConfig(**trainer))


def load_train_config(path: str | Path) -> TrainConfig:
    """Read and validate a training config."""
    return cfg.read(TrainConfig, load_yaml(path))
