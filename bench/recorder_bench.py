"""Recorder ingest on loopback: sustained zero-loss rate for a minute, with and without the live estimate
(`--estimate`, and with `--view FILE.rrd` besides), at 20,000 frames/s and at the rated 8,800, the highest zero-loss rate of a ramp, and memory over the long
run. Baselines: a bare UDP sink that only counts datagrams, fed as fast as this process can send (the ceiling of
Python on loopback here), and for the live estimate the same frames recorded without it."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, cast

from bench.common import Row
from kinematics.paper import PAPER_ROBOT
from kinematics.robot import Robot
from recorder.cli import ESTIMATE_RATE_HZ
from recorder.info import describe
from recorder.log_format import TOPIC_ESTIMATOR_STATUS, TOPIC_RAW
from recorder.wire import encode
from testkit.memory import rss_kb
from testkit.quick_model import champion_registry
from testkit.recorder import paced_send, start_recorder, walk_frames

SUSTAINED_RATE = 20_000
RATED_RATE = 8_800  # twenty times the field rate of one robot (docs/reliability.md), where --estimate must lose nothing
SUSTAINED_S = 60.0
RAMP = (30_000, 40_000, 50_000, 60_000, 80_000)
RAMP_S = 5.0
SINK = """
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
s.bind(("127.0.0.1", 0)); s.settimeout(1.0)
print(s.getsockname()[1], flush=True)
n = 0
try:
    while True:
        s.recv(2048); n += 1
except socket.timeout:
    print(n, flush=True)
"""


def frames(count: int, first: int) -> list[bytes]:
    """Anchor frames cycling over the four anchors, unique sequence numbers from `first`."""
    return [encode(1 + k % 4, first + k // 4, k, (k, -k)) for k in range(count)]


@dataclass(frozen=True)
class Recorded:
    """One run of `recorder record`: frames sent and logged, the achieved send rate, the recorder's RSS (kB) after 5 s
    and at the end, the estimator's samples in the log, the CPU (cores) of the recorder and of its helper processes
    while the frames were sent, and the view updates dropped (None without --view)."""

    sent: int
    logged: int
    achieved: float
    rss_early: int
    rss_end: int
    samples: int
    cpu: float
    helpers_cpu: float
    view_dropped: int | None


def cpu_s(pid: int) -> float:
    """CPU seconds (user and system) process `pid` has used so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def record(blobs: list[bytes], rate: float, *options: str) -> Recorded:
    """`recorder record OPTIONS` fed `blobs` at `rate` (see `Recorded`)."""
    with tempfile.TemporaryDirectory() as out:
        recorder = start_recorder("--out", out, "--udp-port", "0", "--no-status", *options, timeout_s=120)
        address, pid = recorder.addresses["udp"], recorder.process.pid
        helpers = recorder.helpers
        early = int(rate * 5.0)
        started, cpu_start, helpers_start = time.perf_counter(), cpu_s(pid), sum(map(cpu_s, helpers))
        achieved_early = paced_send(address, blobs[:early], rate)
        rss_early = rss_kb(pid)
        achieved = paced_send(address, blobs[early:], rate) if len(blobs) > early else achieved_early
        took = time.perf_counter() - started
        cpu, helpers_cpu = (cpu_s(pid) - cpu_start) / took, (sum(map(cpu_s, helpers)) - helpers_start) / took
        rss_end = rss_kb(pid)
        time.sleep(1.0)
        (path,), err = recorder.stop(timeout_s=120)
        topics = describe(path)["topics"]
        dropped = re.search(r"live view: \d+ updates sent, (\d+) dropped", err)
    return Recorded(
        len(blobs),
        topics[TOPIC_RAW]["messages"],
        min(achieved, achieved_early),
        rss_early,
        rss_end,
        topics.get(TOPIC_ESTIMATOR_STATUS, {}).get("messages", 0),
        cpu,
        helpers_cpu,
        int(dropped.group(1)) if dropped else None,
    )


def sink_ceiling(seconds: float = 5.0) -> float:
    """Datagrams per second a bare Python UDP sink takes from this sender, unpaced."""
    blobs = frames(1000, 0)  # before the sink starts: it stops after a second without a datagram
    proc = subprocess.Popen([sys.executable, "-c", SINK], stdout=subprocess.PIPE, text=True)
    out = cast(IO[str], proc.stdout)
    port = int(out.readline())
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    start = time.perf_counter()
    sent = 0
    while time.perf_counter() - start < seconds:
        for blob in blobs:
            sock.sendto(blob, ("127.0.0.1", port))
        sent += len(blobs)
    elapsed = time.perf_counter() - start
    received = int(out.readline())
    proc.wait()
    return min(received, sent) / elapsed


def logged_rate(run: Recorded) -> float:
    """Frames per second that reached the log."""
    return run.achieved * run.logged / run.sent


def zero_loss(run: Recorded, rate: float) -> bool:
    return run.logged == run.sent and run.achieved >= 0.98 * rate


def live_rows(rate: int, seconds: float) -> tuple[Recorded, list[Row]]:
    """The same simulated walk at `rate` frames/s for `seconds` recorded without `--estimate`, with it, and with
    `--view FILE.rrd` besides: the run without, and the rows of the runs with against it. On its own, a first look:
    `python -c "from bench.recorder_bench import live_rows; print(*live_rows(20_000, 10)[1], sep='\\n')"`."""
    walk = walk_frames(rate, seconds, time.time_ns())
    with tempfile.TemporaryDirectory() as tmp:
        registry = str(champion_registry(Path(tmp) / "models", Robot.from_yaml(PAPER_ROBOT)))
        bare = record(walk, rate)
        live = record(walk, rate, "--estimate", "--registry", registry)
        viewed = record(walk, rate, "--estimate", "--registry", registry, "--view", str(Path(tmp) / "live.rrd"))
    expected = int(ESTIMATE_RATE_HZ * seconds)
    without = f"without --estimate: {bare.logged}/{bare.sent} logged"
    return bare, [
        Row(
            f"recorder --estimate, {rate} frames/s of a simulated walk for {seconds:.0f} s",
            f"{live.logged}/{live.sent} logged ({live.achieved:,.0f} frames/s sent); {live.samples} of {expected} estimates",
            without,
            logged_rate(live) / logged_rate(bare),
            f"zero loss at >= {rate:,} frames/s",
            zero_loss(live, rate),
        ),
        Row(
            f"recorder CPU at {rate} frames/s, --estimate vs without",
            f"recorder {live.cpu:.2f} cores, estimator {live.helpers_cpu:.2f} cores",
            f"without: recorder {bare.cpu:.2f} cores",
            live.cpu / bare.cpu,
            "(reported)",
            True,
        ),
        Row(
            f"recorder --estimate --view FILE.rrd, {rate} frames/s for {seconds:.0f} s",
            f"{viewed.logged}/{viewed.sent} logged; {viewed.samples} of {expected} estimates; {viewed.view_dropped}"
            f" view updates dropped; recorder {viewed.cpu:.2f} cores, estimator and view {viewed.helpers_cpu:.2f}",
            without,
            logged_rate(viewed) / logged_rate(bare),
            f"zero loss at >= {rate:,} frames/s",
            zero_loss(viewed, rate),
        ),
    ]


def run() -> list[Row]:
    ceiling = sink_ceiling()
    bare, live = live_rows(SUSTAINED_RATE, SUSTAINED_S)
    rated = live_rows(RATED_RATE, SUSTAINED_S)[1]
    best = SUSTAINED_RATE if bare.logged == bare.sent else 0
    for rate in RAMP:
        ramp = record(frames(int(rate * RAMP_S), 0), rate)
        if ramp.logged != ramp.sent:
            break
        best = int(ramp.achieved)
    return [
        Row(
            f"recorder, {SUSTAINED_RATE} frames/s of a simulated walk for {SUSTAINED_S:.0f} s on loopback",
            f"{bare.logged}/{bare.sent} logged ({bare.achieved:,.0f} frames/s sent)",
            f"UDP sink ceiling {ceiling:,.0f} /s",
            bare.achieved / ceiling,
            "zero loss at >= 20,000 frames/s",
            zero_loss(bare, SUSTAINED_RATE),
        ),
        *live,
        *rated,
        Row(
            "recorder, highest zero-loss rate of the ramp",
            f"{best:,} frames/s",
            f"UDP sink ceiling {ceiling:,.0f} /s",
            best / ceiling,
            "(reported)",
            True,
        ),
        Row(
            "recorder memory over the minute",
            f"{bare.rss_early / 1024:.0f} MB after 5 s, {bare.rss_end / 1024:.0f} MB at the end",
            "-",
            bare.rss_end / bare.rss_early,
            "flat (ratio near 1)",
            bare.rss_end < 1.2 * bare.rss_early,
        ),
    ]
