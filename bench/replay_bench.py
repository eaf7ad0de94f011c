"""`replay run` at field scale: what one more hour of log costs, whether its peak memory (and that of
`pipeline build-dataset --log` and `calibrate --log`) grows with the log, and how fast the reader
gets a log's joint and reference streams out of it. The logs are simulated walks (100 Hz encoders,
20 Hz tracker, every radio imperfection) written at speed through the recorder's own ingest and
writer (testkit/fieldlog.py). Baselines, in the same process: reading
as `replay run` did before (every record salvaged, every message decoded by mcap-ros2-support), and
mcap's indexed reader with mcap-ros2-support's decoder on the same file."""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from bench.common import Row
from kinematics.paper import PAPER_ROBOT
from kinematics.robot import Robot
from recorder.log_format import TOPIC_JOINTS, TOPIC_REFERENCE
from recorder.reader import read_log
from recorder.salvage import salvage
from recorder.simulate import Imperfections
from testkit.fieldlog import write_field_log
from testkit.quick_model import champion_registry

SHORT_S, LONG_S = 120.0, 600.0
HOUR_S = 3600.0  # also the length of the longest log: its replay gives the cost per hour and grounds the 8-hour figure
TOPICS = (TOPIC_JOINTS, TOPIC_REFERENCE)
REPLAY, PIPELINE = Path(sys.executable).parent / "replay", Path(sys.executable).parent / "pipeline"
T = TypeVar("T")
REPEATS = 3  # replays of each log; the fastest is kept, as the one least disturbed by the machine's other tenants
LAUNCHER = """
import os, resource, subprocess, sys
os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core, the replay's and every thread it starts
code = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL).returncode
print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
sys.exit(code)
"""


def replayed(log: Path, registry: Path, out: Path, *options: str, repeats: int = REPEATS) -> tuple[float, int]:
    """`replay run` of one log with every output written, as a user runs it, on one core, `repeats` times: the
    fastest run's wall seconds and the largest peak RSS (kB)."""
    runs = [
        launched([str(REPLAY), "run", str(log), "--registry", str(registry), "--out", str(out / str(k)), *options])
        for k in range(repeats)
    ]
    return min(t for t, _ in runs), max(kb for _, kb in runs)


def launched(argv: list[str]) -> tuple[float, int]:
    """One command on one core: its wall seconds and peak RSS (kB). It is started from a small launcher: a child
    forked from this process would count this process's memory (which holds a trained model) as its own peak, since
    the peak RSS survives exec."""
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", LAUNCHER, *argv], capture_output=True, text=True)
    took = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed:\n{done.stderr}")
    return took, int(done.stdout.split()[-1])


def pipeline_peaks(logs: dict[float, Path], folder: Path) -> dict[str, dict[float, int]]:
    """Peak RSS (kB) of `pipeline build-dataset --log` and `pipeline calibrate --log` of each log."""
    peaks: dict[str, dict[float, int]] = {"build-dataset": {}, "calibrate": {}}
    for d, log in logs.items():
        store, robot_file = folder / f"store{d:.0f}", folder / f"cal{d:.0f}.yaml"
        build = ["build-dataset", "--log", str(log), "--no-synthetic", "--store", str(store)]
        fit = ["calibrate", str(PAPER_ROBOT), "--log", str(log), "--out", str(robot_file)]
        peaks["build-dataset"][d] = launched([str(PIPELINE), *build])[1]
        peaks["calibrate"][d] = launched([str(PIPELINE), *fit])[1]
    return peaks


def read_as_before(log: Path) -> int:
    """The reading `replay run` did before: salvage every record, decode every message with mcap-ros2-support."""
    found = salvage(log)
    factory = DecoderFactory()
    decoders = {c.id: factory.decoder_for(c.message_encoding, found.schemas[c.schema_id]) for c in found.channels.values()}
    return len([decode(m.data) for m in found.messages if (decode := decoders[m.channel_id]) is not None])


def read_with_mcap_ros2(log: Path) -> int:
    """The joint and reference messages through mcap's indexed reader and mcap-ros2-support's decoder."""
    with open(log, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        return sum(1 for _ in reader.iter_decoded_messages(topics=TOPICS, log_time_order=False))


def timed(fn: Callable[..., T], *args: object) -> tuple[float, T]:
    """Wall seconds of one call, and what it returned."""
    start = time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - start, out


def per_hour(short_s: float, long_s: float, long_log_s: float = LONG_S) -> float:
    """Seconds one more hour of log costs, from the runs of the short log and of a longer one (`long_log_s` long)."""
    return (long_s - short_s) / (long_log_s - SHORT_S) * HOUR_S


def run() -> list[Row]:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        robot = Robot.from_yaml(PAPER_ROBOT)
        registry = champion_registry(folder / "models", robot, hidden=(64, 64), samples=40_000, steps=3000)
        logs = {
            d: write_field_log(folder / f"walk{d:.0f}.mcap", PAPER_ROBOT, d, imperfections=Imperfections())
            for d in (SHORT_S, LONG_S)
        }
        runs = {d: replayed(log, registry, folder / f"out{d:.0f}") for d, log in logs.items()}
        streamed = {d: replayed(log, registry, folder / f"stream{d:.0f}", "--solve", "stream")[0] for d, log in logs.items()}
        ours_read = {d: timed(read_log, log)[0] for d, log in logs.items()}
        before = {d: timed(read_as_before, log)[0] for d, log in logs.items()}
        mcap_s, messages = timed(read_with_mcap_ros2, logs[LONG_S])
        hour_log = write_field_log(folder / "walk3600.mcap", PAPER_ROBOT, HOUR_S, imperfections=Imperfections())
        hour_run_s, hour_kb = replayed(hour_log, registry, folder / "out3600")
        pipeline_kb = pipeline_peaks({**logs, HOUR_S: hour_log}, folder)
    (short_s, short_kb), (long_s, long_kb) = runs[SHORT_S], runs[LONG_S]
    hour, ten_minutes = per_hour(short_s, hour_run_s, HOUR_S), per_hour(short_s, long_s)
    stream_hour = per_hour(streamed[SHORT_S], streamed[LONG_S])
    read_hour, before_hour = per_hour(ours_read[SHORT_S], ours_read[LONG_S]), per_hour(before[SHORT_S], before[LONG_S])
    ours_rate, mcap_rate = messages / ours_read[LONG_S], messages / mcap_s
    return [
        *[memory_row(f"pipeline {name} --log, peak memory, 10-min vs 2-min log", kb) for name, kb in pipeline_kb.items()],
        Row(
            "replay run, one more hour of log (every output)",
            f"{hour:.1f} s/h, 1 h against 2 min (10 min against 2 min: {ten_minutes:.1f} s/h; reading {read_hour:.1f} s/h)",
            f"reading as before {before_hour:.1f} s/h",
            before_hour / hour,
            "<= 10 s per hour",
            hour <= 10.0,
        ),
        Row(
            "replay run, one more hour of log, --solve batch (the default) vs --solve stream",
            f"{ten_minutes:.1f} s/h (10 min against 2 min)",
            f"{stream_hour:.1f} s/h (one sample at a time, warm starts)",
            stream_hour / ten_minutes,
            "(reported)",
            True,
        ),
        memory_row("replay run, peak memory, 10-min vs 2-min log", {SHORT_S: short_kb, LONG_S: long_kb, HOUR_S: hour_kb}),
        Row(
            f"reading joint and reference streams, {messages:,} messages",
            f"{ours_rate:,.0f} messages/s",
            f"{mcap_rate:,.0f} /s (mcap reader + mcap-ros2-support)",
            ours_rate / mcap_rate,
            "(reported)",
            True,
        ),
    ]


def memory_row(name: str, peak_kb: dict[float, int]) -> Row:
    """Peak memory of the 10-minute log against the 2-minute one, with the 1-hour log's and the 8-hour figure the
    growth from 10 minutes to 1 hour gives."""
    short_kb, long_kb, hour_kb = peak_kb[SHORT_S], peak_kb[LONG_S], peak_kb[HOUR_S]
    eight_hours_mb = (hour_kb + (hour_kb - long_kb) / (HOUR_S - LONG_S) * 7 * HOUR_S) / 1024
    return Row(
        name,
        f"{long_kb / 1024:.0f} MB (1 h: {hour_kb / 1024:.0f} MB; 8 h by the growth from 10 min to 1 h: {eight_hours_mb:.0f} MB)",
        f"{short_kb / 1024:.0f} MB",
        long_kb / short_kb,
        "within 15%",
        long_kb <= 1.15 * short_kb,
    )
