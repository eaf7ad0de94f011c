"""`recorder record --estimate`, the estimator's side: a process of its own (`python -m recorder.live_estimate`,
started by `recorder.live_process`), so a solve never holds the receive loop's interpreter lock.

It reads batches of configuration readings on stdin and writes the records of its estimates on stdout (framed as
`recorder.live_process` says). It estimates on a grid of sample times at the stated rate, each as soon as every
joint has two readings after it (the bracket's far end and its neighbour, which the alignment spread reads), skipping
the oldest when it falls behind; it synchronises the streams there with the log reader's code (`synchronise`,
`alignment_spread`: replay's path) and runs `CascadeEstimator.estimate_one`. So a pose written live is the one the
estimator gives for the q (and spread) that replay builds at that time. The price is latency: two readings of the
slowest stream (0.2 s at the inclinometers' 10 Hz).
"""

from __future__ import annotations

import bisect
import os
import pickle
import sys
import threading
from dataclasses import dataclass
from itertools import chain
from pathlib import Path

import numpy as np

from cablesquad.errors import UserError
from kinematics.cascade import CascadeEstimator, CascadeSample
from kinematics.fk import Verdict
from kinematics.network import PoseNetwork
from kinematics.registry import ModelRegistry
from kinematics.robot import Robot
from kinematics.suspect import Prior
from recorder.live_process import Frames, write_item
from recorder.log_format import JOINT_NAMES, POSE_FRAME, TOPIC_ESTIMATED, TOPIC_ESTIMATOR_STATUS, pose_message, stamp
from recorder.reader import LogStreams, alignment_spread, forward_in_time, synchronise

MAX_GAP_S = 0.25  # as `replay run --max-gap`: no interpolation across a longer gap
WINDOW_NS = 1_000_000_000  # readings kept per joint: the brackets of the backlog's times, their neighbours, MAX_GAP_S
BACKLOG_S = 0.25  # sample times older than this behind the newest complete one are skipped, so latency cannot grow
ESTIMATOR_ID = "estimator"


def load_estimator(robot: Robot, registry: Path, model: str) -> CascadeEstimator:
    """The estimator for `robot` with model `model` (a version, prefix or alias) of `registry`, loaded as replay
    loads it; a registry without it, or a model trained for another robot, is refused with one line."""
    try:
        network = PoseNetwork(ModelRegistry(registry).resolve(model))
        return CascadeEstimator(robot, network)
    except UserError as exc:
        raise UserError(f"--estimate: {exc}; record without --estimate, or name a model of this robot (--model)") from None


@dataclass(frozen=True)
class LiveSample:
    """One live estimate: the sample time (ns, the recorder's clock), the q and alignment spread it used (as replay
    builds them at that time), and the estimator's answer."""

    time_ns: int
    q: np.ndarray
    spread: np.ndarray
    result: CascadeSample


class LiveEstimator:
    """Readings in (`observe`, from any thread), estimates out (`step`, then `records` of what it estimated)."""

    def __init__(self, estimator: CascadeEstimator, rate_hz: float, max_gap_s: float = MAX_GAP_S) -> None:
        self.estimator, self.period_s, self.max_gap_s = estimator, 1.0 / rate_hz, max_gap_s
        self.version = estimator.network.version
        self._pending: list[tuple[int, list[str], list[float]]] = []
        self._lock = threading.Lock()
        self._times = {name: np.empty(0, dtype=np.int64) for name in JOINT_NAMES}  # in arrival order
        self._values = {name: np.empty(0) for name in JOINT_NAMES}
        self._next_ns: int | None = None  # the next sample time of the grid
        self._accepted: tuple[np.ndarray, np.ndarray, int] | None = None

    def observe(self, readings: list[tuple[int, list[str], list[float]]]) -> None:
        """JointStates' readings (header stamp, names, positions), as the receive loop wrote them."""
        with self._lock:
            self._pending += readings

    def records(self, samples: list[LiveSample]) -> list[tuple[str, dict, int]]:
        """The log records (topic, message, publish time) of `samples`: a status for each, a pose for each CONVERGED one."""
        records = []
        for done in samples:
            records.append((TOPIC_ESTIMATOR_STATUS, self._status(done), done.time_ns))
            if done.result.converged:
                records.append(
                    (TOPIC_ESTIMATED, pose_message(done.time_ns, POSE_FRAME, *map(float, done.result.pose)), done.time_ns)
                )
        return records

    def step(self) -> list[LiveSample]:
        """Estimate at the grid's sample times that every joint's readings now complete (see the module's docstring)."""
        self._gather()
        streams = self._streams()
        if any(len(t) < 3 for t, _ in streams.joints.values()):
            return []
        complete = min(int(t[-2]) for t, _ in streams.joints.values())  # every earlier time: bracket and neighbours in
        period_ns = round(self.period_s * 1e9)
        if self._next_ns is None:
            self._next_ns = complete
        behind = max(0, (complete - self._next_ns - round(BACKLOG_S * 1e9)) // period_ns + 1)
        times = np.arange(self._next_ns + behind * period_ns, complete, period_ns, dtype=np.int64)
        if not len(times):
            return []
        self._next_ns = int(times[-1]) + period_ns
        q = synchronise(streams, times, self.max_gap_s)[0]
        spread = alignment_spread(streams, times, self.estimator.noise.timing_s)
        return [self._estimate(int(t_ns), q[i], spread[i]) for i, t_ns in enumerate(times)]

    def _estimate(self, t_ns: int, q: np.ndarray, spread: np.ndarray) -> LiveSample:
        """One sample through the estimator, its prior (for a suspect cable) the last accepted live pose."""
        prior = None if self._accepted is None else Prior(self._accepted[0], self._accepted[1], (t_ns - self._accepted[2]) * 1e-9)
        result = self.estimator.estimate_one(q, spread, prior)
        if result.converged:
            self._accepted = result.pose, result.covariance, t_ns
        return LiveSample(t_ns, q, spread, result)

    def _gather(self) -> None:
        """Append the readings handed over to the per-joint windows, dropping those older than WINDOW_NS. Whole
        batches at a time, in numpy: at the rated load this runs on thousands of readings a step."""
        with self._lock:
            pending, self._pending = self._pending, []
        if not pending:
            return
        stamps, names, positions = zip(*pending, strict=True)
        counts = np.fromiter(map(len, names), dtype=np.intp, count=len(names))
        flat_names = np.array(list(chain.from_iterable(names)))
        flat_times = np.repeat(np.array(stamps, dtype=np.int64), counts)
        flat_values = np.fromiter(chain.from_iterable(positions), dtype=float)  # as long as flat_names, or an error
        for name in JOINT_NAMES:
            mine = flat_names == name
            if mine.any():
                held = np.concatenate([self._times[name], flat_times[mine]])
                old = bisect.bisect_left(held, held[-1] - WINDOW_NS)  # in time order but for network reordering
                self._times[name] = held[old:]
                self._values[name] = np.concatenate([self._values[name], flat_values[mine]])[old:]

    def _streams(self) -> LogStreams:
        """The windows as the log reader gives a log's streams: stamps that go back by more than a clock jump left
        out, the rest in time order."""
        joints = {}
        for name, t in self._times.items():
            v = self._values[name]
            keep = forward_in_time(t)[0]
            order = np.argsort(t[keep], kind="stable")
            joints[name] = t[keep][order], v[keep][order]
        empty = np.empty(0, dtype=np.int64)
        return LogStreams(Path(), {}, b"", joints, empty, np.empty((0, 3)), False)

    def _status(self, done: LiveSample) -> dict:
        """diagnostic_msgs/DiagnosticArray of one estimate: level OK when CONVERGED, else WARN, the verdict as its
        message, and the residual, test statistic, suspect cable and the inputs (q and spread, exact) as values."""
        result = done.result
        values = {
            "model": self.version,
            "verdict": Verdict(result.verdict).name.lower(),
            "residual_mm": f"{result.residual * 1e3:.6g}",
            "statistic": f"{result.statistic:.6g}",
            "iterations": str(result.iterations),
            "solve_ms": f"{result.seconds * 1e3:.3f}",
            "suspect_cable": str(result.suspect_cable or ""),
            "q": ",".join(map(repr, map(float, done.q))),
            "spread": ",".join(map(repr, map(float, done.spread))),
        }
        status = {
            "level": 0 if result.converged else 1,
            "name": f"{ESTIMATOR_ID}/{self.version}",
            "message": values["verdict"],
            "hardware_id": ESTIMATOR_ID,
            "values": [{"key": k, "value": v} for k, v in values.items()],
        }
        return {"header": {"stamp": stamp(done.time_ns), "frame_id": ESTIMATOR_ID}, "status": [status]}


def serve(robot_yaml: Path, registry: Path, model: str, rate_hz: float) -> None:
    """The estimator process: first ("ready", model version) or ("refused", why) to stdout, then readings from stdin
    (until it closes) and records of estimates to stdout."""
    try:
        estimator = load_estimator(Robot.from_yaml(robot_yaml), registry, model)
    except UserError as exc:
        write_item(("refused", str(exc)))
        return
    live = LiveEstimator(estimator, rate_hz)
    write_item(("ready", live.version))
    closed = threading.Event()

    def read() -> None:
        frames = Frames()
        while data := os.read(sys.stdin.fileno(), 1 << 20):
            for chunk in frames.feed(data):
                live.observe(pickle.loads(chunk))
        closed.set()

    threading.Thread(target=read, daemon=True).start()
    while not closed.wait(live.period_s):
        if records := live.records(live.step()):
            write_item(records)
    if records := live.records(live.step()):
        write_item(records)


if __name__ == "__main__":
    try:
        serve(Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], float(sys.argv[4]))
    except BrokenPipeError:  # the recorder is gone: nobody to tell
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(1)
