"""`recorder simulate`: the robot side of a field run, for tests, demos and benchmarks.

A trajectory gives the true pose and configuration over time; each source samples it at its
own rate and clock, adds its imperfections and sends wire frames over UDP or TCP.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from kinematics.paper import published_trajectory
from kinematics.robot import Robot
from recorder.calibration import Calibration
from recorder.wire import SOURCES, Kind, encode

TRAJECTORIES = ("line", "zigzag", "walk")
DEFAULT_RATES = {Kind.ANCHOR: 100.0, Kind.INCLINOMETER: 10.0, Kind.TRACKER: 20.0}


@dataclass(frozen=True)
class Imperfections:
    """What real sensors and a radio link do; every field 0 is a clean run. Encoder
    quantisation is inherent: the wire carries whole ticks."""

    noise_ticks: float = field(default=1.0, metadata={"help": "std of encoder noise, ticks"})
    bias_ticks: float = field(default=3.0, metadata={"help": "std of each encoder's constant bias, ticks"})
    inclinometer_noise_udeg: float = field(default=1000.0, metadata={"help": "std of inclinometer noise, micro-degrees"})
    tracker_noise_m: float = field(default=0.0005, metadata={"help": "std of the reference position noise, m"})
    tracker_noise_rad: float = field(default=0.0005, metadata={"help": "std of the reference angle noise, rad"})
    clock_offset_ms: float = field(default=50.0, metadata={"help": "each source's clock offset, uniform within +-"})
    clock_drift_ppm: float = field(default=50.0, metadata={"help": "each source's clock rate error, uniform within +-"})
    loss: float = field(default=0.005, metadata={"help": "probability a frame is lost"})
    burst: float = field(default=0.0005, metadata={"help": "probability a burst of losses starts at a frame"})
    burst_length: int = field(default=20, metadata={"help": "frames lost in a burst"})
    reorder: float = field(default=0.002, metadata={"help": "probability a frame is delayed behind later ones"})
    duplicate: float = field(default=0.002, metadata={"help": "probability a frame is sent twice"})


CLEAN = Imperfections(**{f.name: 0 for f in fields(Imperfections)})


@dataclass(frozen=True)
class Truth:
    """The true motion, sampled densely: times (s), poses (T, 3), configurations (T, 6)."""

    t: np.ndarray
    poses: np.ndarray
    configs: np.ndarray

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Linear interpolation of poses and configurations at times t."""
        pose = np.column_stack([np.interp(t, self.t, self.poses[:, k]) for k in range(3)])
        config = np.column_stack([np.interp(t, self.t, self.configs[:, k]) for k in range(6)])
        return pose, config

    def save(self, path: Path) -> None:
        np.savez(path, t=self.t, poses=self.poses, configs=self.configs)


def make_truth(robot: Robot, name: str, duration_s: float, seed: int) -> Truth:
    """The published straight line, a zigzag across it between the cables, or a random walk
    inside the workspace while the anchors climb."""
    t = np.arange(0.0, duration_s + 1e-9, 0.01)
    nominal = robot.nominal_configuration()
    configs = np.tile(nominal, (len(t), 1))
    line = published_trajectory(len(t))
    if name == "line":
        return Truth(t, line, configs)
    if name == "zigzag":
        normal = np.array([0.8693, 1.0]) / np.hypot(0.8693, 1.0)
        phase = (t / duration_s * 8.0) % 2.0
        offset = 0.06 * (np.abs(phase - 1.0) * 2.0 - 1.0)
        poses = line.copy()
        poses[:, :2] += offset[:, None] * normal
        return Truth(t, poses, configs)
    if name == "walk":
        return _random_walk(robot, t, nominal, np.random.default_rng(seed))
    raise ValueError(f"unknown trajectory {name!r}; expected one of {', '.join(TRAJECTORIES)}")


def _random_walk(robot: Robot, t: np.ndarray, nominal: np.ndarray, rng: np.random.Generator) -> Truth:
    """Anchors climb at 1 cm/s (wrapping back within 0.25 m); the pose moves as a random walk
    whose steps that would leave the workspace (TF >= 0.05, cables >= 5 cm) are refused."""
    climb = 0.25 * np.abs(((t * 0.01 / 0.25) % 2.0) - 1.0)
    configs = np.tile(nominal, (len(t), 1))
    configs[:, :4] = np.clip(nominal[:4] + climb[:, None] - 0.125, 0.0, None)
    pose = published_trajectory(3)[1]
    poses = np.empty((len(t), 3))
    velocity = np.zeros(3)
    scale = np.array([0.002, 0.002, np.radians(0.2)])
    for k in range(len(t)):
        for _ in range(20):
            trial_velocity = 0.9 * velocity + rng.normal(0.0, 1.0, 3) * scale
            trial = pose + trial_velocity
            if robot.in_workspace(trial[None], configs[k], min_tension_factor=0.05, min_cable_m=0.05)[0]:
                pose, velocity = trial, trial_velocity
                break
        else:
            velocity = np.zeros(3)
        poses[k] = pose
    return Truth(t, poses, configs)


@dataclass(frozen=True)
class Scheduled:
    send_s: float
    frame: bytes


def schedule(
    robot: Robot,
    truth: Truth,
    imperfections: Imperfections,
    rates: dict[Kind, float],
    seed: int,
    epoch_ns: int,
    key: bytes | None = None,
) -> list[Scheduled]:
    """Every frame each source sends, in send order, with its imperfections applied; with a
    shared `key`, authenticated frames."""
    rng = np.random.default_rng(seed)
    calibration = Calibration(robot.config)
    duration = truth.t[-1]
    out: list[Scheduled] = []
    for source in SOURCES.values():
        rate = rates.get(source.kind, 0.0)
        if rate <= 0:
            continue
        times = np.arange(0.0, duration, 1.0 / rate)
        pose, config = truth.at(times)
        offset = rng.uniform(-1, 1) * imperfections.clock_offset_ms * 1e-3
        drift = rng.uniform(-1, 1) * imperfections.clock_drift_ppm * 1e-6
        stamps = epoch_ns + np.round((times * (1.0 + drift) + offset) * 1e9).astype(np.int64)
        values = _readings(robot, calibration, source, pose, config, imperfections, rng)
        keep = _survivors(len(times), imperfections, rng)
        for k in np.flatnonzero(keep):
            frame = encode(source.id, int(k), int(stamps[k]), values[k], key)
            send = times[k] + (rng.uniform(0.005, 0.02) if rng.random() < imperfections.reorder else 0.0)
            out.append(Scheduled(send, frame))
            if rng.random() < imperfections.duplicate:
                out.append(Scheduled(send + 0.001, frame))
    out.sort(key=lambda s: s.send_s)
    return out


def _readings(robot, calibration, source, pose, config, imperfections, rng) -> list[tuple]:
    n = len(pose)
    if source.kind is Kind.TRACKER:
        noise = np.column_stack(
            [rng.normal(0, imperfections.tracker_noise_m, (n, 2)), rng.normal(0, imperfections.tracker_noise_rad, n)]
        )
        return [tuple(map(float, row)) for row in pose + noise]
    if source.kind is Kind.INCLINOMETER:
        angle = config[:, 4 + source.index]
        counts = [calibration.inclination_counts(source.index, a) for a in angle]
        noisy = np.round(np.array(counts) + rng.normal(0, imperfections.inclinometer_noise_udeg, n)).astype(np.int64)
        return [(int(c),) for c in noisy]
    i = source.index
    lengths = robot.inverse(pose, config)[:, i - 1]
    u = config[:, i - 1]
    ideal = np.array([calibration.anchor_ticks(i, uu, ll) for uu, ll in zip(u, lengths)], dtype=float)
    bias = rng.normal(0, imperfections.bias_ticks, 2)
    ticks = np.round(ideal + bias + rng.normal(0, imperfections.noise_ticks, (n, 2))).astype(np.int64)
    return [(int(w), int(l)) for w, l in ticks]


def _survivors(n: int, imperfections: Imperfections, rng: np.random.Generator) -> np.ndarray:
    """Which frames the link delivers: independent losses plus bursts of consecutive ones."""
    keep = rng.random(n) >= imperfections.loss
    for start in np.flatnonzero(rng.random(n) < imperfections.burst):
        keep[start : start + imperfections.burst_length] = False
    return keep


def send(frames: list[Scheduled], address: tuple[str, int], transport: str, speed: float) -> int:
    """Send the frames, paced at `speed` times real time (0: as fast as possible). Returns
    how many were sent."""
    if transport == "udp":
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        emit: Callable[[bytes], object] = lambda data: sock.sendto(data, address)
    else:
        sock = socket.create_connection(address, timeout=10)
        emit = sock.sendall
    start = time.monotonic()
    try:
        for item in frames:
            if speed > 0:
                delay = start + item.send_s / speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            emit(item.frame)
    finally:
        sock.close()
    return len(frames)
