"""`recorder record`: listen on UDP and/or TCP, write the run to MCAP, flush every second."""

from __future__ import annotations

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
from cablesquad.errors import CablesquadError, UserError
from cablesquad.jsonfile import to_json
from recorder.disk_guard import DiskGuard
from recorder.ingest import Ingest, event
from recorder.live_process import LiveProcess
from recorder.log_format import TOPIC_JOINTS
from recorder.mcap_log import LogSeries, run_metadata
from recorder.view_feed import ViewFeed
from recorder.wire import Frame, Reason, Rejection, StreamDecoder

FLUSH_PERIOD_S = 1.0
SWEEP_PERIOD_S = 0.1  # how often idle TCP connections are looked for
UDP_BATCH = 256  # datagrams read per wake-up, so TCP and the flush get their turn under a flood
DRAIN_S = 2.0  # at most this long reading the UDP backlog when stopping
UDP_SENDERS_KEPT = 1024  # UDP senders' names remembered
UDP_BUFFER_BYTES = 8 * 1024 * 1024
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # Linux; Python does not name it
MAX_TCP_CLIENTS = 64  # a squad has a handful of senders; more is a fault or a flood
MAX_TCP_PER_ADDRESS = 8  # one address's share of them (a robot may open one per source), so no address holds them all
TCP_BACKLOG = 1024  # connections the kernel queues until they are taken (or refused) here; a full queue drops newcomers unseen
TCP_IDLE_TIMEOUT_S = 5.0  # a robot streams at hundreds of Hz: a connection without a valid frame for this long is closed
TCP_PROVEN_S = 1.0  # a connection with a valid frame this recent is streaming: it is not closed to make room
TCP_READ_BYTES = 65536
TCP_READS_PER_WAKEUP = 2  # reads of one connection per wake-up: a closing sender's last bytes and its close at once
ACCEPT_BATCH = 16  # connections taken per wake-up: a flood cannot starve the UDP socket, nor fill every slot with newcomers
READY_FILE_VERSION = 1


@dataclass(frozen=True)
class Listen:
    """Where to listen and whom to hear: a port of None disables that transport, 0 picks a free one;
    a non-empty `allow` (IPv4 addresses) admits only those senders; a TCP connection without a valid
    frame for `tcp_idle_timeout_s` is closed."""

    bind: str = "127.0.0.1"
    udp_port: int | None = 7400
    tcp_port: int | None = None
    allow: frozenset[str] = frozenset()
    tcp_idle_timeout_s: float = TCP_IDLE_TIMEOUT_S


@dataclass(frozen=True)
class Bound:
    """One listening socket: its transport, interface and the port it got (a free one when 0 was asked)."""

    transport: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.transport}://{self.host}:{self.port}"


@dataclass(eq=False)
class Connection:
    """One accepted TCP sender: its stream decoder, its address, the receive loop's wake-up it was
    accepted in, and when (monotonic seconds) it last delivered a valid frame, or was accepted while it has not."""

    decoder: StreamDecoder
    host: str
    sender: str
    wakeup: int
    active_s: float
    proven: bool = False

    def kept(self, now_s: float, wakeup: int) -> bool:
        """Not to be closed for a newcomer: streaming (a valid frame within TCP_PROVEN_S), or so new that
        the loop has not yet had a whole wake-up to read its first frame (the one it was accepted in may be past its turn)."""
        return now_s - self.active_s < TCP_PROVEN_S if self.proven else wakeup - self.wakeup < 2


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
    """The receive loop: one thread, non-blocking sockets, a flush, a diagnostics record and a check of
    free space (`guard`) every second; with `live`, the configuration readings go to the live estimator's
    process and its estimates into the log; with `view`, the live view's process gets the readings (without `live`),
    the estimates and each second's per-source health. Stops on SIGINT/SIGTERM, after `duration_s`, when `stop()`
    says so, when free space falls below the guard's threshold, or when a write fails; `stopped` says which."""

    def __init__(
        self,
        listen: Listen,
        ingest: Ingest,
        series: LogSeries,
        guard: DiskGuard | None = None,
        live: LiveProcess | None = None,
        view: ViewFeed | None = None,
    ) -> None:
        self.ingest, self.series, self.guard, self.live, self.view = ingest, series, guard, live, view
        self._observe = live.observe if live is not None else view.observe if view is not None else None  # the readings
        self.clock = SteadyClock()
        self.listen = listen
        self.selector = selectors.DefaultSelector()
        self.connections: dict[socket.socket, Connection] = {}
        self.udp_senders: dict[tuple[str, int], tuple[str, bool]] = {}
        self.addresses: list[Bound] = []
        self.running = False
        self.wakeups = 0
        self.failure: str | None = None  # why the run ended in error (the command exits non-zero)
        self.stopped = "stopped"  # why the run ended, in the end-of-run metadata
        self.write_failed = False
        self.udp_buffer_bytes = 0
        if listen.udp_port is None and listen.tcp_port is None:
            raise UserError("nothing to listen on: enable UDP (--udp-port), TCP (--tcp-port) or both")
        if listen.udp_port is not None:
            udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.udp_buffer_bytes = widen_receive_buffer(udp, UDP_BUFFER_BYTES)
            self._bind(udp, Bound("udp", listen.bind, listen.udp_port), self._read_udp)
        if listen.tcp_port is not None:
            server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._bind(server, Bound("tcp", listen.bind, listen.tcp_port), self._accept)
            server.listen(TCP_BACKLOG)

    def _bind(self, sock: socket.socket, asked: Bound, handler: Callable[[socket.socket], object]) -> None:
        """Bind `sock` where `asked` says and watch it; a port in use (or any other refusal) is a UserError
        naming transport, host and port, with every socket bound so far closed again."""
        try:
            sock.bind((asked.host, asked.port))
        except OSError as exc:
            sock.close()
            self._close_sockets()
            reason = exc.strerror or str(exc)
            raise UserError(f"cannot listen on {asked}: {reason[:1].lower()}{reason[1:]}") from None
        sock.setblocking(False)
        self.selector.register(sock, selectors.EVENT_READ, handler)
        self.addresses.append(Bound(asked.transport, asked.host, sock.getsockname()[1]))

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
            self.write_failed = True
            self.stopped = self.failure = f"cannot write the log ({exc})"
        finally:
            try:
                self.close()  # still under these handlers: a size limit met while sealing the file is an error too
            finally:
                for sig, handler in previous.items():
                    signal.signal(sig, handler)

    def _loop(self, start: float, next_flush: float, duration_s: float | None, on_second) -> None:
        next_sweep = start + SWEEP_PERIOD_S
        while self.running:
            now = time.monotonic()
            if duration_s is not None and now - start >= duration_s:
                self.stopped = "duration reached"
                break
            self.wakeups += 1
            for key, _ in self._in_turn(self.selector.select(timeout=max(0.0, min(next_flush - now, 0.1)))):
                key.data(key.fileobj)
            if self.live is not None:
                self._write_estimates()
            now = time.monotonic()
            if self.view is not None:
                self.view.exchange(now, self.clock.now_ns())
            if now >= next_sweep:
                self._close_idle(now)
                next_sweep = now + SWEEP_PERIOD_S
            if now >= next_flush:
                if on_second:
                    on_second(self)
                now_ns = self.clock.now_ns()
                if self.view is not None:
                    self.view.health(now_ns, self.ingest.health(now_ns))
                self._write(self.ingest.diagnostics(now_ns))
                self._flush()
                self._check_disk(now)
                next_flush += FLUSH_PERIOD_S

    def _check_disk(self, now_s: float) -> None:
        """Stop (the file is then closed properly) when free space is below the guard's threshold, or when it
        refused to start the next split file; the reason goes to /squad/events and the end-of-run metadata."""
        low = self.series.refused or (self.guard.check(now_s, self.series.written_bytes()) if self.guard else None)
        if low is None:
            return
        self.stopped = self.failure = f"low disk space: {low}"
        self._write(event(self.clock.now_ns(), "recorder", "disk_low", self.stopped))
        self.running = False

    def close(self) -> None:
        """Drain and close the file properly; after a write failure, end it at its last flush (`LogSeries.seal`),
        a valid log of everything flushed, or, where not even that fits, a file that `recorder recover` reads."""
        try:
            if not self.write_failed:
                self._drain()
            last = self.live.stop(self.clock.now_ns()) if self.live is not None else []  # after the drain: no backlog
            if self.view is not None:
                self.view.estimated(last)
            if self.write_failed:
                self._seal()
            else:
                for record in last:
                    self._write(record)
                self.series.close(self._end())
        except (OSError, LogWriteFailed) as exc:
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
            self.stopped = self.failure = f"cannot finish the log ({reason})"
            self._seal()
        finally:
            self._close_sockets()
            if self.view is not None:  # the log first: the view may take a while to flush
                self.view.stop(self.clock.now_ns())

    def _end(self) -> dict[str, str]:
        """The end-of-run metadata: end time, the counters and why the run stopped."""
        return run_metadata(end_time_ns=str(self.clock.now_ns()), summary=self.ingest.summary(), stopped=self.stopped)

    def _seal(self) -> None:
        if self.series.seal(self._end()):
            self.failure = f"{self.failure}; the log ends at its last flush, a valid MCAP of everything flushed"
        else:
            self.failure = f"{self.failure}; what was flushed is kept: `recorder recover` it"

    def _close_sockets(self) -> None:
        for key in list(self.selector.get_map().values()):
            cast(socket.socket, key.fileobj).close()
        self.selector.close()

    def stop(self) -> None:
        self.running = False

    def _on_signal(self, signum, frame) -> None:
        self.stopped = f"stopped by {signal.Signals(signum).name}"
        self.running = False

    def _write_estimates(self) -> None:
        """Every LiveProcess.BATCH_S: the readings batched so far to the estimator, the estimates it finished to the log."""
        records = cast(LiveProcess, self.live).exchange(time.monotonic(), self.clock.now_ns())
        for record in records:
            self._write(record)
        if self.view is not None and records:
            self.view.estimated(records)

    def _write(self, record: tuple) -> None:
        topic, message, log_time, publish_time = record
        if self._observe is not None and topic == TOPIC_JOINTS:
            self._observe(publish_time, message["name"], message["position"])
        try:
            self.series.writer(log_time).write(topic, message, log_time, publish_time)
        except OSError as exc:
            raise LogWriteFailed(exc.strerror or str(exc)) from exc

    def _flush(self) -> None:
        try:
            self.series.flush()
        except OSError as exc:
            raise LogWriteFailed(exc.strerror or str(exc)) from exc

    def _read_udp(self, sock: socket.socket) -> bool:
        """Read a batch of datagrams; True when it was full (more may be waiting)."""
        ingest, known = self.ingest, self.udp_senders
        for _ in range(UDP_BATCH):
            try:
                data, address = sock.recvfrom(65536)
            except BlockingIOError:
                return False
            sender, admitted = known.get(address) or self._udp_sender(address)
            now = self.clock.now_ns()
            if not admitted:
                self._write(ingest.refused(data, "not_allowed", now, "udp", sender))
                continue
            for record in ingest.datagram(data, now, "udp", sender):
                self._write(record)
        return True

    def _udp_sender(self, address: tuple[str, int]) -> tuple[str, bool]:
        """A UDP sender's name ("host:port") and whether `--allow` admits it, remembered for the next datagram
        (a squad has a few senders; a flood from many addresses only refills the memo)."""
        if len(self.udp_senders) >= UDP_SENDERS_KEPT:
            self.udp_senders.clear()
        host, port = address
        entry = self.udp_senders[address] = f"{host}:{port}", not self.listen.allow or host in self.listen.allow
        return entry

    def _accept(self, server: socket.socket) -> None:
        for _ in range(ACCEPT_BATCH):
            try:
                conn, (host, port) = server.accept()
            except OSError:
                return  # none left, one its peer aborted, or no descriptor free: the next wake-up tries again
            self._admit(conn, host, f"{host}:{port}")

    def _admit(self, conn: socket.socket, host: str, sender: str) -> None:
        """Take a connection from an allowed address. When its address holds its share, or every slot is
        taken, the longest idle connection (of that address, or of any) makes room, unless it is streaming
        or brand new; when all are, the newcomer is refused. So silent connections cannot lock a robot out."""
        if self.listen.allow and host not in self.listen.allow:
            conn.close()
            self.ingest.rejected["not_allowed"] += 1
            return
        now_s = time.monotonic()
        same = [item for item in self.connections.items() if item[1].host == host]
        if len(same) >= MAX_TCP_PER_ADDRESS or len(self.connections) >= MAX_TCP_CLIENTS:
            pool = same if len(same) >= MAX_TCP_PER_ADDRESS else self.connections.items()
            idle = [item for item in pool if not item[1].kept(now_s, self.wakeups)]
            if not idle:
                conn.close()
                self.ingest.rejected["tcp_connection_refused"] += 1
                return
            self._drop(min(idle, key=lambda item: item[1].active_s)[0], "tcp_connection_evicted")
        conn.setblocking(False)
        self.connections[conn] = Connection(StreamDecoder(self.ingest.key), host, sender, self.wakeups, now_s)
        self.selector.register(conn, selectors.EVENT_READ, self._read_tcp)

    def _in_turn(self, ready: list[tuple[selectors.SelectorKey, int]]) -> list[tuple[selectors.SelectorKey, int]]:
        """The sockets of one wake-up with the TCP connections in the order they were accepted, after the rest: a robot's
        old connection (its last frames and its close) is read before its new one, which then takes over alone."""
        order: dict[object, int] = {conn: k for k, conn in enumerate(self.connections)}
        return sorted(ready, key=lambda item: order.get(item[0].fileobj, -1))

    def _read_tcp(self, conn: socket.socket) -> None:
        """What a connection holds now, up to TCP_READS_PER_WAKEUP reads: a close is seen in the same wake-up as the
        last bytes before it, and no stream starves the rest."""
        for _ in range(TCP_READS_PER_WAKEUP):
            if conn not in self.connections:
                return  # closed to make room earlier in this wake-up, or by its sender
            try:
                chunk = conn.recv(TCP_READ_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionError:
                chunk = b""
            if not chunk:
                self._drop(conn)
                return
            self._feed(conn, chunk)

    def _feed(self, conn: socket.socket, chunk: bytes) -> None:
        connection = self.connections[conn]
        now, valid = self.clock.now_ns(), False
        for raw, decoded in connection.decoder.feed(chunk):
            valid = valid or isinstance(decoded, Frame)
            for record in self.ingest.decoded(raw, decoded, now, "tcp", connection.sender):
                self._write(record)
        if valid:
            connection.active_s, connection.proven = time.monotonic(), True

    def _close_idle(self, now_s: float) -> None:
        timeout = self.listen.tcp_idle_timeout_s
        for conn in [conn for conn, connection in self.connections.items() if now_s - connection.active_s > timeout]:
            self._drop(conn, "tcp_connection_idle")

    def _drop(self, conn: socket.socket, reason: str | None = None) -> None:
        """Close a TCP connection (`reason`: why the recorder closed it, counted); bytes it left inside a
        frame are kept as truncated, and the sources it sent may come from another sender without a conflict."""
        connection = self.connections.pop(conn)
        self.selector.unregister(conn)
        conn.close()
        if reason is not None:
            self.ingest.rejected[reason] += 1
        self.ingest.sender_left("tcp", connection.sender)
        if connection.decoder.pending():
            cut, left = Rejection(Reason.TRUNCATED, "connection closed inside a frame"), bytes(connection.decoder.buffer)
            for record in self.ingest.decoded(left, cut, self.clock.now_ns(), "tcp", connection.sender):
                self._write(record)

    def _drain(self) -> None:
        """Read what the kernel still holds for UDP before closing: all of it, a busy machine's backlog
        included, or for DRAIN_S while senders go on."""
        deadline = time.monotonic() + DRAIN_S
        for key in list(self.selector.get_map().values()):
            if key.data == self._read_udp:
                while self._read_udp(cast(socket.socket, key.fileobj)) and time.monotonic() < deadline:
                    pass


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
    write_file(path, to_json(document, sort_keys=False) + "\n")


def default_stem(now: float | None = None) -> str:
    """File stem of a run started now: run_YYYYmmdd_HHMMSS (UTC)."""
    return time.strftime("run_%Y%m%d_%H%M%S", time.gmtime(now))
