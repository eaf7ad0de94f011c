"""`recorder info`: what a log holds, from its summary or, for a damaged one, from salvage."""

from __future__ import annotations

import json
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader

from recorder.log_format import METADATA_END, METADATA_RUN
from recorder.salvage import salvage


def describe(path: Path) -> dict:
    """Topics with counts and rates, duration, run metadata, end-of-run counters, damage.
    A complete log is described from its summary section; a damaged one by salvaging it."""
    summary = _summary(path)
    return summary if summary is not None else _describe_salvage(path)


def _summary(path: Path) -> dict | None:
    try:
        with open(path, "rb") as stream:
            reader = make_reader(stream)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                return None
            meta = {m.name: {k: _maybe_json(v) for k, v in m.metadata.items()} for m in reader.iter_metadata()}
            attachments = [a.name for a in reader.iter_attachments()]
    except McapError:
        return None
    stats = summary.statistics
    span = (stats.message_end_time - stats.message_start_time) / 1e9
    topics = {}
    for channel in summary.channels.values():
        count = stats.channel_message_counts.get(channel.id, 0)
        schema = summary.schemas.get(channel.schema_id)
        topics[channel.topic] = {
            "messages": count,
            "rate_hz": round(count / span, 2) if span else None,
            "type": schema.name if schema else "",
        }
    return {
        "path": str(path),
        "complete": True,
        "unreadable_bytes": 0,
        "duration_s": round(span, 3),
        "topics": topics,
        "run": meta.get(METADATA_RUN, {}),
        "end": meta.get(METADATA_END, {}),
        "attachments": attachments,
    }


def _describe_salvage(path: Path) -> dict:
    found = salvage(path)
    topics = {}
    for channel in found.channels.values():
        times = [m.log_time for m in found.messages if m.channel_id == channel.id]
        span = (max(times) - min(times)) / 1e9 if len(times) > 1 else 0.0
        topics[channel.topic] = {
            "messages": len(times),
            "rate_hz": round(len(times) / span, 2) if span else None,
            "type": found.schemas[channel.schema_id].name if channel.schema_id in found.schemas else "",
        }
    times = [m.log_time for m in found.messages]
    meta = {m.name: {k: _maybe_json(v) for k, v in m.metadata.items()} for m in found.metadata}
    return {
        "path": str(path),
        "complete": found.complete,
        "unreadable_bytes": found.unreadable_bytes,
        "duration_s": round((max(times) - min(times)) / 1e9, 3) if times else 0.0,
        "topics": topics,
        "run": meta.get(METADATA_RUN, {}),
        "end": meta.get(METADATA_END, {}),
        "attachments": [a.name for a in found.attachments],
    }


def _maybe_json(value: str):
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value
