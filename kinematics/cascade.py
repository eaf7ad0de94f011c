"""The cascaded estimator: the pose network's guess, refined by least squares to the exact pose.

The network (`kinematics.network`) puts the guess in the basin of the true pose; the
refinement (`kinematics.fk.refine`) takes it to the pose whose inverse kinematics matches the
lengths. A pose is reported only where the refinement says CONVERGED, never the guess.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from cablesquad.errors import UserError
from kinematics.fk import RESIDUAL_TOL_M, RETRIED, Verdict, refine
from kinematics.lm_scalar import levenberg_marquardt_one
from kinematics.network import INPUTS, PoseNetwork
from kinematics.robot import Robot

NETWORK, WARM = 0, 1  # which start a sample's solve came from (`start`)
VERDICTS = tuple(Verdict)  # by code, quicker than Verdict(code) on the one-sample path
NO_POSE = np.full(3, np.nan)
NO_POSE.flags.writeable = False
# A warm start is trusted within twice the refinement's retry radius of the previous pose, the
# neighbourhood `fk.refine` trusts its retries in; beyond it the network's guess is used.
WARM_REACH = (0.04, 0.04, math.radians(10.0))
# Where the refinement from the guess and its near retries fails, the guess was outside that
# neighbourhood (the network's worst 0.1% on the envelope recipe are 1-6 cm and 10-30 deg off):
# one wider search around it follows. Either way only a CONVERGED pose is reported.
WIDE_RETRY_M, WIDE_RETRY_DEG = 0.1, 25.0


@dataclass(slots=True)
class CascadeResult:
    """Per sample: `poses` NaN wherever `verdict` is not CONVERGED; `guesses` the network's
    output (NaN where a stream did not need it); `seconds` the solve time (a batch's time / N);
    `start` NETWORK or WARM."""

    poses: np.ndarray
    guesses: np.ndarray
    residual: np.ndarray
    iterations: np.ndarray
    verdict: np.ndarray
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
    """One sample's estimate: `pose` (3,) NaN unless `verdict` is CONVERGED, `guess` (3,) the network's output."""

    pose: np.ndarray
    guess: np.ndarray
    residual: float
    iterations: int
    verdict: Verdict
    seconds: float
    start: int = NETWORK

    @property
    def converged(self) -> bool:
        return self.verdict == Verdict.CONVERGED


class RobotMismatch(UserError):
    """A network trained for another robot config than the one it is asked to serve."""


class CascadeEstimator:
    """Network guess plus Levenberg-Marquardt refinement, for one robot and a network trained for it."""

    def __init__(self, robot: Robot, network: PoseNetwork, *, residual_tol: float = RESIDUAL_TOL_M, max_iter: int = 200) -> None:
        if network.robot_hash != robot.content_hash:
            trained_for = network.card.get("robot", {}).get("name", "?")
            raise RobotMismatch(
                f"network {network.version} was trained for robot {trained_for!r} (content hash "
                f"{network.robot_hash}), not for robot {robot.config.name!r} (content hash {robot.content_hash})"
            )
        self.robot = robot
        self.network = network
        self.residual_tol = residual_tol
        self.max_iter = max_iter

    def estimate(self, q: np.ndarray) -> CascadeResult:
        """Poses for a batch q (N, 10): the network's guesses, refined together (vectorised)."""
        q = _as_inputs(q)
        n = len(q)
        start = time.perf_counter()
        guesses = self.network.predict(q)
        fk = refine(self.robot, q[:, :4], q[:, 4:], guesses, residual_tol=self.residual_tol, max_iter=self.max_iter)
        wide = np.flatnonzero(np.isin(fk.verdict, RETRIED))
        if wide.size:
            again = self._wide(q[wide], guesses[wide])
            fk.iterations[wide] += again.iterations
            for field in ("poses", "iterates", "residual", "verdict"):
                getattr(fk, field)[wide] = getattr(again, field)
        seconds = np.full(n, (time.perf_counter() - start) / max(n, 1))
        return CascadeResult(fk.poses, guesses, fk.residual, fk.iterations, fk.verdict, seconds, np.full(n, NETWORK, np.int8))

    def _wide(self, q: np.ndarray, guesses: np.ndarray):
        """The refinement with the wide retry radius, for samples whose near search failed."""
        return refine(
            self.robot,
            q[:, :4],
            q[:, 4:],
            guesses,
            residual_tol=self.residual_tol,
            max_iter=self.max_iter,
            retry_radius_m=WIDE_RETRY_M,
            retry_radius_deg=WIDE_RETRY_DEG,
        )

    def estimate_one(self, q: np.ndarray) -> CascadeSample:
        """The pose for one q (10,), the control loop's path: scalar refinement, no batch overhead."""
        start = time.perf_counter()
        q = np.asarray(q, dtype=float)
        if q.shape != (len(INPUTS),):
            raise ValueError(f"q ({', '.join(INPUTS)}): expected shape (10,), got shape {q.shape}")
        guess = self.network.predict_one(q)
        pose, residual, iterations, verdict = self._refine_one(q, guess)
        return CascadeSample(pose, guess, residual, iterations, verdict, time.perf_counter() - start)

    def stream(self, q: np.ndarray, warm_start: bool = True) -> CascadeResult:
        """Samples q (N, 10) one at a time in order, as a control loop sees them. With
        `warm_start`, each solve starts from the previous converged pose, and falls back to the
        network's guess whenever that does not converge within `WARM_REACH` of it."""
        q = _as_inputs(q)
        n = len(q)
        poses, guesses = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
        residual, seconds = np.full(n, np.nan), np.zeros(n)
        iterations = np.zeros(n, dtype=np.int64)
        verdict = np.full(n, Verdict.INVALID_INPUT, dtype=np.int8)
        start = np.full(n, NETWORK, dtype=np.int8)
        previous = None
        for i, row in enumerate(q):
            began = time.perf_counter()
            spent = 0
            if warm_start and previous is not None:
                x, res, its, v = levenberg_marquardt_one(self.robot, row[:4], row[4:], previous, self.residual_tol, self.max_iter)
                if v == Verdict.CONVERGED and _within_reach(x, previous):
                    previous = np.array(x)
                    poses[i], residual[i], iterations[i], verdict[i], start[i] = previous, res, its, v, WARM
                    seconds[i] = time.perf_counter() - began
                    continue
                spent = its
            guesses[i] = self.network.predict_one(row)
            pose, residual[i], its, verdict[i] = self._refine_one(row, guesses[i])
            iterations[i] = spent + its
            previous = pose if verdict[i] == Verdict.CONVERGED else None
            poses[i] = pose
            seconds[i] = time.perf_counter() - began
        return CascadeResult(poses, guesses, residual, iterations, verdict, seconds, start)

    def _refine_one(self, q: np.ndarray, initial: np.ndarray):
        """(pose, residual, iterations, verdict) of one sample's refinement; a solve that ends
        in a wrong local minimum goes through `fk.refine`, which retries around the guess."""
        x, residual, iterations, verdict = levenberg_marquardt_one(
            self.robot, q[:4], q[4:], initial, self.residual_tol, self.max_iter
        )
        if verdict in RETRIED and iterations < self.max_iter:
            fk = refine(
                self.robot, q[None, :4], q[None, 4:], initial[None], residual_tol=self.residual_tol, max_iter=self.max_iter
            )
            return fk.poses[0], float(fk.residual[0]), int(fk.iterations[0]), VERDICTS[fk.verdict[0]]
        pose = np.array(x) if verdict == Verdict.CONVERGED else NO_POSE.copy()
        return pose, residual, iterations, VERDICTS[verdict]


def _within_reach(x, previous) -> bool:
    return (
        abs(x[0] - previous[0]) <= WARM_REACH[0]
        and abs(x[1] - previous[1]) <= WARM_REACH[1]
        and abs(x[2] - previous[2]) <= WARM_REACH[2]
    )


def _as_inputs(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != len(INPUTS):
        raise ValueError(f"q ({', '.join(INPUTS)}): expected an array of shape (N, 10), got shape {q.shape}")
    return q
