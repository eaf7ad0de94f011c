"""From received bytes to log messages: decoding, de-duplication, loss and clock bookkeeping,
calibration. Transport-free, so the network loop and the tests drive it the same way."""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

from recorder.calibration import Calibration
from recorder.log_format import (
    TOPIC_DIAGNOSTICS,
    TOPIC_EVENTS,
    TOPIC_JOINTS,
    TOPIC_RAW,
    TOPIC_REFERENCE,
    TOPIC_REJECTED,
    pose_message,
    stamp,
)
from recorder.wire import SOURCES, Frame, Kind, Rejection, Source, decode

SEQUENCE_WINDOW = 4096
CLOCK_WINDOW_S = 10
SILENCE_NS = 1_000_000_000  # a source quiet for longer than this has gone away; its return is an event
SILENCE_INTERVALS = 10  # ... or, for a slow source, for this many of its usual intervals
RHYTHM_FRAMES = 5  # frames of a source before its usual interval is known and a silence can be told
CLOCK_JUMP_NS = 1_000_000_000  # a source clock off the running estimate by more than this has jumped
REJECTED_KEEP_BYTES = 256  # of a refused datagram, enough to see what it was; a flood of huge ones cannot fill the disk
MAX_CLAIMANTS = 16  # senders told apart per source when several claim it; more are still kept in /squad/raw, not listed
ANCHOR, TRACKER = Kind.ANCHOR, Kind.TRACKER  # looked up once: an Enum member's lookup is slow for a per-frame path


@dataclass
class SourceStats:
    """What arrived from one source: counts, sequence gaps, silences, clock offset and jumps."""

    received: int = 0
    duplicates: int = 0
    reordered: int = 0
    highest: int | None = None
    missing: set[int] = field(default_factory=set)
    skipped: deque = field(default_factory=deque)
    lost_for_good: int = 0
    jumps: int = 0
    recent: deque = field(default_factory=lambda: deque(maxlen=SEQUENCE_WINDOW))
    recent_set: set[int] = field(default_factory=set)
    offset_minima: deque = field(default_factory=lambda: deque(maxlen=CLOCK_WINDOW_S))
    window_min: float = math.inf  # the smallest of offset_minima, kept as they change
    second_min: float = math.inf
    received_this_second: int = 0
    last_receive_ns: int | None = None
    interval_ns: float = 0.0  # running mean time between frames
    silences: int = 0
    silent_ns: int = 0
    clock_jumps: int = 0
    sender: str | None = None  # "host:port" its last frame came from
    claimants: dict[str, None] = field(default_factory=dict)  # "transport://host:port" of each sender claiming it, first first

    @property
    def lost(self) -> int:
        """Sequence numbers skipped and not (yet) arrived late."""
        return self.lost_for_good + len(self.missing)

    def accept(self, sequence: int, after_silence: bool = False) -> bool:
        """Book a sequence number; False for a duplicate (already seen recently). After a
        silence, a number at or behind the highest means the source restarted, not a duplicate."""
        step = None if self.highest is None else sequence - self.highest
        restarted = step is not None and after_silence and step <= 0
        if restarted:
            self.recent.clear()
            self.recent_set.clear()
        if sequence in self.recent_set:
            self.duplicates += 1
            return False
        if len(self.recent) == SEQUENCE_WINDOW:
            self.recent_set.discard(self.recent[0])
        self.recent.append(sequence)
        self.recent_set.add(sequence)
        self.received += 1
        self.received_this_second += 1
        if step is None or abs(step) > SEQUENCE_WINDOW or restarted:
            # First frame, or the source restarted or jumped: what it skipped before will not come.
            self.jumps += step is not None
            self.lost_for_good += len(self.missing)
            self.missing.clear()
            self.skipped.clear()
            self.highest = sequence
        elif step > 0:
            if step > 1:
                skipped = range(sequence - step + 1, sequence)  # just past the highest so far, up to this one
                self.missing.update(skipped)
                self.skipped.extend(skipped)
            self.highest = sequence
            if self.skipped:
                self._forget_old_gaps(sequence)
        else:
            self.reordered += 1
            self.missing.discard(sequence)
        return True

    def _forget_old_gaps(self, highest: int) -> None:
        """Gaps older than the window will not be filled any more; count them and let go, so
        memory stays flat on long lossy runs."""
        horizon = highest - SEQUENCE_WINDOW
        while self.skipped and self.skipped[0] < horizon:
            gap = self.skipped.popleft()
            if gap in self.missing:
                self.missing.discard(gap)
                self.lost_for_good += 1

    def silence_before(self, receive_ns: int) -> int | None:
        """Nanoseconds this source was quiet before a frame received now, when longer than
        SILENCE_NS and than SILENCE_INTERVALS of its usual interval (it went away and came
        back); None otherwise."""
        previous, self.last_receive_ns = self.last_receive_ns, receive_ns
        if previous is None:
            return None
        quiet = receive_ns - previous
        learning = self.received < RHYTHM_FRAMES
        if learning or quiet <= max(SILENCE_NS, SILENCE_INTERVALS * self.interval_ns):
            self.interval_ns += (quiet - self.interval_ns) / (self.received if learning else 20)
            return None
        self.silences += 1
        self.silent_ns += quiet
        return quiet

    def observe_clock(self, receive_ns: int, source_ns: int) -> int | None:
        """Book a frame's clock difference; when it is off the running estimate by more than
        CLOCK_JUMP_NS the source clock jumped: start the estimate afresh from this frame and
        return by how much the source clock moved (positive: forward)."""
        difference = receive_ns - source_ns
        estimate = self.offset_ns()
        if math.isfinite(estimate) and abs(difference - estimate) > CLOCK_JUMP_NS:
            self.clock_jumps += 1
            self.offset_minima.clear()
            self.window_min = math.inf
            self.second_min = difference
            return int(estimate - difference)
        if difference < self.second_min:
            self.second_min = difference
        return None

    def offset_ns(self) -> float:
        """Receive clock minus source clock: the smallest difference of the last seconds
        (the network only ever adds delay)."""
        return min(self.window_min, self.second_min)

    def roll_second(self) -> None:
        if math.isfinite(self.second_min):
            self.offset_minima.append(self.second_min)
            self.window_min = min(self.offset_minima)
        self.second_min = math.inf
        self.received_this_second = 0


class Ingest:
    """Turns received bytes into (topic, message, log_time, publish_time) records. `warn` gets a
    line for the operator when something needs their attention now (two senders claiming one source)."""

    def __init__(self, calibration: Calibration, key: bytes | None = None, warn: Callable[[str], None] | None = None) -> None:
        self.calibration = calibration
        self.key = key
        self.warn = warn
        self.stats = {source.id: SourceStats() for source in SOURCES.values()}
        self.rejected: Counter = Counter()
        self.conflicts: dict[str, list[str]] = {}  # source name: the senders that claimed it at once, first the one it had
        self.warned: set[str] = set()

    def datagram(self, data: bytes, receive_ns: int, transport: str, sender: str = "") -> list[tuple]:
        return self.decoded(data, decode(data, self.key), receive_ns, transport, sender)

    def decoded(self, data: bytes, frame: Frame | Rejection, receive_ns: int, transport: str, sender: str = "") -> list[tuple]:
        """Records for one decoded (or rejected) frame from `sender` ("host:port")."""
        if isinstance(frame, Rejection):
            return [self.refused(data, frame.reason.value, receive_ns, transport, sender)]
        stats = self.stats[frame.source.id]
        silent = stats.silence_before(receive_ns)
        claimed = self._claim(stats, frame, receive_ns, transport, sender, silent) if sender != stats.sender else []
        if not stats.accept(frame.sequence, after_silence=silent is not None):
            self.rejected["duplicate"] += 1
            raw = {"receive_stamp": stamp(receive_ns), "transport": transport, "sender": sender, "reason": "duplicate"}
            return [*claimed, (TOPIC_REJECTED, {**raw, "data": data}, receive_ns, receive_ns)]
        source_ns = frame.source_time_ns
        jump = stats.observe_clock(receive_ns, source_ns)
        published = source_ns + int(stats.offset_ns())
        raw = {"receive_stamp": stamp(receive_ns), "transport": transport, "sender": sender, "reason": "", "data": data}
        records = [(TOPIC_RAW, raw, receive_ns, source_ns), self._measurement(frame, receive_ns, published)]
        if claimed or silent is not None or jump is not None:
            return [*claimed, *self._events(frame, receive_ns, silent, jump), *records]
        return records

    def refused(self, data: bytes, reason: str, receive_ns: int, transport: str, sender: str) -> tuple:
        """Count a refused datagram or byte run and keep its first bytes on /squad/rejected."""
        self.rejected[reason] += 1
        raw = {
            "receive_stamp": stamp(receive_ns),
            "transport": transport,
            "sender": sender,
            "reason": reason,
            "data": data[:REJECTED_KEEP_BYTES],
        }
        return TOPIC_REJECTED, raw, receive_ns, receive_ns

    def sender_left(self, transport: str, sender: str) -> None:
        """A sender is gone (its TCP connection closed): it no longer claims its sources, so whoever sends them
        next, alone, takes over without a conflict."""
        for stats in self.stats.values():
            stats.claimants.pop(f"{transport}://{sender}", None)

    def _claim(
        self, stats: SourceStats, frame: Frame, receive_ns: int, transport: str, sender: str, silent: int | None
    ) -> list[tuple]:
        """A frame of a source from another sender than its last one. The first, one after a silence, or
        one after every claimant left is the robot (back from a new address); one beside a claimant is a
        second sender: an event per source and sender, a warning per sender, listed in the summary."""
        origin = f"{transport}://{sender}"
        stats.sender = sender
        if silent is not None or not stats.claimants:
            stats.claimants = {origin: None}
            return []
        if origin in stats.claimants or len(stats.claimants) >= MAX_CLAIMANTS:
            return []
        previous = next(iter(stats.claimants))
        stats.claimants[origin] = None
        name = frame.source.name
        listed = self.conflicts.setdefault(name, [])
        listed += [who for who in (previous, origin) if who not in listed][: MAX_CLAIMANTS - len(listed)]
        if self.warn is not None and origin not in self.warned and len(self.warned) < MAX_CLAIMANTS:
            self.warned.add(origin)
            self.warn(
                f"{origin} sends {name} too, which {previous} sends: two senders claim one source and their frames mix "
                "in this log (each frame's sender is kept in /squad/raw; `--allow HOST` admits only the robots)"
            )
        return [
            event(
                receive_ns,
                name,
                "second_sender",
                f"{origin} sends {name} too, beside {previous}",
                sender=origin,
                first_sender=previous,
                sequence=str(frame.sequence),
            )
        ]

    def _events(self, frame: Frame, receive_ns: int, silent: int | None, jump: int | None) -> list[tuple]:
        """/squad/events records for a source that came back after a silence or whose clock jumped."""
        events = []
        if silent is not None:
            events.append(
                event(
                    receive_ns,
                    frame.source.name,
                    "silence",
                    f"no frames for {silent / 1e9:.3f} s; back at sequence {frame.sequence}",
                    silent_s=f"{silent / 1e9:.3f}",
                    since=str(receive_ns - silent),
                    sequence=str(frame.sequence),
                )
            )
        if jump is not None:
            events.append(
                event(
                    receive_ns,
                    frame.source.name,
                    "clock_jump",
                    f"source clock jumped {jump / 1e9:+.3f} s; stamps follow the receive clock from sequence {frame.sequence}",
                    jump_s=f"{jump / 1e9:+.3f}",
                    sequence=str(frame.sequence),
                )
            )
        return events

    def _measurement(self, frame: Frame, receive_ns: int, published_ns: int) -> tuple:
        source: Source = frame.source
        kind = source.kind
        if kind is TRACKER:
            return TOPIC_REFERENCE, pose_message(published_ns, source.name, *frame.values), receive_ns, published_ns
        header = {"stamp": stamp(published_ns), "frame_id": source.name}
        if kind is ANCHOR:
            u, l = self.calibration.anchor(source.index, *frame.values)
            names, positions = [f"l{source.index}", f"u{source.index}"], [l, u]
        else:
            names = ["alpha" if source.index == 0 else "beta"]
            positions = [self.calibration.inclination(source.index, frame.values[0])]
        message = {"header": header, "name": names, "position": positions, "velocity": [], "effort": []}
        return TOPIC_JOINTS, message, receive_ns, published_ns

    def diagnostics(self, now_ns: int) -> tuple:
        """One DiagnosticArray with each source's counters and clock offset, then a new second."""
        statuses = []
        for source_id, stats in self.stats.items():
            source = SOURCES[source_id]
            offset = stats.offset_ns()
            values = {
                "received": stats.received,
                "lost": stats.lost,
                "duplicates": stats.duplicates,
                "reordered": stats.reordered,
                "sequence_jumps": stats.jumps,
                "silences": stats.silences,
                "clock_jumps": stats.clock_jumps,
                "rate_hz": stats.received_this_second,
                "clock_offset_ms": f"{offset / 1e6:.3f}" if math.isfinite(offset) else "unknown",
            }
            level = 0 if stats.received_this_second else 3
            statuses.append(
                {
                    "level": level,
                    "name": f"recorder/{source.name}",
                    "message": "ok" if level == 0 else "no data",
                    "hardware_id": source.name,
                    "values": [{"key": k, "value": str(v)} for k, v in values.items()],
                }
            )
            stats.roll_second()
        statuses.append(
            {
                "level": 1 if self.rejected else 0,
                "name": "recorder/rejected",
                "message": "",
                "hardware_id": "recorder",
                "values": [{"key": k, "value": str(v)} for k, v in sorted(self.rejected.items())],
            }
        )
        return TOPIC_DIAGNOSTICS, {"header": {"stamp": stamp(now_ns), "frame_id": "recorder"}, "status": statuses}, now_ns, now_ns

    def health(self, now_ns: int) -> list[tuple[str, int, int, float, float]]:
        """Per source (name, frames this second, lost, seconds since its last frame, clock offset in ms; NaN where not
        known yet), as `diagnostics` (call this first: it starts a new second) and the status line count them: the live
        view's per-source health."""
        rows = []
        for source_id, stats in self.stats.items():
            silent_s = math.nan if stats.last_receive_ns is None else (now_ns - stats.last_receive_ns) / 1e9
            offset_ms = stats.offset_ns() / 1e6
            rows.append(
                (
                    SOURCES[source_id].name,
                    stats.received_this_second,
                    stats.lost,
                    silent_s,
                    offset_ms if math.isfinite(offset_ms) else math.nan,
                )
            )
        return rows

    def summary(self) -> dict:
        """Counters per source and rejections, for the end-of-run metadata and the printout."""
        return {
            "sources": {
                SOURCES[i].name: {
                    "received": s.received,
                    "lost": s.lost,
                    "duplicates": s.duplicates,
                    "reordered": s.reordered,
                    "sequence_jumps": s.jumps,
                    "silences": s.silences,
                    "silent_s": round(s.silent_ns / 1e9, 3),
                    "clock_jumps": s.clock_jumps,
                }
                for i, s in self.stats.items()
                if s.received or s.duplicates
            },
            "rejected": dict(self.rejected),
            "conflicting_senders": {name: list(senders) for name, senders in self.conflicts.items()},
        }


def event(now_ns: int, source: str, kind: str, message: str, **values: str) -> tuple:
    """One /squad/events record: a DiagnosticArray holding a single WARN status about `source`."""
    status = {
        "level": 1,
        "name": f"recorder/{source}/{kind}",
        "message": message,
        "hardware_id": source,
        "values": [{"key": k, "value": v} for k, v in values.items()],
    }
    return TOPIC_EVENTS, {"header": {"stamp": stamp(now_ns), "frame_id": "recorder"}, "status": [status]}, now_ns, now_ns
