"""From received bytes to log messages: decoding, de-duplication, loss and clock bookkeeping,
calibration. Transport-free, so the network loop and the tests drive it the same way."""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field

from recorder.calibration import Calibration
from recorder.log_format import TOPIC_DIAGNOSTICS, TOPIC_JOINTS, TOPIC_RAW, TOPIC_REFERENCE, TOPIC_REJECTED, pose_message, stamp
from recorder.wire import SOURCES, Frame, Kind, Rejection, Source, decode

SEQUENCE_WINDOW = 4096
CLOCK_WINDOW_S = 10


@dataclass
class SourceStats:
    """What arrived from one source: counts, sequence gaps, clock offset."""

    received: int = 0
    duplicates: int = 0
    reordered: int = 0
    highest: int | None = None
    missing: set[int] = field(default_factory=set)
    gaps: deque = field(default_factory=deque)
    lost_for_good: int = 0
    jumps: int = 0
    recent: deque = field(default_factory=lambda: deque(maxlen=SEQUENCE_WINDOW))
    recent_set: set[int] = field(default_factory=set)
    offset_minima: deque = field(default_factory=lambda: deque(maxlen=CLOCK_WINDOW_S))
    second_min: float = math.inf
    received_this_second: int = 0

    @property
    def lost(self) -> int:
        """Sequence numbers skipped and not (yet) arrived late."""
        return self.lost_for_good + len(self.missing)

    def accept(self, sequence: int) -> bool:
        """Book a sequence number; False for a duplicate (already seen recently)."""
        if sequence in self.recent_set:
            self.duplicates += 1
            return False
        if len(self.recent) == SEQUENCE_WINDOW:
            self.recent_set.discard(self.recent[0])
        self.recent.append(sequence)
        self.recent_set.add(sequence)
        self.received += 1
        self.received_this_second += 1
        step = None if self.highest is None else sequence - self.highest
        if step is None or abs(step) > SEQUENCE_WINDOW:
            # First frame, or the source restarted or jumped: start counting afresh from here.
            self.jumps += step is not None
            self.highest = sequence
        elif step > 0:
            skipped = range(self.highest + 1, sequence)
            self.missing.update(skipped)
            self.gaps.extend(skipped)
            self.highest = sequence
            self._forget_old_gaps()
        else:
            self.reordered += 1
            self.missing.discard(sequence)
        return True

    def _forget_old_gaps(self) -> None:
        """Gaps older than the window will not be filled any more; count them and let go, so
        memory stays flat on long lossy runs."""
        horizon = self.highest - SEQUENCE_WINDOW
        while self.gaps and self.gaps[0] < horizon:
            gap = self.gaps.popleft()
            if gap in self.missing:
                self.missing.discard(gap)
                self.lost_for_good += 1

    def observe_clock(self, receive_ns: int, source_ns: int) -> None:
        self.second_min = min(self.second_min, receive_ns - source_ns)

    def offset_ns(self) -> float:
        """Receive clock minus source clock: the smallest difference of the last seconds
        (the network only ever adds delay)."""
        return min([*self.offset_minima, self.second_min])

    def roll_second(self) -> None:
        if math.isfinite(self.second_min):
            self.offset_minima.append(self.second_min)
        self.second_min = math.inf
        self.received_this_second = 0


class Ingest:
    """Turns received bytes into (topic, message, log_time, publish_time) records."""

    def __init__(self, calibration: Calibration, key: bytes | None = None) -> None:
        self.calibration = calibration
        self.key = key
        self.stats = {source.id: SourceStats() for source in SOURCES.values()}
        self.rejected: Counter = Counter()

    def datagram(self, data: bytes, receive_ns: int, transport: str) -> list[tuple]:
        return self.decoded(data, decode(data, self.key), receive_ns, transport)

    def decoded(self, data: bytes, frame: Frame | Rejection, receive_ns: int, transport: str) -> list[tuple]:
        """Records for one decoded (or rejected) frame."""
        if isinstance(frame, Rejection):
            self.rejected[frame.reason.value] += 1
            raw = {"receive_stamp": stamp(receive_ns), "transport": transport, "reason": frame.reason.value, "data": data}
            return [(TOPIC_REJECTED, raw, receive_ns, receive_ns)]
        stats = self.stats[frame.source.id]
        if not stats.accept(frame.sequence):
            self.rejected["duplicate"] += 1
            raw = {"receive_stamp": stamp(receive_ns), "transport": transport, "reason": "duplicate", "data": data}
            return [(TOPIC_REJECTED, raw, receive_ns, receive_ns)]
        stats.observe_clock(receive_ns, frame.source_time_ns)
        published = frame.source_time_ns + int(stats.offset_ns())
        raw = {"receive_stamp": stamp(receive_ns), "transport": transport, "reason": "", "data": data}
        return [(TOPIC_RAW, raw, receive_ns, frame.source_time_ns), self._measurement(frame, receive_ns, published)]

    def _measurement(self, frame: Frame, receive_ns: int, published_ns: int) -> tuple:
        source: Source = frame.source
        header = {"stamp": stamp(published_ns), "frame_id": source.name}
        if source.kind is Kind.TRACKER:
            return TOPIC_REFERENCE, pose_message(published_ns, source.name, *frame.values), receive_ns, published_ns
        if source.kind is Kind.ANCHOR:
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
                "received": stats.received, "lost": stats.lost, "duplicates": stats.duplicates,
                "reordered": stats.reordered, "sequence_jumps": stats.jumps, "rate_hz": stats.received_this_second,
                "clock_offset_ms": f"{offset / 1e6:.3f}" if math.isfinite(offset) else "unknown",
            }
            level = 0 if stats.received_this_second else 3
            statuses.append({"level": level, "name": f"recorder/{source.name}", "message": "ok" if level == 0 else "no data",
                             "hardware_id": source.name, "values": [{"key": k, "value": str(v)} for k, v in values.items()]})
            stats.roll_second()
        statuses.append({"level": 1 if self.rejected else 0, "name": "recorder/rejected", "message": "",
                         "hardware_id": "recorder",
                         "values": [{"key": k, "value": str(v)} for k, v in sorted(self.rejected.items())]})
        return TOPIC_DIAGNOSTICS, {"header": {"stamp": stamp(now_ns), "frame_id": "recorder"}, "status": statuses}, now_ns, now_ns

    def summary(self) -> dict:
        """Counters per source and rejections, for the end-of-run metadata and the printout."""
        return {
            "sources": {SOURCES[i].name: {"received": s.received, "lost": s.lost, "duplicates": s.duplicates, "reordered": s.reordered,
                                     "sequence_jumps": s.jumps}
                        for i, s in self.stats.items() if s.received or s.duplicates},
            "rejected": dict(self.rejected),
        }
