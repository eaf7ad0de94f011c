"""A slipping encoder in a replayed time series: named in samples.parquet, counted in summary.json
and in the printed summary (the attribution itself: tests/kinematics/test_suspect_cable.py)."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from kinematics.cascade import CascadeEstimator
from kinematics.network import PoseNetwork
from replay.cli import _print_summary
from replay.outputs import summary, write_parquet
from replay.run import estimate
from testkit.quick_model import train, write_artifact
from tests.kinematics.test_suspect_cable import SLIP, readings, walk

SLIPPED = 3  # the winch encoder that reads 20 mm long from sample SLIP on


@pytest.fixture(scope="module")
def estimator(robot, tmp_path_factory) -> CascadeEstimator:
    """A barely trained network (warm starts carry the stream; the policy's global search covers its guesses)."""
    state = train(robot, samples=2000, steps=50)
    return CascadeEstimator(robot, PoseNetwork(write_artifact(tmp_path_factory.mktemp("model") / "m", state, "tanh", robot)))


def test_the_suspect_cable_reaches_the_parquet_and_the_summary(robot, estimator, tmp_path, capsys):
    t, poses = walk(robot)
    times_ns = 1_800_000_000_000_000_000 + np.round(t * 1e9).astype(np.int64)
    q = readings(robot, poses, robot.noise, 5, SLIPPED, 20e-3)
    result = estimate("slip", times_ns, q, estimator, poses, warm_start=True, baseline=False, time_series=True)
    samples = pq.read_table(write_parquet(tmp_path / "samples.parquet", result)).to_pandas()
    named = samples["suspect_cable"].notna()
    assert np.flatnonzero(named).tolist() == [SLIP] and samples.loc[SLIP, "suspect_cable"] == SLIPPED
    assert (samples.loc[SLIP:, "verdict"] == "not_converged").all() and samples.loc[SLIP:, "cascade_x"].isna().all()
    report = summary(result)
    assert report["suspect_cables"] == {"1": 0, "2": 0, "3": 1, "4": 0}
    _print_summary(report, "slip")
    printed = " ".join(capsys.readouterr().out.split())
    assert "suspect cables (failed samples whose one inconsistent reading was named): cable 3: 1" in printed


def test_dataset_rows_are_no_time_series_and_name_no_one(robot, estimator):
    _, poses = walk(robot)
    q = readings(robot, poses, robot.noise, 5, SLIPPED, 20e-3)
    result = estimate("rows", np.arange(len(q)), q, estimator, poses, warm_start=False, baseline=False)
    assert summary(result)["suspect_cables"] == {"1": 0, "2": 0, "3": 0, "4": 0}
