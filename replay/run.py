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
from recorder.reader import LogStreams, alignment_spread, read_log_noting_damage, synchronise
from replay.results import ReplayResult, as_replay


class ReplayError(UserError):
    """A log that cannot be replayed with the given model and robot, and why."""


@dataclass(frozen=True)
class LogReplay:
    """A replay and what the crew must know about the log it came from."""

    result: ReplayResult
    streams: LogStreams
    warnings: list[str] = field(default_factory=list)


def open_log(path: Path, robot: Robot) -> tuple[LogStreams, list[str]]:
    """Read a log (a damaged one as far as it is intact, with a warning) recorded with `robot`."""
    try:
        streams, notes = read_log_noting_damage(path)
    except UserError as exc:
        raise ReplayError(str(exc)) from None
    except (OSError, ValueError) as exc:
        raise ReplayError(f"{path}: cannot read the log ({exc})") from None
    logged = streams.run.get("robot_config_hash")
    if logged != robot.content_hash:
        raise ReplayError(
            f"{path}: recorded with robot config {str(logged)[:12]}, but the robot given is "
            f"{robot.config.name!r} ({robot.content_hash[:12]})"
        )
    return streams, notes


def timeline(streams: LogStreams) -> np.ndarray:
    """The sample times: the reference tracker's where there is one (so every estimate has a
    truth to meet), else those of the first encoder stream with samples (l1 normally)."""
    if streams.has_reference:
        return np.unique(streams.reference_times)
    recorded = [t for t, _ in streams.joints.values() if len(t)]
    return np.unique(recorded[0]) if recorded else np.empty(0, dtype=np.int64)


def stream_faults(streams: LogStreams) -> list[str]:
    """What is wrong with a log's measurement streams, in words a crew can act on."""
    notes = []
    missing = [name for name, (t, _) in streams.joints.items() if len(t) < 2]
    if missing:
        notes.append(
            f"no measurements of {', '.join(missing)} in the log: every sample lacks them and is reported as invalid input"
        )
    for name, (_, values) in streams.joints.items():
        bad = int(np.sum(~np.isfinite(values)))
        if bad:
            notes.append(f"{bad} non-finite values of {name}: the samples that use them are reported as invalid input")
    for name, (count, step) in streams.backwards.items():
        notes.append(
            f"time goes backwards in {name}: {count} samples stamped up to {step:.3f} s before ones already "
            "logged are left out (a source clock set back); the rest is replayed in time order"
        )
    bad_reference = int(np.sum(~np.all(np.isfinite(streams.reference_poses), axis=1)))
    if bad_reference:
        notes.append(f"{bad_reference} non-finite reference poses: those samples are left out of the error statistics")
    return notes


def replay_log(
    path: Path,
    robot: Robot,
    estimator: CascadeEstimator,
    *,
    warm_start: bool = True,
    baseline: bool = False,
    max_gap_s: float = 0.25,
    seed: int = 0,
) -> LogReplay:
    """Every sample of the log through the estimator, one at a time."""
    streams, notes = open_log(path, robot)
    notes += stream_faults(streams)
    times = timeline(streams)
    if not len(times):
        raise ReplayError(f"{path}: no encoder samples to replay")
    q, valid = synchronise(streams, times, max_gap_s)
    spread = alignment_spread(streams, times, estimator.noise.timing_s)
    if not valid.all():
        notes.append(
            f"{int((~valid).sum())} of {len(times)} samples lack encoder readings on both sides (before the first, "
            f"after the last, or in a gap > {max_gap_s} s) and are reported as invalid input"
        )
    reference = None
    if streams.has_reference:
        _, first = np.unique(streams.reference_times, return_index=True)
        reference = streams.reference_poses[first]
    return LogReplay(
        estimate(
            path.stem,
            times,
            q,
            estimator,
            reference,
            warm_start=warm_start,
            baseline=baseline,
            seed=seed,
            spread=spread,
            time_series=True,
        ),
        streams,
        notes,
    )


def estimate(
    name: str,
    times: np.ndarray,
    q: np.ndarray,
    estimator: CascadeEstimator,
    reference: np.ndarray | None,
    *,
    warm_start: bool,
    baseline: bool,
    seed: int = 0,
    spread: np.ndarray | None = None,
    time_series: bool = False,
) -> ReplayResult:
    """Network alone (every sample, even where the cascade warm-started), streaming cascade and
    optionally the baseline, the latter two judged by the estimator's acceptance, on samples q
    (N, 10); `spread` (N, 10) is the inputs' uncertainty from time alignment. With `time_series`
    (`times` in ns, a log's), a sample that fails the test is judged for its suspect cable against
    the last accepted one; dataset rows are no time series."""
    times_s = (np.asarray(times, dtype=np.int64) - times[0]) * 1e-9 if time_series and len(times) else None
    cascade = estimator.stream(q, warm_start=warm_start, spread=spread, times_s=times_s)
    network = estimator.network.predict(q)
    base = None
    if baseline:
        base = estimator.policy.judged(
            estimator.robot.forward_random_start(q[:, :4], q[:, 4:], seed=seed, residual_tol=math.inf), q[:, :4], q[:, 4:], spread
        )
    return as_replay(name, times, q, cascade, reference, network, base, estimator.policy.threshold)
