"""`recorder record` as a subprocess on the ports it was given (0: free ones), found through its
ready file (docs/log-format.md) rather than by reading its terminal output."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from kinematics.paper import PAPER_ROBOT
from kinematics.robot import Robot
from recorder.simulate import CLEAN, DEFAULT_RATES, make_truth, schedule
from recorder.wire import SOURCES

BIN = Path(sys.executable).parent
READY_TIMEOUT_S = 30.0
POLL_S = 0.01


@dataclass
class StartedRecorder:
    """A running recorder and its ready document; `addresses` maps each transport to (host, port)."""

    process: subprocess.Popen
    ready: dict

    @property
    def addresses(self) -> dict[str, tuple[str, int]]:
        return {bound["transport"]: (bound["host"], bound["port"]) for bound in self.ready["listen"]}

    @property
    def helpers(self) -> list[int]:
        """The process ids of its helper processes (the live estimator's, the live view's), in start order."""
        pid = self.process.pid
        return [int(child) for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]

    @property
    def log(self) -> Path:
        """The file the recorder writes first."""
        return Path(self.ready["log"])

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 60.0) -> tuple[list[Path], str]:
        """Stop it with `sig` (SIGINT: as Ctrl-C does), wait, and return the logs it wrote and its stderr;
        raises RuntimeError when it did not exit cleanly."""
        self.process.send_signal(sig)
        out, err = self.process.communicate(timeout=timeout_s)
        if self.process.returncode != 0:
            raise RuntimeError(f"recorder exited with {self.process.returncode}:\n{err}")
        return [Path(line.split(" ", 2)[1]) for line in out.splitlines() if line.startswith("wrote ")], err


def start_recorder(*options: str, timeout_s: float = READY_TIMEOUT_S, **popen) -> StartedRecorder:
    """Start `recorder record OPTIONS` with a ready file and wait until it is listening. Its stdout
    and stderr are text pipes unless `popen` (passed to Popen) says otherwise; raises RuntimeError
    with its stderr when it exits or times out before it is ready."""
    ready_file = Path(tempfile.gettempdir()) / f"recorder-ready-{uuid.uuid4().hex}.json"
    argv = [str(BIN / "recorder"), "record", *options, "--ready-file", str(ready_file)]
    process = subprocess.Popen(argv, **{"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True, **popen})
    try:
        return StartedRecorder(process, _wait_ready(process, ready_file, timeout_s))
    finally:
        ready_file.unlink(missing_ok=True)


def _wait_ready(process: subprocess.Popen, ready_file: Path, timeout_s: float) -> dict:
    """The ready document once the recorder has written it."""
    deadline = time.monotonic() + timeout_s
    while True:
        exited = process.poll() is not None  # before looking, so that a file written just before exiting counts
        if ready_file.exists():
            return json.loads(ready_file.read_text())
        if exited:
            raise RuntimeError(f"recorder exited with {process.returncode} before it was listening:\n{_stderr(process)}")
        if time.monotonic() > deadline:
            process.kill()
            raise RuntimeError(f"recorder not listening after {timeout_s:g} s:\n{_stderr(process)}")
        time.sleep(POLL_S)


def _stderr(process: subprocess.Popen) -> str:
    _, err = process.communicate(timeout=30)
    return err or ""


def walk_frames(rate: float, seconds: float, epoch_ns: int) -> list[bytes]:
    """The frames of a clean simulated walk of the published robot, in send order, every source's rate scaled so that
    the squad sends `rate` frames a second in the default rates' mix (source clocks from `epoch_ns`)."""
    robot = Robot.from_yaml(PAPER_ROBOT)
    scale = rate / sum(DEFAULT_RATES[source.kind] for source in SOURCES.values())
    rates = {kind: kind_rate * scale for kind, kind_rate in DEFAULT_RATES.items()}
    return [item.frame for item in schedule(robot, make_truth(robot, "walk", seconds, seed=1), CLEAN, rates, 2, epoch_ns)]


def paced_send(address: tuple[str, int], blobs: list[bytes], rate: float) -> float:
    """Send `blobs` over UDP at `rate` a second in 1 ms batches; returns the achieved rate."""
    batch = max(1, int(rate / 1000))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        start = time.perf_counter()
        for i in range(0, len(blobs), batch):
            wait = start + i / rate - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            for blob in blobs[i : i + batch]:
                sock.sendto(blob, address)
        return len(blobs) / (time.perf_counter() - start)
