"""Replay of one log: synchronise its streams, run the network alone and the cascade (and
optionally the random-start baseline) on every sample, in the order a control loop sees them; a
time window at a time, each window estimated as soon as it is read, so a field log of hours is
never held whole."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cablesquad.errors import UserError
from kinematics.cascade import Accepted, CascadeEstimator, CascadeResult, latest_accepted
from kinematics.fk import Verdict
from kinematics.robot import Robot
from recorder.log_format import JOINT_NAMES
from recorder.windows import REPEATED, WINDOW_S, Tally, WindowedLog, open_windowed
from replay.results import ReplayResult, as_replay, concatenated

SOLVES = ("batch", "stream")  # all samples together, vectorised; or one at a time, as the control loop runs them


class ReplayError(UserError):
    """A log that cannot be replayed with the given model and robot, and why."""


@dataclass(frozen=True)
class LogReplay:
    """A replay, the robot file attached to its log, and what the crew must know about that log."""

    result: ReplayResult
    robot_yaml: bytes
    warnings: list[str] = field(default_factory=list)


@dataclass
class Carried:
    """What one window's estimation hands the next, so that a log's windows give the samples of the whole log at once:
    the log's first time (from which the estimator's times are counted), the last accepted sample (against which a
    failed sample's suspect cable is judged), the last sample's pose where it converged (a stream's warm start), and
    the baseline's random number generator (its random starts drawn in sample order)."""

    rng: np.random.Generator
    origin_ns: int | None = None
    accepted: Accepted | None = None
    previous: np.ndarray | None = None

    def seconds(self, times: np.ndarray) -> np.ndarray:
        """`times` (ns) in seconds since the log's first time (the first of these, at the first window)."""
        times = np.asarray(times, dtype=np.int64)
        if self.origin_ns is None:
            self.origin_ns = int(times[0])
        return (times - self.origin_ns) * 1e-9

    def advance(self, cascade: CascadeResult, times_s: np.ndarray | None) -> None:
        """Past a window whose cascade result (at `times_s`) is `cascade`."""
        converged = np.flatnonzero(cascade.verdict == Verdict.CONVERGED)
        self.accepted = latest_accepted(cascade, times_s, self.accepted)
        self.previous = cascade.poses[-1] if len(converged) and converged[-1] == len(cascade.verdict) - 1 else None


def open_log(path: Path, robot: Robot) -> tuple[WindowedLog, list[str]]:
    """Open a log (a damaged one as far as it is intact, with a warning) recorded with `robot`."""
    log, notes = open_windowed(path, ReplayError)
    logged = log.run.get("robot_config_hash")
    if logged != robot.content_hash:
        raise ReplayError(
            f"{path}: recorded with robot config {str(logged)[:12]}, but the robot given is "
            f"{robot.config.name!r} ({robot.content_hash[:12]})"
        )
    return log, notes


def stream_faults(tally: Tally) -> list[str]:
    """What is wrong with a log's measurement streams, in words a crew can act on."""
    notes = []
    missing = [name for name in JOINT_NAMES if tally.readings[name] < 2]
    if missing:
        notes.append(
            f"no measurements of {', '.join(missing)} in the log: every sample lacks them and is reported as invalid input"
        )
    for name, bad in tally.non_finite.items():
        if bad:
            notes.append(f"{bad} non-finite values of {name}: the samples that use them are reported as invalid input")
    for name, (count, step) in tally.backwards.items():
        notes.append(
            f"time goes backwards in {name}: {count} samples stamped up to {step:.3f} s before ones already "
            "logged are left out (a source clock set back); the rest is replayed in time order"
        )
    if tally.repeated_reference:
        notes.append(f"{tally.repeated_reference} {REPEATED}")
    if tally.bad_reference:
        notes.append(f"{tally.bad_reference} non-finite reference poses: those samples are left out of the error statistics")
    return notes


class WindowedReplay:
    """One log replayed `window_s` at a time (`results`, see `estimate`): the log is read and synchronised a window
    at a time (recorder/windows.py: the same samples as the whole log at once) and each window estimated as soon as
    it is read, with what the estimator carries across a window's edge (`Carried`), so that only one window is held.
    Opening refuses a log recorded with another robot (ReplayError); `warnings` are complete once every window is."""

    def __init__(
        self,
        path: Path,
        robot: Robot,
        estimator: CascadeEstimator,
        *,
        solve: str = "batch",
        warm_start: bool = True,
        baseline: bool = False,
        max_gap_s: float = 0.25,
        seed: int = 0,
        window_s: float = WINDOW_S,
    ) -> None:
        if solve not in SOLVES:
            raise ValueError(f"solve: expected one of {', '.join(SOLVES)}, got {solve!r}")
        self.path, self.estimator = Path(path), estimator
        self.log, self.notes = open_log(self.path, robot)
        self.solve, self.warm_start, self.baseline = solve, warm_start, baseline
        self.max_gap_s, self.seed, self.window_s = max_gap_s, seed, window_s
        self.samples = self.invalid = 0

    @property
    def name(self) -> str:
        return self.path.stem

    @property
    def robot_yaml(self) -> bytes:
        """The robot file attached to the log."""
        return self.log.robot_yaml

    def results(self) -> Iterator[ReplayResult]:
        """Each window's replay, in time order; a ReplayError after the last when the log had no sample."""
        carried = Carried(np.random.default_rng(self.seed))
        for window in self.log.windows(self.window_s, self.max_gap_s, self.estimator.noise.timing_s):
            self.samples += len(window.times)
            self.invalid += int((~window.valid).sum())
            yield estimate(
                self.name,
                window.times,
                window.q,
                self.estimator,
                window.reference,
                spread=window.spread,
                time_series=True,
                solve=self.solve,
                warm_start=self.warm_start,
                baseline=self.baseline,
                carried=carried,
            )
        if not self.samples:
            raise ReplayError(f"{self.path}: no encoder samples to replay")

    @property
    def warnings(self) -> list[str]:
        """What the crew must know about the log: its damage, its streams' faults, its samples without input."""
        notes = self.notes + stream_faults(self.log.tally)
        if self.invalid:
            notes.append(
                f"{self.invalid} of {self.samples} samples lack encoder readings on both sides (before the first, "
                f"after the last, or in a gap > {self.max_gap_s} s) and are reported as invalid input"
            )
        return notes


def replay_log(
    path: Path,
    robot: Robot,
    estimator: CascadeEstimator,
    *,
    solve: str = "batch",
    warm_start: bool = True,
    baseline: bool = False,
    max_gap_s: float = 0.25,
    seed: int = 0,
    window_s: float = WINDOW_S,
) -> LogReplay:
    """Every sample of a (small) log through the estimator, as `WindowedReplay` gives them, held as one replay."""
    replay = WindowedReplay(
        path,
        robot,
        estimator,
        solve=solve,
        warm_start=warm_start,
        baseline=baseline,
        max_gap_s=max_gap_s,
        seed=seed,
        window_s=window_s,
    )
    return LogReplay(concatenated(list(replay.results())), replay.robot_yaml, replay.warnings)


def estimate(
    name: str,
    times: np.ndarray,
    q: np.ndarray,
    estimator: CascadeEstimator,
    reference: np.ndarray | None,
    *,
    warm_start: bool,
    baseline: bool,
    solve: str = "batch",
    seed: int = 0,
    spread: np.ndarray | None = None,
    time_series: bool = False,
    carried: Carried | None = None,
) -> ReplayResult:
    """Network alone (every sample, even where the cascade warm-started), cascade and optionally
    the baseline, the latter two judged by the estimator's acceptance, on samples q (N, 10).
    `solve` "batch" refines every sample together, vectorised; "stream" one at a time in order, as
    the control loop does (with `warm_start`, from the previous pose), each solve timed. Both give
    the same verdicts and poses (the refinement policy's contract); a batch's solve time is its
    share per sample. `spread` (N, 10) is the inputs' uncertainty from time alignment. With
    `time_series` (`times` in ns, a log's), a sample that fails the test is judged for its suspect
    cable against the last accepted one; dataset rows are no time series. `carried` goes on from
    the previous window of the same log (and is advanced past this one)."""
    if solve not in SOLVES:
        raise ValueError(f"solve: expected one of {', '.join(SOLVES)}, got {solve!r}")
    carried = carried or Carried(np.random.default_rng(seed))
    times_s = carried.seconds(times) if time_series and len(times) else None
    if solve == "batch":
        cascade = estimator.estimate(q, spread, times_s, carried.accepted)
        network = cascade.guesses
    else:
        cascade = estimator.stream(q, warm_start, spread, times_s, carried.previous, carried.accepted)
        network = estimator.network.predict(q)
    base = None
    if baseline:
        random = estimator.robot.forward_random_start(q[:, :4], q[:, 4:], seed=carried.rng, residual_tol=math.inf)
        base = estimator.policy.judged(random, q[:, :4], q[:, 4:], spread)
    carried.advance(cascade, times_s)
    return as_replay(name, times, q, cascade, reference, network, base, estimator.policy.threshold, solve)
