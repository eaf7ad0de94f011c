"""`recorder record`: listen on UDP and/or TCP, write the run to MCAP, flush every second."""

from __future__ import annotations

import json
import os
import selectors
import signal
import socket
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import cast

from cablesquad.atomic import write_file
from cablesquad.errors import CablesquadError
from recorder.ingest import Ingest
from recorder.mcap_log import LogSeries, run_metadata
from recorder.wire import Reason, Rejection, StreamDecoder

FLUSH_PERIOD_S = 1.0
UDP_BUFFER_BYTES = 8 * 1024 * 1024
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # Linux; Python does not name it
MAX_TCP_CLIENTS = 16
READY_FILE_VERSION = 1


@dataclass(frozen=True)
class Listen:
    """Where to listen; a port of None disables that transport, 0 picks a free one."""

    bind: str = "127.0.0.1"
    udp_port: int | None = 7400
    tcp_port: int | None = None


@dataclass(frozen=True)
class Bound:
    """One listening socket: its transport, interface and the port it got (a free one when 0 was asked)."""

    transport: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.transport}://{self.host}:{self.port}"


class SteadyClock:
    """Wall-clock nanoseconds that never step: the wall time at start carried on by the
    monotonic clock, so NTP setting the recorder's clock mid-run cannot fold its timeline."""

    def __init__(self) -> None:
        self.wall_ns, self.monotonic_ns = time.time_ns(), time.monotonic_ns()

    def now_ns(self) -> int:
        return self.wall_ns + time.monotonic_ns() - self.monotonic_ns


def widen_receive_buffer(sock: socket.socket, wanted: int) -> int:
    """Ask for a `wanted`-byte receive buffer, past `net.core.rmem_max` where the process may
    (root or CAP_NET_ADMIN); returns what the kernel granted, so a small one can be reported."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, wanted)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, wanted)
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


class LogWriteFailed(CablesquadError):
    """The log file cannot be written (disk full, file size limit, I/O error); the recorder stops and
    reports it, keeping what was flushed."""


class Recorder:
    """The receive loop: one thread, non-blocking sockets, a flush and a diagnostics record
    every second. Stops on SIGINT/SIGTERM, after `duration_s`, or when `stop()` says so."""

    def __init__(self, listen: Listen, ingest: Ingest, series: LogSeries) -> None:
        self.ingest, self.series = ingest, series
        self.clock = SteadyClock()
        self.selector = selectors.DefaultSelector()
        self.streams: dict[socket.socket, StreamDecoder] = {}
        self.addresses: list[Bound] = []
        self.running = False
        self.failure: str | None = None
        self.udp_buffer_bytes = 0
        if listen.udp_port is not None:
            udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.udp_buffer_bytes = widen_receive_buffer(udp, UDP_BUFFER_BYTES)
            udp.bind((listen.bind, listen.udp_port))
            udp.setblocking(False)
            self.selector.register(udp, selectors.EVENT_READ, self._read_udp)
            self.addresses.append(Bound("udp", listen.bind, udp.getsockname()[1]))
        if listen.tcp_port is not None:
            server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            server.bind((listen.bind, listen.tcp_port))
            server.listen(MAX_TCP_CLIENTS)
            server.setblocking(False)
            self.selector.register(server, selectors.EVENT_READ, self._accept)
            self.addresses.append(Bound("tcp", listen.bind, server.getsockname()[1]))
        if not self.addresses:
            raise ValueError("nothing to listen on: enable UDP, TCP or both")

    def run(
        self,
        duration_s: float | None = None,
        on_second: Callable[[Recorder], None] | None = None,
        on_ready: Callable[[], None] | None = None,
    ) -> None:
        """Record until stopped (a signal, `duration_s`, or a failed write), then close the log.
        `on_ready` runs once Ctrl-C and SIGTERM stop the run cleanly (a script that waits for it
        may signal at once)."""
        self.running = True
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        previous[signal.SIGXFSZ] = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a size limit is an error, not death
        try:
            if on_ready is not None:
                on_ready()
            start = time.monotonic()
            self._loop(start, start + FLUSH_PERIOD_S, duration_s, on_second)
        except LogWriteFailed as exc:
            self.failure = f"cannot write the log ({exc}); what was flushed is kept: `recorder recover` it"
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            self.close()

    def _loop(self, start: float, next_flush: float, duration_s: float | None, on_second) -> None:
        while self.running:
            now = time.monotonic()
            if duration_s is not None and now - start >= duration_s:
                break
            for key, _ in self.selector.select(timeout=max(0.0, min(next_flush - now, 0.1))):
                key.data(key.fileobj)
            if time.monotonic() >= next_flush:
                if on_second:
                    on_second(self)
                self._write(self.ingest.diagnostics(self.clock.now_ns()))
                self._flush()
                next_flush += FLUSH_PERIOD_S

    def close(self) -> None:
        """Drain and close the file properly; after a write failure only close the sockets
        (the file ends at its last flush, which `recorder recover` reads)."""
        try:
            if self.failure is None:
                self._drain()
                self.series.close(run_metadata(end_time_ns=str(self.clock.now_ns()), summary=self.ingest.summary()))
        except OSError as exc:
            self.failure = f"cannot finish the log ({exc.strerror or exc}); `recorder recover` it"
        finally:
            for key in list(self.selector.get_map().values()):
                cast(socket.socket, key.fileobj).close()
            self.selector.close()

    def stop(self) -> None:
        self.running = False

    def _on_signal(self, signum, frame) -> None:
        self.running = False

    def _write(self, record: tuple) -> None:
        topic, message, log_time, publish_time = record
        try:
            self.series.writer(log_time).write(topic, message, log_time, publish_time)
        except OSError as exc:
            raise LogWriteFailed(exc.strerror or str(exc)) from exc

    def _flush(self) -> None:
        try:
            self.series.flush()
        except OSError as exc:
            raise LogWriteFailed(exc.strerror or str(exc)) from exc

    def _read_udp(self, sock: socket.socket) -> None:
        for _ in range(256):
            try:
                data = sock.recv(65536)
            except BlockingIOError:
                return
            for record in self.ingest.datagram(data, self.clock.now_ns(), "udp"):
                self._write(record)

    def _accept(self, server: socket.socket) -> None:
        conn, _ = server.accept()
        if len(self.streams) >= MAX_TCP_CLIENTS:
            conn.close()  # a squad has a handful of senders; more is a fault or a flood
            self.ingest.rejected["tcp_connection_refused"] += 1
            return
        conn.setblocking(False)
        self.streams[conn] = StreamDecoder(self.ingest.key)
        self.selector.register(conn, selectors.EVENT_READ, self._read_tcp)

    def _read_tcp(self, conn: socket.socket) -> None:
        decoder = self.streams[conn]
        try:
            chunk = conn.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except ConnectionError:
            chunk = b""
        if not chunk:
            self.selector.unregister(conn)
            conn.close()
            del self.streams[conn]
            if decoder.pending():
                cut = Rejection(Reason.TRUNCATED, "connection closed inside a frame")
                for record in self.ingest.decoded(bytes(decoder.buffer), cut, self.clock.now_ns(), "tcp"):
                    self._write(record)
            return
        now = self.clock.now_ns()
        for raw, decoded in decoder.feed(chunk):
            for record in self.ingest.decoded(raw, decoded, now, "tcp"):
                self._write(record)

    def _drain(self) -> None:
        """Read what the kernel still holds for UDP before closing."""
        for key in list(self.selector.get_map().values()):
            if key.data == self._read_udp:
                self._read_udp(cast(socket.socket, key.fileobj))


def write_ready_file(path: Path, recorder: Recorder) -> None:
    """Say where `recorder` listens and writes, as the JSON document of docs/log-format.md, written
    atomically so that a script or a test waiting for it never reads half of it."""
    document = {
        "version": READY_FILE_VERSION,
        "pid": os.getpid(),
        "listen": [asdict(bound) for bound in recorder.addresses],
        "out": str(recorder.series.folder.absolute()),
        "log": str(recorder.series.paths[0].absolute()),
    }
    write_file(path, json.dumps(document, indent=2) + "\n")


def default_stem(now: float | None = None) -> str:
    """File stem of a run started now: run_YYYYmmdd_HHMMSS (UTC)."""
    return time.strftime("run_%Y%m%d_%H%M%S", time.gmtime(now))
