"""The soak: a simulated field run at twenty times the field rate, recorded (a file per minute),
replayed file by file and built into one dataset, with memory sampled throughout.

`make soak` (bench/soak.py) runs the hour and prints the figures that docs/reliability.md
quotes; tests/test_soak.py runs one minute of the same.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from kinematics.paper import PAPER_ROBOT
from kinematics.robot import Robot
from recorder.info import describe
from recorder.simulate import CLEAN, DEFAULT_RATES, make_truth, schedule
from recorder.wire import Frame, decode, encode
from testkit.memory import rss_kb
from testkit.recorder import start_recorder

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parent.parent
FIELD_SCALE = 20
MINUTE_S = 60.0
RSS_EVERY_S = 5.0
WARM_S = 10.0  # the recorder's memory is compared with what it holds this long into the run


@dataclass
class SoakReport:
    """What the soak measured. `recorder_rss_mb` holds (seconds into the run, MB) samples."""

    minutes: float
    frames_per_s: float
    sent: int = 0
    recorded: int = 0
    lost: int = 0
    rejected: int = 0
    files: list[str] = field(default_factory=list)
    recorder_rss_mb: list[tuple[float, float]] = field(default_factory=list)
    replays: list[dict] = field(default_factory=list)
    build: dict = field(default_factory=dict)

    @property
    def recorder_growth_mb(self) -> float:
        """The recorder's peak memory after WARM_S minus what it held at WARM_S: a leak of even
        40 bytes a frame shows as 20 MB within the first minute."""
        warm = [mb for t, mb in self.recorder_rss_mb if t >= WARM_S]
        return max(warm) - warm[0]


def minute_of_frames(robot: Robot, scale: float = FIELD_SCALE) -> tuple[list[tuple[float, Frame]], dict[int, int]]:
    """One minute of the published trajectory at twenty times the default rates, no
    imperfections (so every frame must arrive), and the frames per source in it."""
    rates = {kind: rate * scale for kind, rate in DEFAULT_RATES.items()}
    frames = schedule(robot, make_truth(robot, "line", MINUTE_S, seed=0), CLEAN, rates, seed=0, epoch_ns=0)
    decoded = [(f.send_s, decode(f.frame)) for f in frames]
    per_source: dict[int, int] = {}
    for _, frame in decoded:
        per_source[frame.source.id] = max(per_source.get(frame.source.id, 0), frame.sequence + 1)
    return decoded, per_source


def send_minutes(address: tuple[str, int], minutes: float, robot: Robot, on_tick, scale: float = FIELD_SCALE) -> int:
    """The minute repeated (sequence numbers and clocks carried on) for `minutes`, paced at real
    time in 1 ms batches; calls `on_tick(seconds into the run)` every RSS_EVERY_S. Returns frames sent."""
    base, per_source = minute_of_frames(robot, scale)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    epoch = time.time_ns()
    start = time.perf_counter()
    next_tick = start
    sent = 0
    for m in range(int(-(-minutes // 1))):
        for send_s, f in base:
            at = m * MINUTE_S + send_s
            if at >= minutes * MINUTE_S:
                return sent
            wait = start + at - time.perf_counter()
            if wait > 0.001:
                time.sleep(wait)
            if time.perf_counter() >= next_tick:
                on_tick(next_tick - start)
                next_tick += RSS_EVERY_S
            sequence = m * per_source[f.source.id] + f.sequence
            sock.sendto(encode(f.source.id, sequence, epoch + int(m * MINUTE_S * 1e9) + f.source_time_ns, f.values), address)
            sent += 1
    return sent


def run_measured(command: list[str]) -> tuple[subprocess.CompletedProcess, float, float]:
    """A CLI run to completion: its result, peak memory (MB, from the kernel's accounting of
    that process alone) and wall time."""
    start = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        process = subprocess.Popen(command, stdout=out, stderr=err, text=True)
        _, status, usage = os.wait4(process.pid, 0)
        process.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0), err.seek(0)
        done = subprocess.CompletedProcess(command, process.returncode, out.read(), err.read())
    return done, usage.ru_maxrss / 1024, time.perf_counter() - start


def record(folder: Path, minutes: float, report: SoakReport, robot: Robot, scale: float = FIELD_SCALE) -> list[Path]:
    recorder = start_recorder("--out", str(folder), "--udp-port", "0", "--no-status", "--split-duration", str(MINUTE_S))

    def sample(t: float) -> None:
        report.recorder_rss_mb.append((round(t, 1), round(rss_kb(recorder.process.pid) / 1024, 1)))

    report.sent = send_minutes(recorder.addresses["udp"], minutes, robot, sample, scale)
    sample(minutes * MINUTE_S)
    time.sleep(1.0)
    paths, _ = recorder.stop(timeout_s=300)
    described = [describe(p) for p in paths]
    report.files = [str(p) for p in paths]
    report.recorded = sum(d["topics"]["/squad/raw"]["messages"] for d in described)
    summary = described[-1]["end"]["summary"]
    report.lost = sum(s["lost"] for s in summary["sources"].values())
    report.rejected = sum(summary["rejected"].values())
    return paths


def replay_each(paths: list[Path], registry: Path, model: str, out: Path, report: SoakReport) -> None:
    for path in paths:
        target = out / path.stem
        done, peak_mb, seconds = run_measured(
            [str(BIN / "replay"), "run", str(path), "--registry", str(registry), "--model", model, "--out", str(target)]
        )
        if done.returncode != 0:
            raise RuntimeError(f"replay of {path} failed: {done.stderr}")
        summary = json.loads((target / "summary.json").read_text())
        report.replays.append(
            {
                "file": path.name,
                "samples": summary["samples"],
                "converged": summary["verdicts"]["converged"],
                "peak_rss_mb": round(peak_mb, 1),
                "seconds": round(seconds, 1),
            }
        )


def build(paths: list[Path], store: Path, report: SoakReport) -> None:
    logs = [arg for p in paths for arg in ("--log", str(p))]
    done, peak_mb, seconds = run_measured(
        [
            str(BIN / "pipeline"),
            "build-dataset",
            str(ROOT / "configs/dataset/demo.yaml"),
            "--no-synthetic",
            *logs,
            "--store",
            str(store),
        ]
    )
    if done.returncode != 0:
        raise RuntimeError(f"dataset build failed: {done.stderr}")
    dataset = done.stdout.split()[-1]
    manifest = json.loads((store / dataset / "manifest.json").read_text())
    samples = sum(entry.get("samples", 0) for entry in manifest["inputs"])
    report.build = {"id": dataset, "samples": samples, "peak_rss_mb": round(peak_mb, 1), "seconds": round(seconds, 1)}


def soak(minutes: float, folder: Path, registry: Path, model: str = "champion", scale: float = FIELD_SCALE) -> SoakReport:
    """Record, replay and build; every figure in the report."""
    robot = Robot.from_yaml(PAPER_ROBOT)
    _, per_source = minute_of_frames(robot, scale)
    report = SoakReport(minutes, sum(per_source.values()) / MINUTE_S)
    paths = record(folder / "logs", minutes, report, robot, scale)
    replay_each(paths, registry, model, folder / "replays", report)
    build(paths, folder / "store", report)
    return report
