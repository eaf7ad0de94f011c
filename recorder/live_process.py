"""`recorder record --estimate`, the receive loop's side: the estimator process (`recorder.live_estimate`) fed
through pipes that never block the loop.

The loop hands each configuration reading over (`observe`: one append) and, every BATCH_S (`exchange`), sends
them in a batch (a non-blocking write; what does not fit waits in memory) and collects the finished estimates (a
non-blocking read). Both pipes carry frames: a 4-byte little-endian length, then a pickle.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, cast

from cablesquad.errors import UserError
from recorder.log_format import TOPIC_ESTIMATOR_STATUS

LENGTH = struct.Struct("<I")
BATCH_S = 0.01  # how often readings go to the estimator and estimates come back: a few system calls each time
READ_BYTES = 1 << 16  # read from the estimator at a time (one call allocates this much)
PIPE_BYTES = 1 << 20  # each pipe's kernel buffer: over a second of readings at the rated load, should the estimator pause
BACKLOG_BYTES = 64 << 20  # readings held for an estimator that does not keep up; past this they are dropped
STOP_S = 10.0  # at the end, how long the estimator may take for what it still holds
EXIT_S = 1.0  # how long an estimator that closed its pipes may take to exit, for its exit status
START_S = 60.0  # how long the estimator may take to load (imports and the model) before the recording starts
ESTIMATOR_NICENESS = 10  # the estimator's scheduling priority below the recorder's
F_SETPIPE_SZ = getattr(fcntl, "F_SETPIPE_SZ", 1031)  # Linux; Python 3.11 names it on Linux only


def exit_status(process: subprocess.Popen) -> str:
    """A helper process's exit status, waiting up to EXIT_S for it to exit; "unknown" if it has not."""
    try:
        return str(process.wait(timeout=EXIT_S))
    except subprocess.TimeoutExpired:
        return "unknown"


def _as_helper() -> None:
    """In the estimator process before it starts: a lower priority, so where the two compete for a core the receive
    loop wins (in the recorder's session, so that the kernel's per-session grouping does not undo it), and deaf to
    Ctrl-C on the terminal: the recorder stops it by closing its input, after the last readings."""
    os.nice(ESTIMATOR_NICENESS)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def framed(data: bytes) -> bytes:
    return LENGTH.pack(len(data)) + data


def write_item(item: object) -> None:
    """`item` to stdout as one frame, flushed: a helper process's answer to the recorder."""
    sys.stdout.buffer.write(framed(pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL)))
    sys.stdout.buffer.flush()


def start_helper(module: str, *args: str, pipe_bytes: int = PIPE_BYTES) -> subprocess.Popen:
    """`python -m module args` as a helper process (`_as_helper`), its stdin and stdout non-blocking pipes of
    `pipe_bytes`."""
    process = subprocess.Popen(
        [sys.executable, "-m", module, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE, preexec_fn=_as_helper
    )
    for pipe in (process.stdin, process.stdout):
        fd = cast(IO[bytes], pipe).fileno()
        with contextlib.suppress(OSError):  # a pipe of another size only means more or less waits in memory here
            fcntl.fcntl(fd, F_SETPIPE_SZ, pipe_bytes)
        os.set_blocking(fd, False)
    return process


def first_answer(process: subprocess.Popen, option: str, what: str, timeout_s: float) -> tuple[tuple[str, str], Frames]:
    """A helper's first frame, ("ready" or "refused", a line), and the frames after it, waiting at most `timeout_s`; a UserError naming
    `option` and `what` when it exits first or takes longer (it is then killed)."""
    out = cast(IO[bytes], process.stdout)
    deadline, frames, hello = time.monotonic() + timeout_s, Frames(), None
    while hello is None and time.monotonic() < deadline:
        if not select.select([out], [], [], max(0.0, deadline - time.monotonic()))[0]:
            continue
        data = os.read(out.fileno(), READ_BYTES)
        if not data:
            raise UserError(f"{option}: {what} exited with status {process.wait()} as it started")
        hello = next(iter(frames.feed(data)), None)
    if hello is None:
        process.kill()
        raise UserError(f"{option}: {what} did not start within {timeout_s:g} s")
    return cast(tuple[str, str], pickle.loads(hello)), frames


def drain(fd: int, sending: deque[memoryview]) -> int:
    """Write the frames waiting in `sending` to `fd` as far as it takes them now; returns the bytes written
    (BrokenPipeError when the reader is gone)."""
    total = 0
    while sending:
        head = sending[0]
        try:
            written = os.write(fd, head)
        except BlockingIOError:
            return total
        total += written
        if written == len(head):
            sending.popleft()
        else:
            sending[0] = head[written:]
    return total


class Frames:
    """Splits a byte stream back into the frames of `framed`."""

    def __init__(self) -> None:
        self.buffer = bytearray()

    def feed(self, data: bytes) -> Iterator[bytes]:
        self.buffer += data
        while len(self.buffer) >= LENGTH.size:
            (size,) = LENGTH.unpack_from(self.buffer)
            if len(self.buffer) < LENGTH.size + size:
                return
            chunk = bytes(self.buffer[LENGTH.size : LENGTH.size + size])
            del self.buffer[: LENGTH.size + size]  # before it is handed out: a caller may take one frame and stop
            yield chunk


class LiveProcess:
    """The estimator process for `robot_yaml` and `model` (a version, prefix or alias) of `registry`, at `rate_hz`
    (`wait_ready` before the first reading); `warn` gets one line when it stops early or falls so far behind that
    readings are dropped (the recording goes on either way)."""

    def __init__(self, robot_yaml: Path, registry: Path, model: str, rate_hz: float, warn: Callable[[str], None]) -> None:
        self.warn, self.version = warn, ""
        self.process = start_helper("recorder.live_estimate", str(robot_yaml), str(registry), model, str(rate_hz))
        self._in, self._out = cast(IO[bytes], self.process.stdin), cast(IO[bytes], self.process.stdout)
        self._batch: list[tuple[int, list[str], list[float]]] = []
        self._sending: deque[memoryview] = deque()
        self._held = 0
        self._exchanged_s = time.monotonic()
        self._frames = Frames()
        self._records: list[tuple[str, dict, int]] = []
        self.failed = False
        self.dropped = 0
        self.samples = self.converged = 0

    def wait_ready(self) -> None:
        """Wait until the estimator has loaded its model (its first frame says which version), so that the first
        readings are estimated; a UserError with its reason when it refuses the model (none in the registry, one for
        another robot), exits, or takes longer than START_S."""
        (kind, text), self._frames = first_answer(self.process, "--estimate", "the live estimator", START_S)
        if kind != "ready":
            self.process.wait()
            raise UserError(text)
        self.version = text

    def observe(self, stamp_ns: int, names: list[str], positions: list[float]) -> None:
        """One JointState's readings as the receive loop writes them (its header stamp: the source clock aligned)."""
        self._batch.append((stamp_ns, names, positions))

    def exchange(self, now_s: float, now_ns: int) -> list[tuple[str, dict, int, int]]:
        """Once BATCH_S has passed since the last time: send the readings batched since, and return the records
        (topic, message, log time `now_ns`, publish time) of the estimates finished; else nothing."""
        if now_s - self._exchanged_s < BATCH_S:
            return []
        self._exchanged_s = now_s
        self._pump()
        self._read()
        return self._taken(now_ns)

    def _pump(self) -> None:
        """Queue the batch, and send as much of what waits as the pipe takes now."""
        if self._batch:
            data = memoryview(framed(pickle.dumps(self._batch, protocol=pickle.HIGHEST_PROTOCOL)))
            self._batch = []
            if self._held + len(data) > BACKLOG_BYTES:
                self.dropped += 1
                if self.dropped == 1:
                    self.warn("the live estimator does not keep up: readings are dropped from its input (not from the log)")
            elif not self.failed:
                self._sending.append(data)
                self._held += len(data)
        self._send()

    def _send(self) -> None:
        if self.failed:
            return
        try:
            self._held -= drain(self._in.fileno(), self._sending)
        except BrokenPipeError:
            self._failed()

    def _read(self) -> None:
        """Collect what the estimator has written, without waiting."""
        try:
            while not self.failed and (data := os.read(self._out.fileno(), READ_BYTES)):
                self._collect(data)
            self._failed()  # end of file: the process is gone
        except BlockingIOError:
            pass

    def _taken(self, now_ns: int) -> list[tuple[str, dict, int, int]]:
        records, self._records = self._records, []
        return [(topic, message, now_ns, published) for topic, message, published in records]

    def stop(self, now_ns: int) -> list[tuple[str, dict, int, int]]:
        """Send what is left, close its input, and return the records of its last estimates (waiting at most STOP_S)."""
        deadline = time.monotonic() + STOP_S
        self._pump()
        while self._sending and not self.failed and time.monotonic() < deadline:
            select.select([], [self._in], [], max(0.0, deadline - time.monotonic()))
            self._send()
        self._in.close()
        while not self.failed and time.monotonic() < deadline:
            if select.select([self._out], [], [], max(0.0, deadline - time.monotonic()))[0]:
                data = os.read(self._out.fileno(), READ_BYTES)
                if not data:
                    break
                self._collect(data)
        if self.process.poll() is None and time.monotonic() >= deadline:
            self.process.kill()
        self.process.wait()
        self._out.close()
        return self._taken(now_ns)

    def _collect(self, data: bytes) -> None:
        for chunk in self._frames.feed(data):
            for record in pickle.loads(chunk):
                self._records.append(record)
                if record[0] == TOPIC_ESTIMATOR_STATUS:
                    self.samples += 1
                    self.converged += record[1]["status"][0]["level"] == 0

    def _failed(self) -> None:
        """The estimator closed its end of a pipe: it has exited, or is about to."""
        if not self.failed:
            self.failed = True
            self.warn(f"the live estimator stopped (exit status {exit_status(self.process)}); the recording goes on without it")
