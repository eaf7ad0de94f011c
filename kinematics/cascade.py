"""The cascaded estimator: the pose network's guess, refined by least squares to the exact pose.

The network (`kinematics.network`) puts the guess in the basin of the true pose; the refinement
policy (`kinematics.policy`) takes it to the pose whose inverse kinematics matches the lengths,
judges it against the sensors' noise model and gives every converged pose its covariance. A
pose is reported only where the policy says CONVERGED, never the guess.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np

from cablesquad.errors import UserError
from kinematics.fk import Verdict
from kinematics.names import INPUTS
from kinematics.network import PoseNetwork
from kinematics.noise import NoiseModel
from kinematics.policy import RefinementPolicy, Solutions
from kinematics.robot import Robot

NETWORK, WARM = 0, 1  # which start a sample's solve came from (`start`)


@dataclass(slots=True)
class CascadeResult:
    """Per sample: `poses` (N, 3) and `covariance` (N, 3, 3) NaN wherever `verdict` is not
    CONVERGED; `guesses` the network's output (NaN where a stream did not need it); `statistic`
    the acceptance test's T; `stage` how far the policy went (kinematics.policy FIRST .. GLOBAL);
    `seconds` the solve time (a batch's time / N); `start` NETWORK or WARM."""

    poses: np.ndarray
    covariance: np.ndarray
    guesses: np.ndarray
    residual: np.ndarray
    statistic: np.ndarray
    iterations: np.ndarray
    verdict: np.ndarray
    stage: np.ndarray
    seconds: np.ndarray
    start: np.ndarray

    @property
    def converged(self) -> np.ndarray:
        return self.verdict == Verdict.CONVERGED

    def counts(self) -> dict[str, int]:
        """How many samples got each verdict."""
        return {v.name.lower(): int(np.sum(self.verdict == v)) for v in Verdict}


@dataclass(slots=True)
class CascadeSample:
    """One sample's estimate: `pose` (3,) and `covariance` (3, 3) NaN unless `verdict` is
    CONVERGED, `guess` (3,) the network's output."""

    pose: np.ndarray
    covariance: np.ndarray
    guess: np.ndarray
    residual: float
    statistic: float
    iterations: int
    verdict: Verdict
    stage: int
    seconds: float
    start: int = NETWORK

    @property
    def converged(self) -> bool:
        return self.verdict == Verdict.CONVERGED


class RobotMismatch(UserError):
    """A network trained for another robot config than the one it is asked to serve."""


class CascadeEstimator:
    """Network guess plus the refinement policy, for one robot and a network trained for it.

    `noise` defaults to the robot file's noise model; `residual_tol` (m, RMS) is the expert
    override of the statistical test; `max_solve_s` caps one sample's time in `estimate_one`
    and `stream` (a sample cut short is NOT_CONVERGED)."""

    def __init__(
        self,
        robot: Robot,
        network: PoseNetwork,
        *,
        noise: NoiseModel | None = None,
        residual_tol: float | None = None,
        max_iter: int = 200,
        max_solve_s: float | None = None,
    ) -> None:
        if network.robot_hash != robot.content_hash:
            trained_for = network.card.get("robot", {}).get("name", "?")
            raise RobotMismatch(
                f"network {network.version} was trained for robot {trained_for!r} (content hash "
                f"{network.robot_hash}), not for robot {robot.config.name!r} (content hash {robot.content_hash})"
            )
        self.robot = robot
        self.network = network
        self.policy = RefinementPolicy(
            robot, noise or robot.noise, residual_tol=residual_tol, max_iter=max_iter, max_solve_s=max_solve_s
        )

    @property
    def noise(self) -> NoiseModel:
        return self.policy.noise

    def estimate(self, q: np.ndarray, spread: np.ndarray | None = None) -> CascadeResult:
        """Poses for a batch q (N, 10): the network's guesses, refined together (vectorised).
        `spread` (N, 10) adds a standard deviation to each input beyond the noise model (m, rad),
        e.g. from aligning the streams in time."""
        q = _as_inputs(q)
        n = len(q)
        began = time.perf_counter()
        guesses = self.network.predict(q)
        found = self.policy.solve_batch(q[:, :4], q[:, 4:], guesses, spread)
        seconds = np.full(n, (time.perf_counter() - began) / max(n, 1))
        return _result(found, guesses, seconds, np.full(n, NETWORK, np.int8))

    def estimate_one(self, q: np.ndarray, spread: np.ndarray | None = None) -> CascadeSample:
        """The pose for one q (10,), the control loop's path: scalar refinement, no batch overhead."""
        began = time.perf_counter()
        q = np.asarray(q, dtype=float)
        if q.shape != (len(INPUTS),):
            raise ValueError(f"q ({', '.join(INPUTS)}): expected shape (10,), got shape {q.shape}")
        guess = self.network.predict_one(q)
        found = self.policy.solve_one(q[:4], q[4:], guess, spread=spread)
        return CascadeSample(
            found.pose,
            found.covariance,
            guess,
            found.residual,
            found.statistic,
            found.iterations,
            found.verdict,
            found.stage,
            time.perf_counter() - began,
        )

    def stream(self, q: np.ndarray, warm_start: bool = True, spread: np.ndarray | None = None) -> CascadeResult:
        """Samples q (N, 10) one at a time in order, as a control loop sees them. With
        `warm_start`, each solve starts from the previous converged pose, and falls back to the
        network's guess whenever that does not settle within the policy's WARM_REACH of it."""
        q = _as_inputs(q)
        n = len(q)
        out = Solutions.empty(n)
        guesses, seconds = np.full((n, 3), np.nan), np.zeros(n)
        start = np.full(n, NETWORK, dtype=np.int8)
        previous = None
        for i, row in enumerate(q):
            began = time.perf_counter()
            extra = None if spread is None else spread[i]
            warm = previous if warm_start else None
            found = self.policy.solve_one(row[:4], row[4:], functools.partial(self.network.predict_one, row), warm, extra)
            if found.guess is not None:
                guesses[i] = found.guess
            start[i] = WARM if found.warm else NETWORK
            out.poses[i], out.covariance[i], out.residual[i], out.statistic[i] = (
                found.pose,
                found.covariance,
                found.residual,
                found.statistic,
            )
            out.iterations[i], out.verdict[i], out.stage[i] = found.iterations, found.verdict, found.stage
            previous = found.pose if found.verdict == Verdict.CONVERGED else None
            seconds[i] = time.perf_counter() - began
        return _result(out, guesses, seconds, start)


def _result(found: Solutions, guesses: np.ndarray, seconds: np.ndarray, start: np.ndarray) -> CascadeResult:
    return CascadeResult(
        found.poses,
        found.covariance,
        guesses,
        found.residual,
        found.statistic,
        found.iterations,
        found.verdict,
        found.stage,
        seconds,
        start,
    )


def _as_inputs(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != len(INPUTS):
        raise ValueError(f"q ({', '.join(INPUTS)}): expected an array of shape (N, 10), got shape {q.shape}")
    return q
