"""`recorder info`: what a log holds, and what of it could not be read. An intact log (its summary and data section
pass their CRCs) is read through its summary and index; any other is salvaged (every chunk is checked against its
CRC, so a flipped byte is found whether or not the file was closed)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
from mcap.records import Channel, Statistics

from cablesquad.errors import UserError
from recorder.indexed import IndexedLog, open_indexed
from recorder.log_format import METADATA_END, METADATA_RUN
from recorder.salvage import Salvage, salvage

HEADED = {
    "sensor_msgs/msg/JointState",
    "geometry_msgs/msg/PoseStamped",
    "diagnostic_msgs/msg/DiagnosticArray",
}  # std_msgs/Header first
FRAME_ID_AT = 4 + 8 + 4  # a CDR message's header.frame_id: after the encapsulation, the stamp and the string's length


def describe(path: Path) -> dict:
    """Topics with counts and rates, duration, run metadata, end-of-run counters, and damage with exact counts. An
    intact log with statistics is described through its summary and index (recorder/indexed.py), any other from
    salvaging it; both give the same description of an intact log."""
    indexed = open_indexed(path)
    stats = indexed.statistics if indexed is not None else None
    log: Salvage | IndexedLog
    if indexed is None or stats is None:
        log = salvage(path)
        health = _salvaged(log)
    else:
        log, health = indexed, _intact(indexed, stats)
    meta = {m.name: {k: _maybe_json(v) for k, v in m.metadata.items()} for m in log.metadata}
    return (
        {"path": str(path)}
        | health
        | {
            "topics": _topics(log),
            "run": meta.get(METADATA_RUN, {}),
            "end": meta.get(METADATA_END, {}),
            "attachments": [a.name for a in log.attachments],
        }
    )


def _salvaged(found: Salvage) -> dict:
    """State, damage, message count and duration of a salvaged log."""
    times = [m.log_time for m in found.messages]
    return {
        "complete": found.complete,
        "intact": found.intact,
        "state": state(found),
        "damage": found.damage(),
        "unreadable_bytes": found.unreadable_bytes,
        "chunks": found.chunks,
        "lost_chunks": [asdict(c) for c in found.lost_chunks],
        "messages": len(found.messages),
        "messages_lost": found.lost_messages,
        "duration_s": _duration_s(min(times), max(times)) if times else 0.0,
    }


def _intact(log: IndexedLog, stats: Statistics) -> dict:
    """What `_salvaged` says of an intact log, from its summary and statistics."""
    return {
        "complete": True,
        "intact": True,
        "state": "complete",
        "damage": [],
        "unreadable_bytes": 0,
        "chunks": len(log.chunk_indexes),
        "lost_chunks": [],
        "messages": stats.message_count,
        "messages_lost": 0,
        "duration_s": _duration_s(stats.message_start_time, stats.message_end_time) if stats.message_count else 0.0,
    }


def _duration_s(first_ns: int, last_ns: int) -> float:
    return round((last_ns - first_ns) / 1e9, 3)


def log_files(given: tuple[Path, ...]) -> list[Path]:
    """The logs named, a folder standing for its *.mcap files in name order; a folder without any is refused."""
    paths: list[Path] = []
    for path in given:
        if not path.is_dir():
            paths.append(path)
            continue
        inside = sorted(p for p in path.glob("*.mcap") if p.is_file())
        if not inside:
            raise UserError(f"{path}: a folder without any .mcap log")
        paths += inside
    return paths


def state(found: Salvage) -> str:
    """The log's state in words: `complete`, or `damaged: ` and what could not be read."""
    return "complete" if found.intact else "damaged: " + "; ".join(found.damage())


def _topics(log: Salvage | IndexedLog) -> dict[str, dict]:
    """Per topic: messages read, the message type, and its rate: the sum of its sources' rates (a source is the
    `header.frame_id` of a message with a ROS header, else the topic as a whole), each over that source's own span.
    Only each source's count and first and last log time are kept, so memory does not grow with the log."""
    headed = {channel.id for channel in log.channels.values() if _has_header(log, channel)}
    spans: dict[int, dict[str, _Span]] = {channel_id: {} for channel_id in log.channels}
    for batch in log.batches(set(log.channels)):
        for channel_id in np.unique(batch.channels).tolist():
            rows = np.flatnonzero(batch.channels == channel_id)
            times = batch.log_times[rows]
            if channel_id not in headed:
                spans[channel_id].setdefault("", _Span()).add(times)
                continue
            sources = _frame_ids(batch.buffer, batch.starts[rows], batch.lengths[rows])
            for source in np.unique(sources).tolist():
                spans[channel_id].setdefault(source, _Span()).add(times[sources == source])
    topics = {}
    for channel in log.channels.values():
        counts = {name: span.count for name, span in spans[channel.id].items()}
        rates = {name: span.rate_hz() for name, span in spans[channel.id].items()}
        known = [rate for rate in rates.values() if rate is not None]
        topics[channel.topic] = {
            "messages": sum(counts.values()),
            "rate_hz": round(sum(known), 2) if known else None,
            "sources": {name: {"messages": counts[name], "rate_hz": rates[name]} for name in sorted(counts) if name},
            "type": _schema_name(log, channel),
        }
    return topics


class _Span:
    """One source's messages: how many, and the log times of its first and last."""

    def __init__(self) -> None:
        self.count, self.first_ns, self.last_ns = 0, 0, 0

    def add(self, times_ns: np.ndarray) -> None:
        first, last = int(times_ns.min()), int(times_ns.max())
        self.first_ns, self.last_ns = (min(self.first_ns, first), max(self.last_ns, last)) if self.count else (first, last)
        self.count += len(times_ns)

    def rate_hz(self) -> float | None:
        """Messages a second: intervals over the span from the first to the last message, so a log and a truncated
        copy of it give the same rate; None for fewer than two messages or no span."""
        span_s = (self.last_ns - self.first_ns) / 1e9 if self.count > 1 else 0.0
        return round((self.count - 1) / span_s, 2) if span_s else None


def _schema_name(log: Salvage | IndexedLog, channel: Channel) -> str:
    return log.schemas[channel.schema_id].name if channel.schema_id in log.schemas else ""


def _has_header(log: Salvage | IndexedLog, channel: Channel) -> bool:
    """Whether the channel's messages are CDR with a ROS `std_msgs/Header` first, whose frame_id names the source."""
    return channel.message_encoding == "cdr" and _schema_name(log, channel) in HEADED


def _frame_ids(buffer: bytes, starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """`header.frame_id` of each CDR message that starts with a std_msgs/Header (stamp, then the string; "" for a
    message too short to hold its length), read a string length at a time rather than a message at a time."""
    raw = np.frombuffer(buffer, dtype=np.uint8)
    out = np.full(len(starts), "", dtype=object)
    rows = np.flatnonzero(lengths >= FRAME_ID_AT)
    at = starts[rows]
    size_bytes = raw[at[:, None] + np.arange(FRAME_ID_AT - 4, FRAME_ID_AT)].copy()
    little = raw[at + 1] == 1
    sizes = np.where(little, size_bytes.view("<u4").ravel(), size_bytes.view(">u4").ravel()).astype(np.int64)
    sizes = np.minimum(sizes, lengths[rows] - FRAME_ID_AT)  # a string cut short by its message: what is there
    for size in np.unique(sizes[sizes > 0]).tolist():
        chosen = np.flatnonzero(sizes == size)
        strings = raw[at[chosen, None] + FRAME_ID_AT + np.arange(size)].view(f"S{size}").ravel()
        names, inverse = np.unique(strings, return_inverse=True)  # numpy's bytes drop trailing NULs, as rstrip does
        decoded = np.array([name.decode("utf-8", "replace") for name in names.tolist()], dtype=object)
        out[rows[chosen]] = decoded[inverse.ravel()]
    return out


def _maybe_json(value: str):
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value
