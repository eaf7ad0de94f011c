"""Simulated field logs written at speed: the frames `recorder simulate` would send, through the
recorder's own ingest and log writer with their send times as receive times, without sockets or
real-time pacing. A long run's motion is a shorter one's walked there and back again, since the
random walk itself takes longer to draw than the log to write."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from kinematics.robot import Robot
from recorder.calibration import Calibration
from recorder.ingest import Ingest
from recorder.log_format import FORMAT_VERSION
from recorder.mcap_log import LogWriter, run_metadata
from recorder.simulate import DEFAULT_RATES, Imperfections, Truth, make_truth, schedule

FLUSH_NS = 1_000_000_000  # the recorder flushes a chunk and writes its diagnostics every second
PERIOD_S = 120.0  # the longest stretch of motion drawn afresh


def write_field_log(
    path: Path, robot_yaml: Path, duration_s: float, *, trajectory: str = "walk", seed: int = 0, imperfections: Imperfections
) -> Path:
    """A log as `recorder record` writes it of a `duration_s` run of `trajectory` sent over UDP."""
    robot = Robot.from_yaml(robot_yaml)
    truth = there_and_back(make_truth(robot, trajectory, min(duration_s, PERIOD_S), seed), duration_s)
    return write_truth_log(path, robot_yaml, truth, seed=seed, imperfections=imperfections)


def write_truth_log(
    path: Path, robot_yaml: Path, truth: Truth, *, seed: int = 0, imperfections: Imperfections, **run: str
) -> Path:
    """A log as `recorder record` writes it of the motion `truth` sent over UDP, with `run` metadata besides the
    robot's (`bridge_id`, `cable_ids`, ...)."""
    robot = Robot.from_yaml(robot_yaml)
    epoch = time.time_ns()
    frames = schedule(robot, truth, imperfections, DEFAULT_RATES, seed, epoch)
    ingest = Ingest(Calibration(robot.config))
    metadata = run_metadata(robot_name=robot.config.name, robot_config_hash=robot.content_hash, log_format=FORMAT_VERSION, **run)
    writer = LogWriter(path, robot_yaml.read_bytes(), metadata, epoch)
    next_flush = epoch + FLUSH_NS
    for item in frames:
        receive_ns = epoch + int(item.send_s * 1e9)
        while receive_ns >= next_flush:
            writer.write(*ingest.diagnostics(next_flush))
            writer.flush()
            next_flush += FLUSH_NS
        for record in ingest.datagram(item.frame, receive_ns, "udp", "127.0.0.1:40000"):
            writer.write(*record)
    writer.close(run_metadata(end_time_ns=str(next_flush), summary=ingest.summary()))
    return path


def there_and_back(truth: Truth, duration_s: float) -> Truth:
    """`truth` walked forwards, backwards, forwards... until `duration_s`: continuous motion of any length."""
    step = truth.t[1] - truth.t[0]
    t = np.arange(0.0, duration_s + 1e-9, step)
    period = len(truth.t) - 1
    phase = np.arange(len(t)) % (2 * period)
    index = np.where(phase <= period, phase, 2 * period - phase)
    return Truth(t, truth.poses[index], truth.configs[index])
