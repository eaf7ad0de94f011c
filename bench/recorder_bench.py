"""Recorder ingest on loopback: sustained zero-loss rate for a minute, the highest zero-loss
rate of a ramp, and memory over the long run. Baseline: a bare UDP sink that only counts
datagrams, fed as fast as this process can send (the ceiling of Python on loopback here)."""

from __future__ import annotations

import socket
import subprocess
import sys
import tempfile
import time

from bench.common import Row
from recorder.info import describe
from recorder.wire import encode
from testkit.memory import rss_kb
from testkit.recorder import start_recorder

SUSTAINED_RATE = 20_000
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


def paced_send(address: tuple[str, int], blobs: list[bytes], rate: float) -> float:
    """Send at `rate` frames per second in 1 ms batches; returns the achieved rate."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    batch = max(1, int(rate / 1000))
    start = time.perf_counter()
    for i in range(0, len(blobs), batch):
        wait = start + i / rate - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        for blob in blobs[i : i + batch]:
            sock.sendto(blob, address)
    return len(blobs) / (time.perf_counter() - start)


def record(rate: float, seconds: float) -> tuple[int, int, float, int, int]:
    """Frames sent and logged at `rate` for `seconds`; achieved rate; recorder RSS after 5 s and at the end (kB)."""
    with tempfile.TemporaryDirectory() as out:
        recorder = start_recorder("--out", out, "--udp-port", "0", "--no-status")
        address = recorder.addresses["udp"]
        blobs = frames(int(rate * seconds), 0)
        early = int(rate * min(5.0, seconds))
        achieved_early = paced_send(address, blobs[:early], rate)
        rss_early = rss_kb(recorder.process.pid)
        achieved = paced_send(address, blobs[early:], rate) if len(blobs) > early else achieved_early
        rss_end = rss_kb(recorder.process.pid)
        time.sleep(1.0)
        (path,), _ = recorder.stop(timeout_s=120)
        logged = describe(path)["topics"]["/squad/raw"]["messages"]
    return len(blobs), logged, min(achieved, achieved_early), rss_early, rss_end


def sink_ceiling(seconds: float = 5.0) -> float:
    """Datagrams per second a bare Python UDP sink takes from this sender, unpaced."""
    proc = subprocess.Popen([sys.executable, "-c", SINK], stdout=subprocess.PIPE, text=True)
    port = int(proc.stdout.readline())
    blobs = frames(200_000, 0)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    start = time.perf_counter()
    sent = 0
    while time.perf_counter() - start < seconds:
        for blob in blobs[:1000]:
            sock.sendto(blob, ("127.0.0.1", port))
        sent += 1000
    elapsed = time.perf_counter() - start
    received = int(proc.stdout.readline())
    proc.wait()
    return min(received, sent) / elapsed


def run() -> list[Row]:
    ceiling = sink_ceiling()
    sent, logged, achieved, rss_early, rss_end = record(SUSTAINED_RATE, SUSTAINED_S)
    sustained_ok = logged == sent
    best = SUSTAINED_RATE if sustained_ok else 0
    for rate in RAMP:
        n, got, reached, _, _ = record(rate, RAMP_S)
        if got != n:
            break
        best = int(reached)
    return [
        Row(
            f"recorder, {SUSTAINED_RATE} frames/s for {SUSTAINED_S:.0f} s on loopback",
            f"{logged}/{sent} logged ({achieved:,.0f} frames/s sent)",
            f"UDP sink ceiling {ceiling:,.0f} /s",
            achieved / ceiling,
            "zero loss at >= 20,000 frames/s",
            sustained_ok and achieved >= 0.98 * SUSTAINED_RATE,
        ),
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
            f"{rss_early / 1024:.0f} MB after 5 s, {rss_end / 1024:.0f} MB at the end",
            "-",
            rss_end / rss_early,
            "flat (ratio near 1)",
            rss_end < 1.2 * rss_early,
        ),
    ]
