"""`training fit`: a real (small) Lightning run ends in a complete, verifiable artifact."""

from __future__ import annotations

import csv
import hashlib
import json

import numpy as np
import torch

from kinematics.network import PoseNetwork
from pipeline.arrays import load_split
from pipeline.store import Store
from tests.training.helpers import training
from training.config import ModelConfig
from training.model import PoseNet


def _card(trained) -> dict:
    return json.loads((trained["registry"] / trained["version"] / "card.json").read_text())


def test_fit_registers_a_complete_artifact(trained):
    folder = trained["registry"] / trained["version"]
    assert sorted(p.name for p in folder.iterdir()) == ["card.json", "model.pth", "model.safetensors"]
    card = _card(trained)
    for name, digest in card["files"].items():
        assert hashlib.sha256((folder / name).read_bytes()).hexdigest() == digest
    assert trained["version"] == card["files"]["model.safetensors"][:12] == card["version"]
    assert card["dataset"]["id"] == trained["dataset"]
    assert card["architecture"]["hidden"] == [32, 32] and card["config"]["name"] == "small"
    assert set(card["metrics"]) == {"train", "validation", "test"}
    validation = card["metrics"]["validation"]
    assert validation["cascade_convergence"] == 1.0
    assert validation["r2"] > 0.9 and set(validation["axes"]) == {"x", "y", "phi"}
    assert validation["cascade_axes"]["x"]["error_max"] < 1e-6  # mm: converged on exact lengths
    training_section = card["training"]
    assert (training_section["epochs"], training_section["max_epochs"], training_section["stopped"]) == (20, 20, "max_epochs")
    assert "(20 of 20 epochs, every epoch ran, " in trained["stderr"] and "time cap" not in trained["stderr"]
    assert training_section["sample_weights"] == {"min": 1.0, "max": 1.0, "mean": 1.0}
    assert all(loss["weighted_mse"] == loss["mse"] for loss in training_section["loss"].values())


def test_training_curve_is_logged_as_csv(trained):
    rows = list(csv.DictReader(next(trained["logs"].glob("small/version_*/metrics.csv")).open()))
    r2 = [float(r["val_r2"]) for r in rows if r.get("val_r2")]
    assert len(r2) == 20 and r2[-1] > r2[0]
    assert all(float(r["train_loss"]) == float(r["train_loss_unweighted"]) for r in rows if r.get("train_loss"))
    assert all(float(r["val_mse"]) == float(r["val_mse_unweighted"]) for r in rows if r.get("val_mse"))


def test_a_fit_stopped_by_the_time_cap_says_so(trained, tmp_path):
    capped = training(
        "fit",
        "--dataset",
        trained["dataset"],
        "--config",
        trained["config"],
        "--max-epochs",
        "1000000",
        "--max-minutes",
        "0.001",
        "--store",
        trained["store"],
        "--registry",
        tmp_path / "models",
        "--logger",
        "none",
        "--no-progress",
        "--json",
    )
    assert capped.returncode == 0, capped.stderr
    result = json.loads(capped.stdout)
    assert result["stopped"] == "max_minutes" and result["epochs"] < 1_000_000
    card = json.loads((tmp_path / "models" / result["version"] / "card.json").read_text())
    assert card["training"]["stopped"] == "max_minutes" and card["training"]["epochs"] == result["epochs"]
    assert f"({result['epochs']} of 1000000 epochs, stopped by the time cap (trainer.max_minutes), " in capped.stderr
    assert "warning: the time cap (trainer.max_minutes 0.001) stopped training after" in capped.stderr


def test_numpy_runtime_matches_torch(trained):
    folder = trained["registry"] / trained["version"]
    card = _card(trained)
    net = PoseNet(ModelConfig(tuple(card["architecture"]["hidden"]), "silu", "standard", 0.0))
    net.load_state_dict(torch.load(folder / "model.pth", weights_only=True))
    q = load_split(Store(trained["store"]), trained["dataset"], "validation").q
    ours = PoseNetwork(folder, dtype=np.float64).predict(q)
    with torch.no_grad():
        single = net(torch.as_tensor(q, dtype=torch.float32)).double().numpy()
        double = net.double()(torch.as_tensor(q)).numpy()
    scale = np.asarray(card["normalisation"]["output_std"])
    np.testing.assert_allclose(ours, double, rtol=1e-12, atol=1e-12 * scale.max())
    assert np.all(np.abs(ours - single) <= 1e-6 * (np.abs(single) + scale))
    default = PoseNetwork(folder).predict(q)  # float32 arithmetic, as torch trains and stores it
    assert np.all(np.abs(default - single) <= 1e-6 * (np.abs(single) + scale))


def test_same_config_and_dataset_give_the_same_weights(trained, tmp_path):
    again = training(
        "fit",
        "--dataset",
        trained["dataset"],
        "--config",
        trained["config"],
        "--store",
        trained["store"],
        "--registry",
        tmp_path / "models",
        "--logs",
        tmp_path / "logs",
        "--no-progress",
    )
    assert again.returncode == 0, again.stderr
    assert again.stdout.split()[-1] == trained["version"]
    card = json.loads((tmp_path / "models" / trained["version"] / "card.json").read_text())
    assert card["metrics"] == _card(trained)["metrics"]


def test_batch_normalisation_folds_exactly_into_the_standardisation():
    torch.manual_seed(0)
    with_bn = PoseNet(ModelConfig((16, 8), "sigmoid", "batchnorm", 0.1)).double()
    bn = with_bn.input_norm
    ranges = ((bn.running_mean, -1, 1), (bn.running_var, 0.5, 2), (bn.weight.data, 0.5, 2), (bn.bias.data, -1, 1))
    for tensor, low, high in ranges:
        tensor.uniform_(low, high)
    with_bn.set_statistics(np.random.default_rng(0).normal(size=(100, 10)), np.random.default_rng(1).normal(size=(100, 3)))
    with_bn.eval()
    folded = PoseNet(ModelConfig((16, 8), "sigmoid", "standard", 0.1)).double()
    folded.load_state_dict({k: v.double() for k, v in with_bn.double().export_state().items()})
    q = torch.as_tensor(np.random.default_rng(2).normal(size=(50, 10)))
    with torch.no_grad():
        np.testing.assert_allclose(folded(q).numpy(), with_bn(q).numpy(), rtol=1e-5, atol=1e-6)


def test_ddp_with_two_cpu_processes_gives_a_valid_model(small_store, tmp_path):
    store, dataset = small_store
    from tests.training.helpers import write_train_config

    config = write_train_config(tmp_path, trainer__max_epochs=3)
    done = training(
        "fit",
        "--dataset",
        dataset,
        "--config",
        config,
        "--store",
        store,
        "--registry",
        tmp_path / "models",
        "--logs",
        tmp_path / "logs",
        "--no-progress",
        "--devices",
        "2",
        "--strategy",
        "ddp",
        timeout=600,
    )
    assert done.returncode == 0, done.stderr
    version = done.stdout.split()[-1]
    network = PoseNetwork(tmp_path / "models" / version)
    assert network.card["config"]["trainer"]["devices"] == 2
    assert np.isfinite(network.card["metrics"]["validation"]["r2"])
    assert [p.name for p in (tmp_path / "models").iterdir() if not p.name.startswith(".")] == [version]


def test_a_constant_input_is_not_scaled_by_its_rounding_noise():
    """One fixed configuration: u, alpha, beta vary only at rounding level; their std must be
    1, or float32 and float64 evaluations of the same net disagree wildly."""
    rng = np.random.default_rng(0)
    inputs = np.column_stack([rng.uniform(0.2, 1.5, (1000, 4)), 0.74 + rng.normal(0, 1e-12, (1000, 6))])
    net = PoseNet(ModelConfig((8,), "silu", "standard", 0.1))
    net.set_statistics(inputs, rng.normal(size=(1000, 3)))
    assert torch.all(net.input_std[4:] == 1.0) and torch.all(net.input_std[:4] > 0.3)
