"""Replay of one log: synchronise its streams, run the network alone and the cascade (and
optionally the random-start baseline) on every sample, in the order a control loop sees them."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cablesquad.errors import UserError
from kinematics.cascade import CascadeEstimator
from kinematics.robot import Robot
from recorder.log_format import JOINT_NAMES
from recorder.reader import noting_damage
from recorder.windows import Tally, WindowedLog
from replay.results import ReplayResult, as_replay

WINDOW_S = 60.0  # of log read and synchronised at a time
SOLVES = ("batch", "stream")  # all samples together, vectorised; or one at a time, as the control loop runs them


class ReplayError(UserError):
    """A log that cannot be replayed with the given model and robot, and why."""


@dataclass(frozen=True)
class LogReplay:
    """A replay, the robot file attached to its log, and what the crew must know about that log."""

    result: ReplayResult
    robot_yaml: bytes
    warnings: list[str] = field(default_factory=list)


def open_log(path: Path, robot: Robot) -> tuple[WindowedLog, list[str]]:
    """Open a log (a damaged one as far as it is intact, with a warning) recorded with `robot`."""
    try:
        log, notes = noting_damage(WindowedLog, path)
    except UserError as exc:
        raise ReplayError(str(exc)) from None
    except (OSError, ValueError) as exc:
        raise ReplayError(f"{path}: cannot read the log ({exc})") from None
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
    if tally.bad_reference:
        notes.append(f"{tally.bad_reference} non-finite reference poses: those samples are left out of the error statistics")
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
    """Every sample of the log through the estimator (`solve`: see `estimate`). The log is read and synchronised `window_s` of
    it at a time (recorder/windows.py: the same samples as the whole log at once), holding the samples, not the
    readings."""
    log, notes = open_log(path, robot)
    windows = list(log.windows(window_s, max_gap_s, estimator.noise.timing_s))
    notes += stream_faults(log.tally)
    if not windows:
        raise ReplayError(f"{path}: no encoder samples to replay")
    times, q, valid, spread = (np.concatenate([getattr(w, part) for w in windows]) for part in ("times", "q", "valid", "spread"))
    reference = np.concatenate([w.reference for w in windows if w.reference is not None]) if log.has_reference else None
    del windows
    if not valid.all():
        notes.append(
            f"{int((~valid).sum())} of {len(times)} samples lack encoder readings on both sides (before the first, "
            f"after the last, or in a gap > {max_gap_s} s) and are reported as invalid input"
        )
    result = estimate(
        path.stem,
        times,
        q,
        estimator,
        reference,
        solve=solve,
        warm_start=warm_start,
        baseline=baseline,
        seed=seed,
        spread=spread,
        time_series=True,
    )
    return LogReplay(result, log.robot_yaml, notes)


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
) -> ReplayResult:
    """Network alone (every sample, even where the cascade warm-started), cascade and optionally
    the baseline, the latter two judged by the estimator's acceptance, on samples q (N, 10).
    `solve` "batch" refines every sample together, vectorised; "stream" one at a time in order, as
    the control loop does (with `warm_start`, from the previous pose), each solve timed. Both give
    the same verdicts and poses (the refinement policy's contract); a batch's solve time is its
    share per sample. `spread` (N, 10) is the inputs' uncertainty from time alignment. With
    `time_series` (`times` in ns, a log's), a sample that fails the test is judged for its suspect
    cable against the last accepted one; dataset rows are no time series."""
    if solve not in SOLVES:
        raise ValueError(f"solve: expected one of {', '.join(SOLVES)}, got {solve!r}")
    times_s = (np.asarray(times, dtype=np.int64) - times[0]) * 1e-9 if time_series and len(times) else None
    if solve == "batch":
        cascade = estimator.estimate(q, spread, times_s)
        network = cascade.guesses
    else:
        cascade = estimator.stream(q, warm_start=warm_start, spread=spread, times_s=times_s)
        network = estimator.network.predict(q)
    base = None
    if baseline:
        base = estimator.policy.judged(
            estimator.robot.forward_random_start(q[:, :4], q[:, 4:], seed=seed, residual_tol=math.inf), q[:, :4], q[:, 4:], spread
        )
    return as_replay(name, times, q, cascade, reference, network, base, estimator.policy.threshold, solve)
