"""Training configs (`configs/train/*.yaml`): the network, the optimiser, the schedule and the
trainer, read through the project's strict YAML loader so a typo is refused, not ignored."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from kinematics.yamlconfig import Section, load_yaml

ACTIVATIONS = ("sigmoid", "tanh", "silu", "gelu")
NORMALISATIONS = ("standard", "batchnorm")
LOSSES = ("mse", "half_sse")
SCHEDULES = ("constant", "onecycle", "cosine")
LOGGERS = ("csv", "tensorboard", "mlflow", "none")
MAX_PARAMETERS = 10_000_000  # 57 times the published network (175,171); a control loop needs far less
MAX_BATCH = 1 << 20
MAX_EPOCHS = 1_000_000
MAX_PROCESSES = 1024  # devices per node, and nodes


@dataclass(frozen=True)
class ModelConfig:
    """The MLP: hidden widths, activation, and how inputs are normalised (`batchnorm` as
    published, `standard`: fixed training-set statistics only)."""

    hidden: tuple[int, ...]
    activation: str
    normalisation: str
    bias_init: float


@dataclass(frozen=True)
class OptimConfig:
    """Adam with L2 weight decay; `loss` is `mse` or the published 1/2 sum of squared errors."""

    lr: float
    weight_decay: float
    batch_size: int
    loss: str
    schedule: str


@dataclass(frozen=True)
class TrainerConfig:
    """How long and where: epochs, an optional wall-clock cap, devices and strategy."""

    max_epochs: int
    max_minutes: float
    accelerator: str
    devices: int
    num_nodes: int
    strategy: str
    logger: str


@dataclass(frozen=True)
class TrainConfig:
    name: str
    seed: int
    model: ModelConfig
    optim: OptimConfig
    trainer: TrainerConfig

    def to_dict(self) -> dict:
        return asdict(self)

    def with_trainer(self, **changes) -> "TrainConfig":
        """A copy with trainer fields replaced (command-line overrides)."""
        trainer = asdict(self.trainer) | {k: v for k, v in changes.items() if v is not None}
        return TrainConfig(self.name, self.seed, self.model, self.optim, TrainerConfig(**trainer))


def load_train_config(path: str | Path) -> TrainConfig:
    """Read and validate a training config."""
    root = load_yaml(path)
    root.check_keys({"name", "seed", "model", "optim", "trainer"})
    return TrainConfig(root.string("name"), root.count("seed", minimum=0), _model(root.section("model")),
                       _optim(root.section("optim")), _trainer(root.section("trainer")))


def _model(section: Section) -> ModelConfig:
    section.check_keys({"hidden", "activation", "normalisation", "bias_init"})
    hidden = section.int_list("hidden")
    if not hidden or min(hidden) < 1 or max(hidden) > 65536:
        raise section.error("hidden", f"expected a non-empty list of widths in 1..65536, got {hidden}")
    widths = [10, *hidden, 3]
    parameters = sum((a + 1) * b for a, b in zip(widths, widths[1:]))
    if parameters > MAX_PARAMETERS:
        raise section.error("hidden", f"{hidden} makes {parameters:,} parameters, at most {MAX_PARAMETERS:,}")
    return ModelConfig(tuple(hidden), section.choice("activation", ACTIVATIONS),
                       section.choice("normalisation", NORMALISATIONS), section.number("bias_init"))


def _optim(section: Section) -> OptimConfig:
    section.check_keys({"lr", "weight_decay", "batch_size", "loss", "schedule"})
    decay = section.number("weight_decay")
    if decay < 0:
        raise section.error("weight_decay", f"expected a non-negative number, got {decay}")
    return OptimConfig(section.number("lr", positive=True), decay, section.count("batch_size", maximum=MAX_BATCH),
                       section.choice("loss", LOSSES), section.choice("schedule", SCHEDULES))


def _trainer(section: Section) -> TrainerConfig:
    section.check_keys({"max_epochs", "max_minutes", "accelerator", "devices", "num_nodes", "strategy", "logger"})
    minutes = section.number("max_minutes")
    if minutes < 0:
        raise section.error("max_minutes", f"expected 0 (no cap) or a positive number of minutes, got {minutes}")
    return TrainerConfig(section.count("max_epochs", maximum=MAX_EPOCHS), minutes,
                         section.choice("accelerator", ("cpu", "gpu", "auto")),
                         section.count("devices", maximum=MAX_PROCESSES), section.count("num_nodes", maximum=MAX_PROCESSES),
                         section.choice("strategy", ("auto", "ddp", "ddp_spawn")), section.choice("logger", LOGGERS))
