"""`recorder record --view`, the receive loop's side: the view process (`recorder.live_view`) fed through a pipe
that never blocks the loop.

The loop hands over what the view draws: the newest configuration readings (without `--estimate`), the estimator's
records, and each second the per-source health; every PERIOD_S (`exchange`) they go out as one update. An update the
pipe does not take waits in a queue of at most QUEUE_UPDATES; past that, new updates are dropped (the view's only,
never a frame of the log) and counted (`dropped`). The pipe holds one page (PIPE_BYTES), so that it is the queue,
counted in updates, that bounds how far behind the view can fall. A view process that exits (its viewer closed, a
file it cannot write) is warned about once; the recording goes on.
"""

from __future__ import annotations

import pickle
import select
import subprocess
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import IO, cast

from cablesquad.errors import UserError
from recorder.live_process import drain, exit_status, first_answer, framed, start_helper

PERIOD_S = 0.05  # how often an update goes to the view: 20 a second, the estimator's default rate
QUEUE_UPDATES = 200  # updates held for a view that does not keep up (10 s of them); past this they are dropped
PIPE_BYTES = 4096  # the view's pipe: one page, the least a pipe holds (a few updates)
START_S = 30.0  # how long the view process may take to import Rerun and open its target
STOP_S = 10.0  # at the end, how long the view may take for the updates still queued and to flush its sink
TARGETS = ("spawn", "serve")


class ViewFeed:
    """The view process for `target` (spawn, serve or FILE.rrd) of `robot_yaml`, with the live estimate when
    `estimate`; `wait_ready` before the first update; `warn` gets one line when it stops or updates are dropped."""

    def __init__(self, target: str, robot_yaml: Path, estimate: bool, warn: Callable[[str], None]) -> None:
        self.warn = warn
        self.process = start_helper(
            "recorder.live_view", target, str(robot_yaml), "1" if estimate else "0", pipe_bytes=PIPE_BYTES
        )
        self._in = cast(IO[bytes], self.process.stdin)
        self._readings: dict[str, float] = {}
        self._records: list[tuple] = []
        self._health: tuple[int, list[tuple]] | None = None
        self._sending: deque[memoryview] = deque()
        self._exchanged_s = time.monotonic()
        self.failed = False
        self.sent = self.dropped = 0

    def wait_ready(self) -> str:
        """What the view opened (a line for the crew); a UserError with the reason when it could not."""
        (kind, text), _ = first_answer(self.process, "--view", "the live view", START_S)
        if kind != "ready":
            self.process.wait()
            raise UserError(f"--view: {text}")
        return text

    def observe(self, stamp_ns: int, names: list[str], positions: list[float]) -> None:
        """One JointState's readings (only the newest of each joint is drawn)."""
        self._readings.update(zip(names, positions))

    def estimated(self, records: list[tuple]) -> None:
        """The estimator's records (topic, message, log time, publish time), as written to the log."""
        self._records += records

    def health(self, now_ns: int, rows: list[tuple]) -> None:
        """The per-source health (`Ingest.health`) at `now_ns`, the time of the log's diagnostics record."""
        self._health = now_ns, rows

    def exchange(self, now_s: float, now_ns: int, force: bool = False) -> None:
        """Once PERIOD_S has passed since the last time (or when `force`): queue an update of what was handed over
        since, and send as much of the queue as the pipe takes now."""
        if self.failed or (not force and now_s - self._exchanged_s < PERIOD_S):
            return
        self._exchanged_s = now_s
        if self._readings or self._records or self._health is not None:
            update = {
                "time_ns": now_ns,
                "readings": self._readings,
                "records": self._records,
                "health": self._health,
                "dropped": self.dropped,
            }
            self._readings, self._records, self._health = {}, [], None
            if len(self._sending) >= QUEUE_UPDATES:
                self.dropped += 1
                if self.dropped == 1:
                    self.warn("the live view does not keep up: view updates are dropped (not frames of the log)")
            else:
                self._sending.append(memoryview(framed(pickle.dumps(update, protocol=pickle.HIGHEST_PROTOCOL))))
                self.sent += 1
        self._send()

    def _send(self) -> None:
        try:
            drain(self._in.fileno(), self._sending)
        except BrokenPipeError:
            self._failed()

    def stop(self, now_ns: int) -> None:
        """Send the last update and what is queued, close its input, and wait for the view to flush (at most STOP_S
        in all; it is then killed)."""
        deadline = time.monotonic() + STOP_S
        self.exchange(time.monotonic(), now_ns, force=True)
        while self._sending and not self.failed and time.monotonic() < deadline:
            select.select([], [self._in], [], max(0.0, deadline - time.monotonic()))
            self._send()
        if not self._in.closed:
            self._in.close()
        try:
            self.process.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            self.warn(f"the live view did not finish within {STOP_S:g} s and was stopped")
        cast(IO[bytes], self.process.stdout).close()

    def _failed(self) -> None:
        """The view closed its input: it has exited, or is about to."""
        if not self.failed:
            self.failed = True
            self.warn(f"the live view stopped (exit status {exit_status(self.process)}); the recording goes on without it")
