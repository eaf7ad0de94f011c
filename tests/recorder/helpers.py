"""A recorder run as a real subprocess on loopback, for the end-to-end tests; a real small disk for the disk guard's."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import ClassVar

import pytest

from testkit.recorder import StartedRecorder, start_recorder

BIN = Path(sys.executable).parent


class RecorderProcess(StartedRecorder):
    """`recorder record` on free loopback ports; `stop()` sends SIGINT and returns the log paths.
    Every one started is killed at the end of its test if still running (tests/conftest.py)."""

    running: ClassVar[list[RecorderProcess]] = []

    def __init__(self, out: Path, *extra: str) -> None:
        started = start_recorder("--out", str(out), "--udp-port", "0", "--tcp-port", "0", "--no-status", *extra)
        super().__init__(started.process, started.ready)
        RecorderProcess.running.append(self)

    def kill(self) -> None:
        self.process.kill()
        self.process.communicate(timeout=30)


def record(folder: Path, frames, *options: str, transport: str = "udp", speed: float = 1.0) -> list[Path]:
    """Start a recorder, send `frames` (from `recorder.simulate.schedule`) to it, stop it with
    SIGINT; returns the log paths."""
    from recorder.simulate import send

    recorder = RecorderProcess(folder, *options)
    send(frames, recorder.addresses[transport], transport, speed)
    time.sleep(0.3)  # let the last datagrams arrive
    return recorder.stop()[0]


@contextlib.contextmanager
def tmpfs(root: Path, size_mb: int) -> Iterator[Path]:
    """A tmpfs of `size_mb` mounted at `root` (made here) while the block runs; the test is skipped where mounting is
    not permitted (it needs root, as in CI and the dev VM)."""
    root.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(root)], capture_output=True)
    if mounted.returncode:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {mounted.stderr.decode().strip()}")
    try:
        yield root
    finally:
        subprocess.run(["umount", str(root)], check=True)
