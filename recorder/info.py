"""`recorder info`: what a log holds, and what of it could not be read, from salvaging it (every
chunk is checked against its CRC, so a flipped byte is found whether or not the file was closed)."""

from __future__ import annotations

import json
import struct
from dataclasses import asdict
from pathlib import Path

from mcap.records import Channel

from cablesquad.errors import UserError
from recorder.log_format import METADATA_END, METADATA_RUN
from recorder.salvage import Salvage, salvage

HEADED = {
    "sensor_msgs/msg/JointState",
    "geometry_msgs/msg/PoseStamped",
    "diagnostic_msgs/msg/DiagnosticArray",
}  # std_msgs/Header first


def describe(path: Path) -> dict:
    """Topics with counts and rates, duration, run metadata, end-of-run counters, and damage with exact counts."""
    found = salvage(path)
    times = [m.log_time for m in found.messages]
    meta = {m.name: {k: _maybe_json(v) for k, v in m.metadata.items()} for m in found.metadata}
    return {
        "path": str(path),
        "complete": found.complete,
        "intact": found.intact,
        "state": state(found),
        "damage": found.damage(),
        "unreadable_bytes": found.unreadable_bytes,
        "chunks": found.chunks,
        "lost_chunks": [asdict(c) for c in found.lost_chunks],
        "messages": len(found.messages),
        "messages_lost": found.lost_messages,
        "duration_s": round((max(times) - min(times)) / 1e9, 3) if times else 0.0,
        "topics": _topics(found),
        "run": meta.get(METADATA_RUN, {}),
        "end": meta.get(METADATA_END, {}),
        "attachments": [a.name for a in found.attachments],
    }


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


def _topics(found: Salvage) -> dict[str, dict]:
    """Per topic: messages read, the message type, and its rate: the sum of its sources' rates (a source is the
    `header.frame_id` of a message with a ROS header, else the topic as a whole), each over that source's own span."""
    headed = {channel.id for channel in found.channels.values() if _has_header(found, channel)}
    stamps: dict[int, dict[str, list[int]]] = {channel_id: {} for channel_id in found.channels}
    for message in found.messages:
        source = _frame_id(message.data) if message.channel_id in headed else ""
        stamps.setdefault(message.channel_id, {}).setdefault(source, []).append(message.log_time)
    topics = {}
    for channel in found.channels.values():
        counts = {name: len(times) for name, times in stamps[channel.id].items()}
        rates = {name: rate_hz(times) for name, times in stamps[channel.id].items()}
        known = [rate for rate in rates.values() if rate is not None]
        topics[channel.topic] = {
            "messages": sum(counts.values()),
            "rate_hz": round(sum(known), 2) if known else None,
            "sources": {name: {"messages": counts[name], "rate_hz": rates[name]} for name in sorted(counts) if name},
            "type": _schema_name(found, channel),
        }
    return topics


def rate_hz(times_ns: list[int]) -> float | None:
    """Messages a second of one source: intervals over the span from its first to its last message, so a log and a
    truncated copy of it give the same rate; None for fewer than two messages or no span."""
    span_s = (max(times_ns) - min(times_ns)) / 1e9 if len(times_ns) > 1 else 0.0
    return round((len(times_ns) - 1) / span_s, 2) if span_s else None


def _schema_name(found: Salvage, channel: Channel) -> str:
    return found.schemas[channel.schema_id].name if channel.schema_id in found.schemas else ""


def _has_header(found: Salvage, channel: Channel) -> bool:
    """Whether the channel's messages are CDR with a ROS `std_msgs/Header` first, whose frame_id names the source."""
    return channel.message_encoding == "cdr" and _schema_name(found, channel) in HEADED


def _frame_id(data: bytes) -> str:
    """`header.frame_id` of a CDR message that starts with a std_msgs/Header (stamp, then the string), else ""."""
    order = "<" if data[1:2] == b"\x01" else ">"
    try:
        (length,) = struct.unpack_from(order + "I", data, 12)
        return data[16 : 16 + length].rstrip(b"\0").decode("utf-8", "replace")
    except struct.error:
        return ""


def _maybe_json(value: str):
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value
