"""A trained pose network for the estimator tests (trained once per session, a few seconds)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kinematics.cascade import CascadeEstimator
from kinematics.network import PoseNetwork
from testkit.quick_model import nominal_envelope, train, write_artifact


@pytest.fixture(scope="session")
def trained_state(robot) -> dict[str, torch.Tensor]:
    """10 -> 64 -> 64 -> 3 tanh on 40,000 IK samples of the nominal configuration."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return train(robot, hidden=(64, 64), activation="tanh")
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def artifact(trained_state, robot, tmp_path_factory):
    """The trained network as a model artifact folder, its card recording the nominal training envelope."""
    return write_artifact(tmp_path_factory.mktemp("artifact") / "model", trained_state, "tanh", robot, nominal_envelope(robot))


@pytest.fixture(scope="session")
def network(artifact) -> PoseNetwork:
    """The artifact's network in float64, for comparisons at 1e-12 (float32 is the default)."""
    return PoseNetwork(artifact, dtype=np.float64)


@pytest.fixture(scope="session")
def estimator(robot, network) -> CascadeEstimator:
    return CascadeEstimator(robot, network)
