"""Paired bootstrap gates: the interval's arithmetic, and the gates (error, convergence and the cascade's cost) on two
real networks (one trained 10x longer) evaluated by the real cascade on the same samples."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from kinematics.cascade import CascadeEstimator
from kinematics.network import PoseNetwork
from kinematics.policy import WIDE
from testkit import quick_model
from training.paired import cost_gates, paired_bootstrap, paired_gates
from training.retrain import FALLBACK_MARGIN, ITERATIONS_MARGIN


def test_a_constant_difference_has_a_zero_width_interval():
    ci = paired_bootstrap(np.full(50, 0.25))
    assert ci["mean"] == ci["low"] == ci["high"] == pytest.approx(0.25, abs=1e-15)


def test_the_interval_has_the_width_of_the_mean_s_standard_error():
    difference = np.random.default_rng(1).normal(2.0, 3.0, 2000)
    ci = paired_bootstrap(difference)
    standard_error = difference.std() / np.sqrt(len(difference))
    assert ci["low"] < ci["mean"] < ci["high"]
    # a 95% interval spans 2 x 1.96 standard errors; 2000 resamples estimate its ends to a few percent
    assert ci["high"] - ci["low"] == pytest.approx(2 * 1.96 * standard_error, rel=0.1)
    assert ci == paired_bootstrap(difference)  # seeded: the same samples give the same verdict


def test_pairing_cancels_what_is_hard_for_both():
    """A challenger 0.1 mm better on every sample, on samples whose difficulty spreads errors over metres: the paired
    interval is that 0.1 mm exactly, where comparing the two means alone could not tell them apart."""
    hard = np.random.default_rng(2).exponential(1000.0, 500)
    ci = paired_bootstrap((hard - 0.1) - hard)
    assert ci["high"] == pytest.approx(-0.1, abs=1e-9) and ci["low"] == pytest.approx(-0.1, abs=1e-9)


@pytest.fixture(scope="module")
def models(tmp_path_factory, robot):
    folder = tmp_path_factory.mktemp("paired")
    brief = quick_model.train(robot, hidden=(16,), samples=2000, steps=100, batch=256)
    longer = quick_model.train(robot, hidden=(16,), samples=2000, steps=1000, batch=256)
    return {name: PoseNetwork(quick_model.write_artifact(folder / name, state, "tanh", robot))
            for name, state in (("brief", brief), ("longer", longer))}  # fmt: skip


def test_the_gates_pass_the_better_network_and_stop_the_worse(models, robot):
    q, poses = quick_model.nominal_samples(robot, 200, seed=5)
    found = {name: CascadeEstimator(robot, network).estimate(q) for name, network in models.items()}
    better = paired_gates("benchmark", poses, found["longer"], found["brief"], error_margin_mm=0.0, convergence_margin=0.0)
    worse = paired_gates("benchmark", poses, found["brief"], found["longer"], error_margin_mm=0.0, convergence_margin=0.0)
    assert set(better) == {"network_error_ci_benchmark", "convergence_ci_benchmark"}
    assert better["network_error_ci_benchmark"]["passed"] and not worse["network_error_ci_benchmark"]["passed"]
    ci = better["network_error_ci_benchmark"]["ci"]
    assert ci["high"] < 0 and ci["samples"] == 200
    assert better["network_error_ci_benchmark"]["value"].startswith(
        f"challenger - champion {ci['mean']:+.3g} mm, 95% CI [{ci['low']:+.3g}, "
    )
    same = paired_gates("benchmark", poses, found["brief"], found["brief"], error_margin_mm=0.0, convergence_margin=0.0)
    assert all(gate["passed"] for gate in same.values())  # a model is never worse than itself
    assert same["network_error_ci_benchmark"]["ci"]["high"] == 0.0


def test_the_cost_gates_stop_a_costlier_challenger_and_pass_an_equal_one(models, robot):
    """The briefly trained network's guesses lie farther from the poses, so the refinement takes more iterations and
    falls back to the wide retry or the global search more often: beyond the nightly margins."""
    q, _ = quick_model.nominal_samples(robot, 200, seed=5)
    found = {name: CascadeEstimator(robot, network).estimate(q) for name, network in models.items()}
    margins = {"iterations_margin": ITERATIONS_MARGIN, "fallback_margin": FALLBACK_MARGIN}
    costlier = cost_gates("benchmark", found["brief"], found["longer"], **margins)
    assert set(costlier) == {"iterations_ci_benchmark", "fallback_ci_benchmark"}
    brief, longer = found["brief"], found["longer"]
    more = costlier["iterations_ci_benchmark"]
    assert more["ci"]["mean"] == pytest.approx(brief.iterations.mean() - longer.iterations.mean(), abs=1e-12)
    assert more["threshold"] == pytest.approx(ITERATIONS_MARGIN * longer.iterations.mean(), abs=1e-12)
    assert more["ci"]["high"] > more["threshold"] and not more["passed"]
    assert more["value"].startswith(f"challenger - champion {more['ci']['mean']:+.3g} iterations, 95% CI [")
    fallback = costlier["fallback_ci_benchmark"]
    share = np.mean(brief.stage >= WIDE) - np.mean(longer.stage >= WIDE)
    assert fallback["ci"]["mean"] == pytest.approx(share, abs=1e-12) and fallback["ci"]["high"] > FALLBACK_MARGIN
    assert not fallback["passed"]
    cheaper = cost_gates("benchmark", found["longer"], found["brief"], **margins)
    assert all(gate["passed"] for gate in cheaper.values())
    same = cost_gates("benchmark", found["brief"], found["brief"], iterations_margin=0.0, fallback_margin=0.0)
    assert all(gate["passed"] and gate["ci"]["low"] == gate["ci"]["high"] == 0.0 for gate in same.values())


def test_held_out_field_samples_are_those_of_new_logs_in_validation_and_test(models, robot, tmp_path):
    """Three logs of one length: the last in the seeded order lands in validation (its middle lies past 80% of the
    field samples), and is held out from a champion trained on the recipe alone."""
    from pipeline.recipe import load_recipe
    from pipeline.store import BuildOptions, Store
    from recorder.simulate import CLEAN
    from testkit.fieldlog import write_truth_log
    from tests.conftest import PAPER_YAML
    from tests.pipeline.helpers import write_recipe
    from tests.training.test_drift import _truth
    from training.retrain import _held_out_field

    recipe = load_recipe(write_recipe(tmp_path, configurations__count=10, poses__per_configuration=20))
    (tmp_path / "logs").mkdir()
    logs = [write_truth_log(tmp_path / "logs" / f"{k}.mcap", PAPER_YAML, _truth(robot, np.zeros(4), 1.0), seed=k,
                            imperfections=CLEAN) for k in range(3)]  # fmt: skip
    store = Store(tmp_path / "store")
    alone, _ = store.build(recipe, BuildOptions())
    mixed, _ = store.build(recipe, BuildOptions(logs=tuple(logs)))
    champion = tmp_path / "champion"
    shutil.copytree(models["brief"].folder, champion)
    card = json.loads((champion / "card.json").read_text())
    (champion / "card.json").write_text(json.dumps(card | {"dataset": {"id": alone["id"], "recipe": "small"}}))
    held = _held_out_field(store, mixed["id"], champion)
    counts = mixed["counts"]["field"]
    assert counts["validation"] > 0 and counts["test"] == 0 and len(held.q) == counts["validation"]
    (champion / "card.json").write_text(json.dumps(card | {"dataset": {"id": "ab" * 32, "recipe": "elsewhere"}}))
    assert _held_out_field(store, mixed["id"], champion) is None  # the champion's dataset is not in this store
