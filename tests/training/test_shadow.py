"""Shadow replay: two real networks (one trained 10x longer) replaying real simulated field logs, the table against
each model's own `replay_log` of the same log, a log that cannot be replayed, the cap, and the recording read back."""

from __future__ import annotations

import numpy as np
import pytest

from kinematics.cascade import CascadeEstimator
from kinematics.fk import Verdict
from kinematics.network import PoseNetwork
from kinematics.policy import WIDE
from recorder.simulate import CLEAN
from replay.run import replay_log
from testkit import quick_model
from testkit.fieldlog import write_field_log
from tests.conftest import PAPER_YAML
from tests.pipeline.test_sources_hostile import foreign_mcap
from tests.replay.test_view import Recording, views
from training.shadow import MODELS, SHADOW_GAP_S, shadow_markdown, shadow_replay, shadow_section, write_shadow_recording


@pytest.fixture(scope="module")
def models(tmp_path_factory, robot):
    folder = tmp_path_factory.mktemp("shadow-models")
    brief = quick_model.train(robot, hidden=(16,), samples=2000, steps=100, batch=256)
    longer = quick_model.train(robot, hidden=(16,), samples=2000, steps=1000, batch=256)
    return {
        "champion": quick_model.write_artifact(folder / "longer", longer, "tanh", robot),
        "challenger": quick_model.write_artifact(folder / "brief", brief, "tanh", robot),
    }


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("shadow-logs")
    return {
        "walk": write_field_log(folder / "walk.mcap", PAPER_YAML, 3.0, trajectory="walk", seed=1, imperfections=CLEAN),
        "foreign": foreign_mcap(folder / "foreign.mcap"),
        "zigzag": write_field_log(folder / "zigzag.mcap", PAPER_YAML, 2.0, trajectory="zigzag", seed=2, imperfections=CLEAN),
        "beyond the cap": folder / "never-read.mcap",  # does not exist: the cap leaves it unopened
    }


@pytest.fixture(scope="module")
def shadow(models, logs, robot):
    return shadow_replay(list(logs.values()), robot, models, residual_tol=None, max_logs=3)


@pytest.fixture(scope="module")
def own(models, logs, robot):
    """Each model's own replay of each good log, by log and model."""
    return {
        name: {
            label: replay_log(logs[name], robot, CascadeEstimator(robot, PoseNetwork(folder))).result
            for label, folder in models.items()
        }
        for name in ("walk", "zigzag")
    }


def rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values**2)))


def test_the_shadow_table_is_each_model_s_own_replay_of_the_log(shadow, own, logs):
    section = shadow_section(shadow)
    assert list(section["logs"]) == [str(logs["walk"]), str(logs["zigzag"])]
    markdown = "\n".join(shadow_markdown(section, "run-shadow.rrd"))
    for name, runs in own.items():
        for label, result in runs.items():
            row = section["logs"][str(logs[name])][label]
            converged = result.verdict == Verdict.CONVERGED
            counts = {v: int(np.sum(result.verdict == v)) for v in (Verdict.AMBIGUOUS, Verdict.NOT_CONVERGED)}
            network = np.hypot(*(result.network[:, :2] - result.reference[:, :2]).T) * 1e3
            cascade = np.hypot(*(result.cascade[converged, :2] - result.reference[converged, :2]).T) * 1e3
            assert row["samples"] == len(result) and row["converged"] == converged.mean()
            assert (row["verdicts"]["ambiguous"], row["verdicts"]["not_converged"]) == tuple(counts.values())
            assert row["iterations_median"] == np.median(result.iterations)
            assert row["fallback_share"] == np.mean(result.stage >= WIDE)
            assert row["network"]["position_rms_mm"] == pytest.approx(rms(network[np.isfinite(network)]), rel=1e-12)
            assert row["cascade"]["position_rms_mm"] == pytest.approx(rms(cascade), rel=1e-12)
            assert row["cascade"]["samples"] == converged.sum() and row["solve_us_median"] > 0 and row["replay_seconds"] > 0
            other = len(result) - converged.sum() - sum(counts.values())
            assert (
                f"| {logs[name].name} | {label} | {len(result):,} | {converged.mean():.2%} | {counts[Verdict.AMBIGUOUS]} "
                f"| {counts[Verdict.NOT_CONVERGED]} | {other} | {row['network']['position_rms_mm']:.3g} |"
            ) in markdown
    walk = section["logs"][str(logs["walk"])]  # the briefly trained network's guesses are the worse
    assert walk["challenger"]["network"]["phi_rms_deg"] > walk["champion"]["network"]["phi_rms_deg"]
    assert "Recording: `run-shadow.rrd`" in markdown


def test_a_log_that_cannot_be_replayed_is_named_and_the_cap_leaves_the_rest_unread(shadow, logs):
    section = shadow_section(shadow)
    assert list(section["failed"]) == [str(logs["foreign"])] and "no run metadata" in section["failed"][str(logs["foreign"])]
    assert section["left_out"] == [str(logs["beyond the cap"])] and section["max_logs"] == 3
    markdown = "\n".join(shadow_markdown(section, None))
    assert f"Not replayed (1):\n- `{logs['foreign']}`: no run metadata" in markdown
    assert f"Left out by the cap (1):\n- `{logs['beyond the cap']}`" in markdown
    assert shadow_markdown(None, None) == ["## Shadow replay", "", "No champion: nothing to replay the new logs against."]


def test_the_recording_holds_the_reference_and_both_models_over_time(shadow, own, robot, tmp_path):
    rec = Recording(write_shadow_recording(tmp_path / "shadow.rrd", robot, shadow))
    walk, zigzag = own["walk"]["champion"], own["zigzag"]["champion"]
    n = len(walk)
    for name in ("reference", *MODELS):
        assert {f"/scene/{name}/{part}" for part in ("platform", "position", "trajectory")} <= rec.entities
    assert len(rec.temporal["/scene/champion/platform"]) == n + len(zigzag)  # a row per sample, empty where no pose
    # the logs end to end: the zigzag's first sample SHADOW_GAP_S after the walk's last
    assert rec.seconds[n] == pytest.approx(walk.seconds[-1] + SHADOW_GAP_S, abs=1e-9)
    for label in MODELS:
        for first, result in ((0, own["walk"][label]), (n, own["zigzag"][label])):
            iterations = rec.series(f"/series/iterations/{label}")
            assert [iterations[first + k] for k in range(len(result))] == result.iterations.tolist()
            error = rec.series(f"/series/network_position_error_mm/{label}")
            expected = np.hypot(*(result.network[:, :2] - result.reference[:, :2]).T) * 1e3
            known = np.flatnonzero(np.isfinite(expected))
            np.testing.assert_allclose([error[first + k] for k in known], expected[known], rtol=1e-12)
            verdicts = rec.series(f"/series/verdict/{label}")
            assert [verdicts[first + k] for k in range(len(result))] == result.verdict.tolist()
    starts = rec.static["/shadow/logs"]["TextDocument:text"][0]
    assert f"| zigzag.mcap | {walk.seconds[-1] + SHADOW_GAP_S:.3f} | {n} | {len(zigzag):,} |" in starts
    shown = views(rec)
    overview = next(name for name, v in shown.items() if v["class"] == "2D")
    assert "champion's cascade (purple)" in overview and "challenger's cascade (orange)" in overview
    series = {v["origin"] for v in shown.values() if v["class"] == "TimeSeries"}
    assert series == {
        "series/network_position_error_mm",
        "series/network_phi_error_deg",
        "series/cascade_position_error_um",
        "series/cascade_phi_error_mdeg",
        "series/iterations",
        "series/verdict",
    }
