"""Where things live: the packaged configs (robot files, dataset recipes, training configs) and
the data home that holds logs, datasets, models and replays.

The data home is `$CABLESQUAD_HOME` when set, else `$XDG_DATA_HOME/cablesquad`, else
`~/.local/share/cablesquad`: one place whatever folder a command runs from, never the source
tree, and the same for an installed wheel and a checkout.
"""

from __future__ import annotations

import os
from importlib.resources import files
from pathlib import Path

from cablesquad.errors import UserError

HOME_ENV = "CABLESQUAD_HOME"
CONFIG_KINDS = ("robot", "dataset", "train", "retrain")


def home() -> Path:
    """The data home (not created here)."""
    if os.environ.get(HOME_ENV):
        return Path(os.environ[HOME_ENV]).expanduser()
    base = os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share"
    return Path(base) / "cablesquad"


def logs_dir() -> Path:
    """Default folder of field logs written by `recorder record`."""
    return home() / "logs"


def datasets_dir() -> Path:
    """Default dataset store."""
    return home() / "datasets"


def models_dir() -> Path:
    """Default model registry."""
    return home() / "models"


def replays_dir() -> Path:
    """Default parent folder of replay outputs."""
    return home() / "replays"


def training_logs_dir() -> Path:
    """Default folder of training run logs (CSV / TensorBoard)."""
    return home() / "training-logs"


def configs_dir() -> Path:
    """The packaged configs folder (`configs/` of the checkout, package data of the wheel)."""
    return Path(str(files("cablesquad.configs")))


def packaged_config(kind: str, name: str) -> Path:
    """A packaged config by kind and name, e.g. ("robot", "paper-table3")."""
    if kind not in CONFIG_KINDS:
        raise ValueError(f"unknown config kind {kind!r}")
    return configs_dir() / kind / f"{name}.yaml"


def config_path(value: str | Path, kind: str) -> Path:
    """A config given on the command line: an existing file, else the name of a packaged one
    (`paper-table3` for configs/robot/paper-table3.yaml); refused naming both kinds of choice."""
    path = Path(value)
    if path.exists() or path.suffix or len(path.parts) > 1:
        return path
    packaged = packaged_config(kind, str(value))
    if packaged.is_file():
        return packaged
    names = sorted(p.stem for p in (configs_dir() / kind).glob("*.yaml"))
    raise UserError(f"{value}: no such file, nor a packaged {kind} config (packaged: {', '.join(names)})")
