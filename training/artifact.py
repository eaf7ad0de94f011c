"""Export of a trained network as a model artifact (docs/model-artifact.md): safetensors
weights, a `.pth` state dict and a model card that records hashes of both."""

from __future__ import annotations

import datetime
import io
from pathlib import Path

import torch
from safetensors.torch import save

from cablesquad.jsonfile import to_json
from cablesquad.version import software_version
from kinematics.artifact import CARD, FORMAT, WEIGHTS
from kinematics.names import INPUTS, POSE
from pipeline.table import file_sha256
from training.model import PoseNet

STATE_DICT = "model.pth"


def write_artifact(folder: Path, net: PoseNet, card: dict) -> dict:
    """Write the weights (safetensors and .pth) into `folder` (which must exist) and return the
    card that describes them, for `write_card` once the metrics are in; its version is the
    first 12 hex digits of the weights' sha256. `card` supplies everything but format, version,
    architecture, normalisation, files and times."""
    state = net.export_state()
    (folder / WEIGHTS).write_bytes(save(state, metadata={"format": FORMAT}))
    (folder / STATE_DICT).write_bytes(_state_dict_bytes(state))
    hashes = {name: file_sha256(folder / name) for name in (WEIGHTS, STATE_DICT)}
    version = hashes[WEIGHTS][:12]
    architecture = {
        "inputs": list(INPUTS),
        "outputs": list(POSE),
        "hidden": [layer.out_features for layer in net.layers[:-1]],
        "activation": type(net.activation).__name__.lower(),
        "normalisation": "batchnorm" if net.input_norm is not None else "standard",
    }
    full = {
        "format": FORMAT,
        "version": version,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "code_version": software_version(),
        "architecture": architecture,
        "normalisation": {k: state[k].double().tolist() for k in ("input_mean", "input_std", "output_mean", "output_std")},
        **card,
        "files": hashes,
    }
    return full


def _state_dict_bytes(state: dict[str, torch.Tensor]) -> bytes:
    """The `.pth` file's bytes, made in memory so that a full disk is an OSError of our own write (torch's file writer
    reports it only as an internal assertion)."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.getvalue()


def write_card(folder: Path, card: dict) -> None:
    """Write the model card of the artifact being staged in `folder` (a registry's staging folder)."""
    (folder / CARD).write_text(to_json(card))
