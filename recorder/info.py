"""`recorder info`: what a log holds, and what of it could not be read, from salvaging it (every
chunk is checked against its CRC, so a flipped byte is found whether or not the file was closed)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from recorder.log_format import METADATA_END, METADATA_RUN
from recorder.salvage import Salvage, salvage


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


def state(found: Salvage) -> str:
    """The log's state in words: `complete`, or `damaged: ` and what could not be read."""
    return "complete" if found.intact else "damaged: " + "; ".join(found.damage())


def _topics(found: Salvage) -> dict[str, dict]:
    """Per topic: messages read, their rate over the topic's own span, and the message type."""
    times: dict[int, list[int]] = {channel_id: [] for channel_id in found.channels}
    for message in found.messages:
        times.setdefault(message.channel_id, []).append(message.log_time)
    topics = {}
    for channel in found.channels.values():
        stamps = times[channel.id]
        span = (max(stamps) - min(stamps)) / 1e9 if len(stamps) > 1 else 0.0
        topics[channel.topic] = {
            "messages": len(stamps),
            "rate_hz": round(len(stamps) / span, 2) if span else None,
            "type": found.schemas[channel.schema_id].name if channel.schema_id in found.schemas else "",
        }
    return topics


def _maybe_json(value: str):
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value
