"""A recorder run as a real subprocess on loopback, for the end-to-end tests."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

BIN = Path(sys.executable).parent


class RecorderProcess:
    """`recorder record` on free loopback ports; `stop()` sends SIGINT and returns the log paths.
    Every one started is killed at the end of its test if still running (tests/conftest.py)."""

    running: list["RecorderProcess"] = []

    def __init__(self, out: Path, *extra: str) -> None:
        self.process = subprocess.Popen(
            [str(BIN / "recorder"), "record", "--out", str(out), "--udp-port", "0", "--tcp-port", "0", "--no-status", *extra],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        RecorderProcess.running.append(self)
        self.addresses: dict[str, tuple[str, int]] = {}
        self.banner: list[str] = []
        for line in self.process.stderr:
            self.banner.append(line)
            match = re.match(r"listening on (udp|tcp)://([\d.]+):(\d+)", line)
            if match:
                self.addresses[match.group(1)] = (match.group(2), int(match.group(3)))
            if line.startswith("writing "):
                self.log = Path(line.split(" ", 1)[1].strip())
                break
        else:
            raise RuntimeError(f"recorder did not start: {self.process.stderr.read()}")

    def stop(self, sig: int = signal.SIGINT) -> tuple[list[Path], str]:
        self.process.send_signal(sig)
        out, err = self.process.communicate(timeout=30)
        assert self.process.returncode == 0, err
        return [Path(line.split(" ", 2)[1]) for line in out.splitlines() if line.startswith("wrote ")], err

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
