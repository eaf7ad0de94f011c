"""The pose network of a model artifact, evaluated with numpy alone.

At load the artifact is verified (format, file hashes, version, tensor names and shapes,
finite values) and the network is folded once (in float64) into affine maps: the input
standardisation into the first layer, the activations' constants (`kinematics.activations`)
into their neighbours, the output de-standardisation into the last layer. What remains per
layer is one matrix product and one in-place kernel.

The arithmetic is float32 by default, the precision the network was trained and stored in, and
about twice the throughput of float64: the cascade's refinement (float64) takes any guess to
the exact pose, so a guess with float32 rounding (about 1e-6 m) loses nothing there.
`dtype=np.float64` evaluates the same weights in float64, for comparisons at 1e-12.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np

from kinematics.activations import ACTIVATIONS, Activation
from kinematics.artifact import CARD, WEIGHTS, ArtifactError, card_field, parse_safetensors, read_card, verified_files
from kinematics.names import INPUTS
from kinematics.names import POSE as OUTPUTS

NORMALISATION = {"input_mean": len(INPUTS), "input_std": len(INPUTS), "output_mean": len(OUTPUTS), "output_std": len(OUTPUTS)}
BLOCK_ROWS = 512  # rows per batch block: each layer's activations stay in cache


class PoseNetwork:
    """A model artifact's MLP, q = (l1..l4, u1..u4, alpha, beta) in SI units -> (x, y, phi).

    One-sample calls reuse preallocated buffers (the control loop's path), so one instance
    must not serve one-sample calls from several threads at once. Results are float64 whatever
    `dtype` the arithmetic runs in.
    """

    def __init__(self, folder: str | Path, *, dtype: type = np.float32, card: dict | None = None) -> None:
        """Load and check the artifact in `folder`; `card` stands in for its card.json while the
        artifact is being written (training measures it before the card, metrics included, is
        written once)."""
        folder = Path(folder)
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.float64, np.float32):
            raise ValueError(f"dtype: expected float64 or float32, got {self.dtype}")
        card = read_card(folder) if card is None else card
        files = verified_files(folder, card)
        version = card_field(card, "version", str, folder)
        digest = hashlib.sha256(files[WEIGHTS]).hexdigest()
        if version != digest[:12]:
            raise ArtifactError(
                f"{folder / CARD}: version {version!r} is not the first 12 hex digits of the sha256 of {WEIGHTS} ({digest[:12]})"
            )
        name = card_field(card, "architecture.activation", str, folder)
        if name not in ACTIVATIONS:
            raise ArtifactError(f"{folder / CARD}: unknown activation {name!r} (expected one of {', '.join(ACTIVATIONS)})")
        card_field(card, "robot.content_hash", str, folder)
        layers, norms = _checked_tensors(parse_safetensors(files[WEIGHTS], folder / WEIGHTS), folder / WEIGHTS)
        _check_architecture(card, [w.shape[0] for w, _ in layers[:-1]], folder)
        self.folder = folder
        self._card = card
        self._envelope = _envelope(card, folder)
        self._activation = ACTIVATIONS[name]
        self._mean, folded = _fold(layers, norms, self._activation)
        folded = [(a.astype(self.dtype), c.astype(self.dtype)) for a, c in folded]
        self._batch_layers = [(np.ascontiguousarray(a.T), c) for a, c in folded]
        self._kernel = self._activation.kernel
        self._build_one_sample_path(folded)

    @property
    def card(self) -> dict:
        return self._card

    @property
    def version(self) -> str:
        return self._card["version"]

    @property
    def robot_hash(self) -> str:
        return self._card["robot"]["content_hash"]

    @property
    def envelope(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The training inputs' range per input (low, high), (10,) each in SI units, from the card's
        `envelope`; None for a card written before it was recorded."""
        return self._envelope

    @property
    def activation(self) -> str:
        return self._activation.name

    @property
    def hidden(self) -> tuple[int, ...]:
        return tuple(c.size for _, c in self._batch_layers[:-1])

    def __repr__(self) -> str:
        return f"PoseNetwork({self.version}, {self.activation}, hidden={list(self.hidden)}, {self.dtype})"

    def predict(self, q: np.ndarray) -> np.ndarray:
        """Poses (N, 3) for q (N, 10), or one pose (3,) for one q (10,), in float64."""
        q = np.asarray(q, dtype=float)
        if q.shape == (len(INPUTS),):
            return self.predict_one(q)
        if q.ndim != 2 or q.shape[1] != len(INPUTS):
            raise ValueError(f"q ({', '.join(INPUTS)}): expected shape (N, 10) or (10,), got shape {q.shape}")
        return self._predict_batch(q)

    def _build_one_sample_path(self, folded) -> None:
        """Buffers with a trailing 1, so each layer is one `np.dot` with the bias as a last column."""
        sources = [np.ones(a.shape[1] + 1, dtype=self.dtype) for a, _ in folded]
        self._centred = sources[0][:-1]
        self._steps = [
            (np.ascontiguousarray(np.column_stack([a, c])), source, target[:-1])
            for (a, c), source, target in zip(folded[:-1], sources, sources[1:])
        ]
        a, c = folded[-1]
        self._final = (np.ascontiguousarray(np.column_stack([a, c])), sources[-1])
        self._pose = np.empty(len(OUTPUTS), dtype=self.dtype)

    def predict_one(self, q: np.ndarray) -> np.ndarray:
        """One pose (3,) for one float64 q (10,), unchecked: the control loop's path."""
        np.subtract(q, self._mean, out=self._centred)
        kernel = self._kernel
        for matrix, source, target in self._steps:
            np.dot(matrix, source, out=target)
            kernel(target)
        matrix, source = self._final
        np.dot(matrix, source, out=self._pose)
        return self._pose.astype(np.float64)

    def _predict_batch(self, q: np.ndarray) -> np.ndarray:
        out = np.empty((len(q), len(OUTPUTS)))
        rows = min(len(q), BLOCK_ROWS)
        centred = np.empty((rows, len(INPUTS)), dtype=self.dtype)
        buffers = [np.empty((rows, c.size), dtype=self.dtype) for _, c in self._batch_layers]
        last = len(buffers) - 1
        for start in range(0, len(q), BLOCK_ROWS):
            block = q[start : start + BLOCK_ROWS]
            h = centred[: len(block)]
            np.subtract(block, self._mean, out=h)
            for k, ((matrix, bias), buffer) in enumerate(zip(self._batch_layers, buffers)):
                target = buffer[: len(h)]
                np.matmul(h, matrix, out=target)
                target += bias
                if k < last:
                    self._kernel(target)
                h = target
            out[start : start + len(h)] = h
        return out


def _checked_tensors(tensors: dict[str, np.ndarray], path: Path):
    """Layers [(W, b)] and normalisation vectors in float64, after checking names, shapes and values."""
    n = 1
    while f"layers.{n}.weight" in tensors or f"layers.{n}.bias" in tensors:
        n += 1
    expected = {f"layers.{i}.{p}" for i in range(n) for p in ("weight", "bias")} | NORMALISATION.keys()
    missing, unexpected = sorted(expected - tensors.keys()), sorted(tensors.keys() - expected)
    if missing:
        raise ArtifactError(f"{path}: missing tensor{'s' * (len(missing) > 1)} {', '.join(map(repr, missing))}")
    if unexpected:
        raise ArtifactError(f"{path}: unexpected tensor{'s' * (len(unexpected) > 1)} {', '.join(map(repr, unexpected))}")
    for name in sorted(tensors):
        bad = int(np.count_nonzero(~np.isfinite(tensors[name])))
        if bad:
            raise ArtifactError(f"{path}: tensor {name!r} has {bad} non-finite value{'s' * (bad > 1)}")
    for name, size in NORMALISATION.items():
        if tensors[name].shape != (size,):
            raise ArtifactError(f"{path}: tensor {name!r} has shape {tensors[name].shape}, expected ({size},)")
    if np.any(tensors["input_std"] == 0):
        zero = INPUTS[int(np.flatnonzero(tensors["input_std"] == 0)[0])]
        raise ArtifactError(f"{path}: tensor 'input_std' is zero for input {zero!r}")
    layers, width = [], len(INPUTS)
    for i in range(n):
        w, b = tensors[f"layers.{i}.weight"], tensors[f"layers.{i}.bias"]
        if w.ndim != 2 or w.shape[1] != width:
            what = "the network's 10 inputs" if i == 0 else f"the {width} outputs of layers.{i - 1}"
            raise ArtifactError(f"{path}: layers.{i}.weight has shape {w.shape}, expected (out, {width}) to take {what}")
        if i == n - 1 and w.shape[0] != len(OUTPUTS):
            raise ArtifactError(f"{path}: layers.{i}.weight has shape {w.shape}; the last layer must give the 3 pose outputs")
        if b.shape != (w.shape[0],):
            raise ArtifactError(
                f"{path}: layers.{i}.bias has shape {b.shape}, expected ({w.shape[0]},) to match layers.{i}.weight"
            )
        layers.append((w.astype(float), b.astype(float)))
        width = w.shape[0]
    return layers, {name: tensors[name].astype(float) for name in NORMALISATION}


def _envelope(card: dict, folder: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """The card's `envelope` (low and high per input), checked: ten finite numbers each, low <= high."""
    if "envelope" not in card:
        return None
    bounds = []
    for side in ("low", "high"):
        values = card_field(card, f"envelope.{side}", list, folder)
        if len(values) != len(INPUTS) or not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
            raise ArtifactError(f"{folder / CARD}: envelope.{side} must be {len(INPUTS)} finite numbers, one per input")
        bounds.append(np.array(values, dtype=float))
    if np.any(bounds[0] > bounds[1]):
        name = INPUTS[int(np.flatnonzero(bounds[0] > bounds[1])[0])]
        raise ArtifactError(f"{folder / CARD}: envelope.low is above envelope.high for input {name!r}")
    return bounds[0], bounds[1]


def _check_architecture(card: dict, hidden: list[int], folder: Path) -> None:
    """The card's description agrees with the weights: inputs, outputs and hidden widths."""
    for field, expected in (("inputs", list(INPUTS)), ("outputs", list(OUTPUTS)), ("hidden", hidden)):
        stated = card_field(card, f"architecture.{field}", list, folder)
        if stated != expected:
            why = f"the layer widths in {WEIGHTS}" if field == "hidden" else "the order this reader feeds and reads"
            raise ArtifactError(f"{folder / CARD}: architecture.{field} is {stated}, expected {expected} ({why})")


def _fold(layers, norms, activation: Activation):
    """The input mean, and per layer (A, c) in float64 such that the network is
    h = kernel(A_0 (q - mean) + c_0), ..., h = kernel(A_k h + c_k), pose = A_n h + c_n."""
    folded = []
    last = len(layers) - 1
    for k, (w, b) in enumerate(layers):
        if k == 0:
            w = w / norms["input_std"]
        else:
            b = b + activation.offset * w.sum(axis=1)
            w = activation.gain * w
        if k < last:
            w, b = activation.scale * w, activation.scale * b
        else:
            w, b = w * norms["output_std"][:, None], b * norms["output_std"] + norms["output_mean"]
        folded.append((w, b))
    return norms["input_mean"], folded
