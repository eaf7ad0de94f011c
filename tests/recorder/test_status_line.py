"""The live status line of `recorder record` on a terminal (a real pseudo-terminal): frames a second, loss, size, the
minutes of disk left at the current byte rate and, with `--estimate`, the live poses converged. The disk is a real
tmpfs (mounting needs root, as in CI and the dev VM), so its free space is known."""

from __future__ import annotations

import fcntl
import json
import os
import pty
import re
import struct
import subprocess
import termios
import threading
import time

import pytest

from kinematics.robot import Robot
from recorder.disk_guard import free_bytes
from testkit.quick_model import champion_registry
from testkit.recorder import paced_send, walk_frames
from tests.conftest import PAPER_YAML
from tests.recorder.helpers import BIN, tmpfs

DISK_MB, MIN_FREE_MB = 64, 4
RATE, SEND_S = 440, 15.0  # one robot at the field rate, long enough for the byte rate the guard smooths to settle
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")
STATUS = re.compile(r"(\d+) frames/s  lost (\d+)  rejected (\d+)  ([\d.]+) MB  disk: (\d+) min left  poses (\d+)/(\d+) converged")


@pytest.fixture
def disk(tmp_path):
    """A tmpfs of DISK_MB mounted for this test and unmounted after it; skipped where mounting is not permitted."""
    with tmpfs(tmp_path / "disk", DISK_MB) as root:
        yield root


def on_terminal(argv: list[str]) -> tuple[subprocess.Popen, list[bytes]]:
    """`argv` started with stdin, stdout and stderr on a 200-column pseudo-terminal, and what it writes there (filled
    by a thread until the process closes it)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 50, 200, 0, 0))
    process = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, env={**os.environ, "COLUMNS": "200"})
    os.close(slave)
    written: list[bytes] = []

    def read() -> None:
        while True:
            try:
                chunk = os.read(master, 4096)
            except OSError:  # EIO: every writer closed the terminal
                break
            if not chunk:
                break
            written.append(chunk)
        os.close(master)

    threading.Thread(target=read, daemon=True).start()
    return process, written


def test_the_status_line_shows_rate_loss_disk_minutes_and_live_poses(tmp_path, disk):
    registry = champion_registry(tmp_path / "models", Robot.from_yaml(PAPER_YAML))
    frames = walk_frames(RATE, SEND_S, time.time_ns())
    ready = tmp_path / "ready.json"
    argv = [str(BIN / "recorder"), "record", "--out", str(disk), "--udp-port", "0", "--duration", str(SEND_S + 4)]
    argv += ["--min-free-mb", str(MIN_FREE_MB), "--estimate", "--registry", str(registry), "--ready-file", str(ready)]
    process, written = on_terminal(argv)
    deadline = time.monotonic() + 60
    while not ready.exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert ready.exists(), b"".join(written).decode(errors="replace")
    udp = next(bound for bound in json.loads(ready.read_text())["listen"] if bound["transport"] == "udp")
    started = time.monotonic()
    paced_send((udp["host"], udp["port"]), frames, RATE)
    sent_s = time.monotonic() - started
    assert process.wait(timeout=60) == 0
    time.sleep(0.2)  # the reader thread takes the last bytes
    shown = ANSI.sub("", b"".join(written).decode(errors="replace"))
    statuses = [match.groups() for match in STATUS.finditer(shown)]
    [log] = sorted(disk.glob("*.mcap"))
    size, byte_rate = log.stat().st_size, log.stat().st_size / sent_s
    # The guard's byte rate moves 0.2 of the way to each second's rate (RATE_SMOOTHING), from the first second with
    # bytes, which may be a part of one: after 10 whole seconds of frames what is left of that start is below 0.8^10
    # (11%). So from then on the minutes left are within about 15% of the free space above the threshold over the rate
    # the log grows at, besides their rounding to whole minutes.
    steady = [status for status in statuses if int(status[0]) >= 0.8 * RATE][10:]
    assert len(steady) >= 2, [line for line in shown.split("frames/s")]
    for rate, lost, rejected, size_mb, minutes, converged, samples in steady:
        assert 0.8 * RATE <= int(rate) <= 1.2 * RATE  # a second's frames, give or take a paced batch at its edges
        assert (int(lost), int(rejected)) == (0, 0)
        assert 0 < float(size_mb) <= size / 1e6 + 0.05
        expected = (free_bytes(disk) + size - float(size_mb) * 1e6 - MIN_FREE_MB * 1e6) / byte_rate / 60
        assert 0.8 * expected - 1 <= int(minutes) <= 1.2 * expected + 1
        assert 0 < int(converged) <= int(samples)
