"""The numpy pose network: the same numbers as torch, safetensors read as the library reads
it, and every malformed or tampered artifact refused with a message naming the problem."""

from __future__ import annotations

import hashlib
import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file, save_file

from kinematics.activations import ACTIVATIONS, erf
from kinematics.artifact import ArtifactError, read_safetensors
from kinematics.network import PoseNetwork
from testkit.quick_model import forward, initial_state, nominal_samples, write_artifact

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def samples(robot):
    return nominal_samples(robot, 3000, seed=21)


# float32 sums of k = 64 products (the widest layer here) taken in another order, as another BLAS kernel or torch
# takes them, differ by up to k * 2**-24 (3.8e-6) of the terms' size, about the outputs' own.
FLOAT32_TOL = 64 * 2.0**-24


def relative_error(ours: np.ndarray, reference: np.ndarray) -> float:
    """Largest error relative to each output's scale (its largest magnitude)."""
    return float(np.max(np.abs(ours - reference) / np.abs(reference).max(axis=0)))


def test_predict_matches_torch_in_float64_and_float32(network, trained_state, samples):
    q, _ = samples
    ours = network.predict(q)
    assert ours.dtype == np.float64 and ours.shape == (len(q), 3)
    with torch.no_grad():
        double = forward(trained_state, "tanh", torch.tensor(q)).numpy()
        single = forward(trained_state, "tanh", torch.tensor(q, dtype=torch.float32)).numpy()
    assert relative_error(ours, double) < 1e-12
    assert relative_error(ours, single) < FLOAT32_TOL


@pytest.mark.parametrize("activation", ["sigmoid", "tanh", "silu", "gelu"])
def test_every_activation_matches_torch_on_the_published_architecture(activation, robot, samples, tmp_path):
    q, poses = samples
    state = initial_state((64, 128, 256, 512), seed=3)
    std = q.std(axis=0)
    state |= {
        "input_mean": torch.tensor(q.mean(axis=0)),
        "input_std": torch.tensor(np.where(std > 1e-12, std, 1.0)),
        "output_mean": torch.tensor(poses.mean(axis=0)),
        "output_std": torch.tensor(poses.std(axis=0)),
    }
    state = {k: v.float() for k, v in state.items()}
    network = PoseNetwork(write_artifact(tmp_path / activation, state, activation, robot), dtype=np.float64)
    assert network.activation == activation and network.hidden == (64, 128, 256, 512)
    with torch.no_grad():
        double = forward(state, activation, torch.tensor(q)).numpy()
    assert relative_error(network.predict(q), double) < 1e-12
    assert relative_error(np.array([network.predict(row) for row in q[:200]]), double[:200]) < 1e-12


def test_float32_arithmetic_is_the_default_with_float64_results(artifact, network, trained_state, samples):
    q, _ = samples
    fast = PoseNetwork(artifact)
    with torch.no_grad():
        single = forward(trained_state, "tanh", torch.tensor(q, dtype=torch.float32)).numpy()
    batch, one = fast.predict(q), np.array([fast.predict(row) for row in q[:200]])
    assert batch.dtype == one.dtype == np.float64 and "float32" in repr(fast)
    assert relative_error(batch, network.predict(q)) < FLOAT32_TOL and relative_error(batch, single) < FLOAT32_TOL
    assert relative_error(one, batch[:200]) < FLOAT32_TOL
    with pytest.raises(ValueError, match="dtype: expected float64 or float32, got float16"):
        PoseNetwork(artifact, dtype=np.float16)


def test_one_sample_path_equals_the_batch(network, samples):
    q, _ = samples
    batch = network.predict(q[:300])
    one = np.array([network.predict(row) for row in q[:300]])
    assert one.shape == (300, 3)
    assert np.max(np.abs(one - batch)) < 1e-14
    first = network.predict(q[0])
    kept = first.copy()
    network.predict(q[1])
    assert np.array_equal(first, kept), "a returned pose must not be overwritten by the next call"


def test_predict_refuses_wrong_shapes(network):
    for shape in [(9,), (4, 9), (2, 10, 1)]:
        with pytest.raises(ValueError, match=r"expected shape \(N, 10\) or \(10,\)"):
            network.predict(np.zeros(shape))


@pytest.mark.parametrize("name", ["sigmoid", "tanh", "silu", "gelu"])
def test_each_activation_in_its_folded_form_matches_torch(name):
    p = np.concatenate([np.linspace(-40.0, 40.0, 80_001), [-1e300, 1e300, 0.0]])
    reference = {
        "sigmoid": torch.sigmoid,
        "tanh": torch.tanh,
        "silu": torch.nn.functional.silu,
        "gelu": torch.nn.functional.gelu,
    }[name](torch.tensor(p)).numpy()
    ours = ACTIVATIONS[name](p)
    assert np.max(np.abs(ours - reference) / np.maximum(np.abs(reference), 1.0)) < 1e-14


def test_erf_matches_math_erf():
    x = np.concatenate(
        [
            np.linspace(-8, 8, 160_001),
            np.geomspace(1e-300, 8, 2000),
            -np.geomspace(1e-300, 8, 2000),
            [0.0, 30.0, -30.0, 1e300, -1e300, np.inf, -np.inf],
        ]
    )
    assert np.max(np.abs(erf(x) - np.array([math.erf(v) for v in x]))) < 2e-15
    assert np.isnan(erf(np.array([np.nan]))[0])


def test_card_properties(network, robot):
    card = network.card
    assert network.version == card["version"] and len(network.version) == 12
    assert network.robot_hash == robot.content_hash
    assert network.hidden == (64, 64) and network.activation == "tanh"
    assert network.version in repr(network)
    low, high = network.envelope
    assert low.tolist() == card["envelope"]["low"] and high.tolist() == card["envelope"]["high"]
    assert np.all(low[4:] == robot.nominal_configuration()) and np.all(high[4:] == low[4:]), (
        "trained at the nominal configuration"
    )


def test_loading_and_predicting_import_neither_torch_nor_scipy(artifact):
    code = (
        "import sys, numpy as np; from kinematics.cascade import CascadeEstimator; from kinematics.network import "
        f"PoseNetwork; n = PoseNetwork({str(artifact)!r}); n.predict(np.ones(10)); n.predict(np.ones((3, 10))); "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'scipy', 'safetensors')]; "
        "assert not bad, bad"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


# --- safetensors, parsed by hand --------------------------------------------------------------


def test_parser_agrees_with_safetensors_numpy(tmp_path):
    rng = np.random.default_rng(0)
    tensors = {
        "a": rng.normal(size=(3, 5)).astype(np.float32),
        "b": rng.normal(size=7),
        "scalar": np.array(2.5),
        "empty": np.zeros((0, 4), dtype=np.float32),
        "cube": rng.normal(size=(2, 3, 4)).astype(np.float32),
    }
    path = tmp_path / "t.safetensors"
    save_file(tensors, path, metadata={"format": "test"})
    ours, theirs = read_safetensors(path), load_file(path)
    assert ours.keys() == theirs.keys()
    for name in theirs:
        assert ours[name].dtype == theirs[name].dtype and ours[name].shape == theirs[name].shape
        assert np.array_equal(ours[name], theirs[name])


def test_parser_agrees_on_the_artifact(artifact):
    ours, theirs = read_safetensors(artifact / "model.safetensors"), load_file(artifact / "model.safetensors")
    assert ours.keys() == theirs.keys() and all(np.array_equal(ours[k], theirs[k]) for k in theirs)


def split(data: bytes) -> tuple[dict, bytes]:
    size = int.from_bytes(data[:8], "little")
    return json.loads(data[8 : 8 + size]), data[8 + size :]


def join(header: dict, buffer: bytes) -> bytes:
    text = json.dumps(header).encode()
    return len(text).to_bytes(8, "little") + text + buffer


def edited_header(data: bytes, edit) -> bytes:
    header, buffer = split(data)
    edit(header)
    return join(header, buffer)


def first_two(header: dict) -> tuple[str, str]:
    names = sorted((k for k in header if k != "__metadata__"), key=lambda k: header[k]["data_offsets"][0])
    return names[0], names[1]


def _unknown_dtype(h):
    h["layers.0.bias"]["dtype"] = "I64"


def _bad_shape(h):
    h["layers.0.bias"]["shape"] = [65]


def _overlap(h):
    _, b = first_two(h)
    h[b]["data_offsets"] = [v - 4 for v in h[b]["data_offsets"]]


def _beyond(h):
    a, _ = first_two(h)
    h[a]["data_offsets"][1] = 10**9


def _negative(h):
    h["layers.0.bias"]["shape"] = [-1]


def _not_an_object(h):
    h["layers.0.bias"] = [1, 2]


MALFORMED = {
    "truncated": (lambda d: d[:-64], "out of range"),
    "lying header length": (lambda d: (len(d) * 2).to_bytes(8, "little") + d[8:], "header length .* is larger than the file"),
    "short header length": (lambda d: (10).to_bytes(8, "little") + d[8:], "header is not valid JSON"),
    "too short": (lambda d: d[:5], "too short"),
    "unknown dtype": (lambda d: edited_header(d, _unknown_dtype), "unknown dtype 'I64'"),
    "shape and bytes disagree": (lambda d: edited_header(d, _bad_shape), "needs 260 bytes, data_offsets give 256"),
    "overlapping offsets": (lambda d: edited_header(d, _overlap), "overlap"),
    "offsets beyond the data": (lambda d: edited_header(d, _beyond), "out of range"),
    "negative shape": (lambda d: edited_header(d, _negative), "non-negative integers"),
    "entry not an object": (lambda d: edited_header(d, _not_an_object), "expected an object with dtype"),
    "trailing bytes": (lambda d: d + b"\0" * 8, "belong to no tensor"),
}


@pytest.mark.parametrize("case", MALFORMED, ids=list(MALFORMED))
def test_malformed_weights_are_refused_naming_file_and_problem(case, artifact, tmp_path):
    mangle, message = MALFORMED[case]
    folder = copy_artifact(artifact, tmp_path, weights=mangle((artifact / "model.safetensors").read_bytes()))
    with pytest.raises(ArtifactError, match=message) as caught:
        PoseNetwork(folder)
    assert str(folder / "model.safetensors") in str(caught.value)


# --- the artifact: card, hashes, tensors ------------------------------------------------------


def copy_artifact(
    artifact: Path, tmp_path: Path, *, weights: bytes | None = None, tensors: dict | None = None, card=None, rehash: bool = True
) -> Path:
    """A copy of the artifact with new weights bytes or tensors and an edited card; with
    `rehash` the card's hashes and version are made to match again, so what is tested is the
    reader's check of the content itself."""
    folder = tmp_path / "copy"
    shutil.copytree(artifact, folder)
    path = folder / "model.safetensors"
    if tensors is not None:
        save_file(tensors, path)
    if weights is not None:
        path.write_bytes(weights)
    document = json.loads((folder / "card.json").read_text())
    if rehash:
        document["files"] = {name: hashlib.sha256((folder / name).read_bytes()).hexdigest() for name in document["files"]}
        document["version"] = document["files"]["model.safetensors"][:12]
    if card is not None:
        card(document)
    (folder / "card.json").write_text(json.dumps(document))
    return folder


def artifact_tensors(artifact: Path) -> dict[str, np.ndarray]:
    return load_file(artifact / "model.safetensors")


def test_tampered_weights_are_refused(artifact, tmp_path):
    data = bytearray((artifact / "model.safetensors").read_bytes())
    data[-10] ^= 0x01
    folder = copy_artifact(artifact, tmp_path, weights=bytes(data), rehash=False)
    with pytest.raises(ArtifactError, match=r"model\.safetensors: sha256 .* does not match its recorded hash"):
        PoseNetwork(folder)


def test_tampered_state_dict_is_refused(artifact, tmp_path):
    folder = copy_artifact(artifact, tmp_path, rehash=False)
    (folder / "model.pth").write_bytes((folder / "model.pth").read_bytes() + b"x")
    with pytest.raises(ArtifactError, match=r"model\.pth: sha256 .* does not match its recorded hash"):
        PoseNetwork(folder)


def _delete(*path):
    def edit(card):
        for key in path[:-1]:
            card = card[key]
        del card[path[-1]]

    return edit


def _set(value, *path):
    def edit(card):
        for key in path[:-1]:
            card = card[key]
        card[path[-1]] = value

    return edit


CARDS = {
    "wrong format": (_set("cablesquad-model/2", "format"), "format 'cablesquad-model/2' is not 'cablesquad-model/1'"),
    "no format": (_delete("format"), "format None is not"),
    "version not the weights' hash": (_set("0123456789ab", "version"), "version '0123456789ab' is not the first 12 hex"),
    "unknown activation": (_set("relu6", "architecture", "activation"), "unknown activation 'relu6'"),
    "hidden widths disagree": (
        _set([64, 32], "architecture", "hidden"),
        r"architecture.hidden is \[64, 32\], expected \[64, 64\]",
    ),
    "inputs in another order": (
        _set(["l2", "l1", "l3", "l4", "u1", "u2", "u3", "u4", "alpha", "beta"], "architecture", "inputs"),
        "architecture.inputs",
    ),
    "no robot hash": (_delete("robot", "content_hash"), "missing field 'robot.content_hash'"),
    "weights not listed": (_delete("files", "model.safetensors"), "does not list model.safetensors"),
    "file outside the folder": (_set("0" * 64, "files", "../card.json"), "is not a file name in the artifact folder"),
    "listed file missing": (_set("0" * 64, "files", "extra.bin"), "extra.bin: listed in card.json but cannot be read"),
    "envelope of nine inputs": (_set([0.0] * 9, "envelope", "low"), "envelope.low must be 10 finite numbers"),
    "envelope not a number": (_set([0.0] * 9 + ["x"], "envelope", "high"), "envelope.high must be 10 finite numbers"),
    "envelope upside down": (_set([9.0] * 10, "envelope", "low"), "envelope.low is above envelope.high for input 'l1'"),
    "envelope without a side": (_delete("envelope", "high"), "missing field 'envelope.high'"),
}


@pytest.mark.parametrize("case", CARDS, ids=list(CARDS))
def test_bad_cards_are_refused(case, artifact, tmp_path):
    edit, message = CARDS[case]
    folder = copy_artifact(artifact, tmp_path, card=edit)
    with pytest.raises(ArtifactError, match=message) as caught:
        PoseNetwork(folder)
    assert str(folder) in str(caught.value)


def test_a_folder_without_a_card_or_with_broken_json_is_refused(artifact, tmp_path):
    with pytest.raises(ArtifactError, match=re.escape("no card.json, not a model artifact folder")):
        PoseNetwork(tmp_path)
    folder = copy_artifact(artifact, tmp_path)
    (folder / "card.json").write_text("{not json")
    with pytest.raises(ArtifactError, match=re.escape("card.json: cannot be read as JSON")):
        PoseNetwork(folder)


def _without(name):
    return lambda t: {k: v for k, v in t.items() if k != name}


def _replaced(name, value):
    return lambda t: t | {name: value}


TENSORS = {
    "missing bias": (_without("layers.1.bias"), "missing tensor 'layers.1.bias'"),
    "missing normalisation": (_without("output_std"), "missing tensor 'output_std'"),
    "unexpected tensor": (
        _replaced("input_norm.running_mean", np.zeros(10, np.float32)),
        "unexpected tensor 'input_norm.running_mean'",
    ),
    "layers do not chain": (
        _replaced("layers.1.weight", np.zeros((64, 32), np.float32)),
        r"layers.1.weight has shape \(64, 32\), expected \(out, 64\) to take the 64 outputs of layers.0",
    ),
    "first layer not 10 inputs": (_replaced("layers.0.weight", np.zeros((64, 9), np.float32)), "to take the network's 10 inputs"),
    "last layer not 3 outputs": (_replaced("layers.2.weight", np.zeros((4, 64), np.float32)), "must give the 3 pose outputs"),
    "bias of the wrong size": (
        _replaced("layers.0.bias", np.zeros(63, np.float32)),
        r"layers.0.bias has shape \(63,\), expected \(64,\)",
    ),
    "non-finite weight": (
        lambda t: t | {"layers.1.weight": np.where(np.eye(64, dtype=bool), np.nan, t["layers.1.weight"])},
        "tensor 'layers.1.weight' has 64 non-finite values",
    ),
    "zero input std": (
        lambda t: t | {"input_std": np.where(np.arange(10) == 2, 0, t["input_std"]).astype(np.float32)},
        "'input_std' is zero for input 'l3'",
    ),
    "normalisation of the wrong size": (
        _replaced("output_mean", np.zeros(4, np.float32)),
        r"'output_mean' has shape \(4,\), expected \(3,\)",
    ),
}


@pytest.mark.parametrize("case", TENSORS, ids=list(TENSORS))
def test_bad_tensors_are_refused(case, artifact, tmp_path):
    edit, message = TENSORS[case]
    folder = copy_artifact(artifact, tmp_path, tensors=edit(artifact_tensors(artifact)))
    with pytest.raises(ArtifactError, match=message) as caught:
        PoseNetwork(folder)
    assert str(folder / "model.safetensors") in str(caught.value)


def test_float64_weights_are_read(artifact, network, tmp_path, samples):
    tensors = {k: v.astype(np.float64) for k, v in artifact_tensors(artifact).items()}
    q, _ = samples
    assert (
        np.max(
            np.abs(
                PoseNetwork(copy_artifact(artifact, tmp_path, tensors=tensors), dtype=np.float64).predict(q) - network.predict(q)
            )
        )
        < 1e-15
    )
