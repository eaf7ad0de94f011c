"""`pipeline build-dataset --field-weight` weights the loss: the same synthetic samples and field log, fitted with the
field samples weighing 1 and 30, give different networks, and the heavier weight fits the field samples better."""

from __future__ import annotations

import numpy as np
import pyarrow.compute as pc
import pytest
import torch

from kinematics.robot import Robot
from pipeline.arrays import table_arrays
from pipeline.recipe import load_recipe
from pipeline.store import BuildOptions, Store
from tests.conftest import PAPER_YAML
from tests.pipeline.helpers import record_run, write_recipe
from tests.training.helpers import write_train_config
from training.config import load_train_config
from training.fit import Trained, train
from training.model import PoseRegressor

HEAVY = 30.0


@pytest.fixture(scope="module")
def fits(tmp_path_factory) -> dict[float, Trained]:
    """Two small real fits, identical but for the field samples' weight (1 and HEAVY)."""
    folder = tmp_path_factory.mktemp("weights")
    log = record_run(folder / "field", "walk", 2.0, 11)
    recipe = load_recipe(write_recipe(folder, configurations__count=10, poses__per_configuration=40))
    config = load_train_config(write_train_config(folder, trainer__logger="none"))
    store, out = Store(folder / "store"), {}
    for weight in (1.0, HEAVY):
        manifest, _ = store.build(recipe, BuildOptions(logs=(log,), field_weight=weight, workers=1))
        trained = train(config, Robot.from_yaml(PAPER_YAML), store.root, manifest["id"], log_dir=folder, progress=False)
        assert trained is not None
        out[weight] = trained
    return out


def _field_rms(trained: Trained) -> float:
    """RMS error of the network alone on the field samples it was trained on, in standardised units."""
    table = trained.data.store.table(trained.data.dataset, "train")
    field = table_arrays(table.filter(pc.equal(table.column("source"), "field")), "the field samples")
    net = trained.module.net
    with torch.no_grad():
        predicted = net(torch.as_tensor(field.q, dtype=torch.float32)).double().numpy()
    return float(np.sqrt(np.mean(((predicted - field.poses) / net.output_std.double().numpy()) ** 2)))


def test_the_field_weight_reaches_the_batches_and_the_card(fits):
    light, heavy = fits[1.0], fits[HEAVY]
    assert light.data.splits["train"].weights is not None and set(light.data.splits["train"].weights) == {1.0}
    weights = heavy.data.splits["train"].weights
    assert weights is not None and set(weights) == {1.0, HEAVY}
    field_share = np.mean(weights == HEAVY)
    assert 0 < field_share < 1
    batched = torch.cat([weight for _, _, weight in heavy.data.train_dataloader()]).double()
    assert torch.allclose(torch.unique(batched) * heavy.data.weight_scale, torch.tensor([1.0, HEAVY], dtype=torch.float64))
    assert batched.mean().item() == pytest.approx(1.0, rel=1e-6)  # the loss keeps its scale
    card = heavy.card["training"]
    assert card["sample_weights"] == {"min": 1.0, "max": HEAVY, "mean": pytest.approx(1 + (HEAVY - 1) * field_share)}
    unweighted = light.card["training"]["loss"]["train"]
    assert unweighted["weighted_mse"] == pytest.approx(unweighted["mse"], rel=1e-12)
    assert heavy.card["training"]["loss"]["train"]["weighted_mse"] != heavy.card["training"]["loss"]["train"]["mse"]


@pytest.mark.parametrize("loss", ["mse", "half_sse"])
def test_unit_weights_leave_the_loss_exactly_as_unweighted(tmp_path, loss):
    config = load_train_config(write_train_config(tmp_path, optim__loss=loss))
    module = PoseRegressor(config.model, config.optim)
    q, pose = torch.rand(64, 10), torch.rand(64, 3)
    weighted, unweighted = module.losses((q, pose, torch.ones(64)))
    assert torch.equal(weighted, unweighted)
    doubled, _ = module.losses((q, pose, torch.full((64,), 2.0)))
    assert torch.equal(doubled, 2 * unweighted)


def test_a_heavier_field_weight_gives_another_network_that_fits_the_field_samples_better(fits):
    light, heavy = (fits[w].module.net.export_state() for w in (1.0, HEAVY))
    assert any(not torch.equal(light[name], heavy[name]) for name in light)
    assert _field_rms(fits[HEAVY]) < _field_rms(fits[1.0])
