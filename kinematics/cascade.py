"""The cascaded estimator: the pose network's guess, refined by least squares to the exact pose.

The network (`kinematics.network`) puts the guess in the basin of the true pose; the refinement
policy (`kinematics.policy`) takes it to the pose whose inverse kinematics matches the lengths,
judges it against the sensors' noise model and gives every converged pose its covariance. A
pose is reported only where the policy says CONVERGED, never the guess.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass

import numpy as np

from cablesquad.errors import UserError
from kinematics.fk import Verdict
from kinematics.names import INPUTS
from kinematics.network import BLOCK_ROWS, PoseNetwork
from kinematics.noise import NoiseModel
from kinematics.policy import RefinementPolicy, Solutions
from kinematics.robot import Robot
from kinematics.suspect import PLATFORM_MOTION, Prior

NETWORK, WARM = 0, 1  # which start a sample's solve came from (`start`)
Accepted = tuple[np.ndarray, np.ndarray, float]  # a time series' last accepted pose, its covariance and time (s)
# Samples `estimate` refines at once: a batch's memory is then a chunk's (its retries' and searches' starts), and, a
# whole number of the network's blocks, each chunk's guesses are the whole batch's.
CHUNK = 8 * BLOCK_ROWS


@dataclass(slots=True)
class CascadeResult:
    """Per sample: `poses` (N, 3) and `covariance` (N, 3, 3) NaN wherever `verdict` is not
    CONVERGED; `guesses` the network's output (NaN where a stream did not need it); `statistic`
    the acceptance test's T; `stage` how far the policy went (kinematics.policy FIRST .. GLOBAL);
    `seconds` the solve time (a chunk's time / its N); `start` NETWORK or WARM; `suspect_cable` 1-4
    where a sample that failed the test named the cable whose reading explains it, 0 elsewhere."""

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
    suspect_cable: np.ndarray

    @property
    def converged(self) -> np.ndarray:
        return self.verdict == Verdict.CONVERGED

    def counts(self) -> dict[str, int]:
        """How many samples got each verdict."""
        return {v.name.lower(): int(np.sum(self.verdict == v)) for v in Verdict}


@dataclass(slots=True)
class CascadeSample:
    """One sample's estimate: `pose` (3,) and `covariance` (3, 3) NaN unless `verdict` is
    CONVERGED, `guess` (3,) the network's output, `suspect_cable` 1-4 or None (as in `CascadeResult`)."""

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
    suspect_cable: int | None = None

    @property
    def converged(self) -> bool:
        return self.verdict == Verdict.CONVERGED


class RobotMismatch(UserError):
    """A network trained for another robot config than the one it is asked to serve."""


class CascadeEstimator:
    """Network guess plus the refinement policy, for one robot and a network trained for it.

    `noise` defaults to the robot file's noise model; `residual_tol` (m, RMS) is the expert
    override of the statistical test; `max_solve_s` caps one sample's time in `estimate_one`
    and `stream` (a sample cut short is NOT_CONVERGED); `motion` (m/s, rad/s) is how fast the
    platform may move, which grows a prior's uncertainty for `suspect_cable` (`kinematics.suspect`)."""

    def __init__(
        self,
        robot: Robot,
        network: PoseNetwork,
        *,
        noise: NoiseModel | None = None,
        residual_tol: float | None = None,
        max_iter: int = 200,
        max_solve_s: float | None = None,
        motion: tuple[float, float] = PLATFORM_MOTION,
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
            robot,
            noise or robot.noise,
            residual_tol=residual_tol,
            max_iter=max_iter,
            max_solve_s=max_solve_s,
            motion=motion,
            envelope=network.envelope,
        )

    @property
    def noise(self) -> NoiseModel:
        return self.policy.noise

    def estimate(
        self,
        q: np.ndarray,
        spread: np.ndarray | None = None,
        times_s: np.ndarray | None = None,
        accepted: Accepted | None = None,
    ) -> CascadeResult:
        """Poses for a batch q (N, 10): the network's guesses, refined together (vectorised), CHUNK samples at a time.
        `spread` (N, 10) adds a standard deviation to each input beyond the noise model (m, rad),
        e.g. from aligning the streams in time. With `times_s` (N,), samples in time order, a
        failed sample's prior for `suspect_cable` is the latest accepted sample before it
        (`accepted`: one before the batch, as the previous batch of a time series left it)."""
        q = _as_inputs(q)
        times = None if times_s is None else np.asarray(times_s, dtype=float)
        parts = []
        for first in range(0, max(len(q), 1), CHUNK):
            rows = slice(first, first + CHUNK)
            chunk_times = None if times is None else times[rows]
            part = self._estimate_chunk(q[rows], None if spread is None else spread[rows], chunk_times, accepted)
            accepted = latest_accepted(part, chunk_times, accepted)
            parts.append(part)
        return parts[0] if len(parts) == 1 else concatenated(parts)

    def _estimate_chunk(self, q: np.ndarray, spread, times_s, accepted: Accepted | None) -> CascadeResult:
        """`estimate` of one chunk; its solve time is shared out evenly over its samples."""
        began = time.perf_counter()
        guesses = self.network.predict(q)
        found = self.policy.solve_batch(q[:, :4], q[:, 4:], guesses, spread, times_s, accepted)
        seconds = np.full(len(q), (time.perf_counter() - began) / max(len(q), 1))
        return _result(found, guesses, seconds, np.full(len(q), NETWORK, np.int8))

    def estimate_one(self, q: np.ndarray, spread: np.ndarray | None = None, prior: Prior | None = None) -> CascadeSample:
        """The pose for one q (10,), the control loop's path: scalar refinement, no batch overhead.
        With `prior` (the last accepted pose, its covariance and age), a failed sample names its suspect cable."""
        began = time.perf_counter()
        q = np.asarray(q, dtype=float)
        if q.shape != (len(INPUTS),):
            raise ValueError(f"q ({', '.join(INPUTS)}): expected shape (10,), got shape {q.shape}")
        guess = self.network.predict_one(q)
        found = self.policy.solve_one(q[:4], q[4:], guess, spread=spread, prior=prior)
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
            suspect_cable=found.suspect_cable,
        )

    def stream(
        self,
        q: np.ndarray,
        warm_start: bool = True,
        spread: np.ndarray | None = None,
        times_s: np.ndarray | None = None,
        previous: np.ndarray | None = None,
        accepted: Accepted | None = None,
    ) -> CascadeResult:
        """Samples q (N, 10) one at a time in order, as a control loop sees them. With
        `warm_start`, each solve starts from the previous converged pose, and falls back to the
        network's guess whenever that does not settle within the policy's WARM_REACH of it. With
        `times_s` (N,), a sample that fails the test is judged for `suspect_cable` against the
        last accepted pose (whether or not warm starts are used). `previous` (the pose of the
        sample before the first, where it converged) and `accepted` go on from an earlier stream."""
        q = _as_inputs(q)
        n = len(q)
        out = Solutions.empty(n)
        guesses, seconds = np.full((n, 3), np.nan), np.zeros(n)
        start = np.full(n, NETWORK, dtype=np.int8)
        for i, row in enumerate(q):
            began = time.perf_counter()
            extra = None if spread is None else spread[i]
            warm = previous if warm_start else None
            prior = None if accepted is None or times_s is None else Prior(accepted[0], accepted[1], times_s[i] - accepted[2])
            found = self.policy.solve_one(row[:4], row[4:], functools.partial(self.network.predict_one, row), warm, extra, prior)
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
            out.suspect_cable[i] = found.suspect_cable or 0
            previous = found.pose if found.verdict == Verdict.CONVERGED else None
            if previous is not None and times_s is not None:
                accepted = (found.pose, found.covariance, float(times_s[i]))
            seconds[i] = time.perf_counter() - began
        return _result(out, guesses, seconds, start)


def latest_accepted(result: CascadeResult, times_s: np.ndarray | None, before: Accepted | None) -> Accepted | None:
    """The last accepted sample of `result` (at `times_s`): its pose, covariance and time; `before` where none is, or
    where there are no times."""
    converged = np.flatnonzero(result.converged)
    if times_s is None or not len(converged):
        return before
    k = int(converged[-1])
    return result.poses[k], result.covariance[k], float(times_s[k])


def concatenated(parts: list[CascadeResult]) -> CascadeResult:
    """Results of consecutive batches as one."""
    return CascadeResult(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(CascadeResult)))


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
        found.suspect_cable,
    )


def _as_inputs(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != len(INPUTS):
        raise ValueError(f"q ({', '.join(INPUTS)}): expected an array of shape (N, 10), got shape {q.shape}")
    return q
