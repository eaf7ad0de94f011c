"""Wire format of the frames the robot sends (docs/wire-format.md), version 1.

    offset  size  field
    0       2     magic b"CQ"
    2       1     version (1)
    3       1     source id (SOURCES)
    4       4     sequence number, uint32, per source, wraps
    8       8     source timestamp, int64 nanoseconds on the source's own clock
    16      2     payload length, uint16
    18      n     payload (layout by source kind)
    18+n    4     CRC-32 (zlib/IEEE) of bytes 0 .. 18+n

All integers little-endian. One decoder serves the recorder and the tests; it never raises on
bad bytes, it returns a `Rejection` that says why.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from enum import Enum

MAGIC = b"CQ"
VERSION = 1
HEADER = struct.Struct("<2sBBIqH")
CRC = struct.Struct("<I")
MAX_PAYLOAD = 64
MAX_FRAME = HEADER.size + MAX_PAYLOAD + CRC.size


class Kind(Enum):
    """What a source measures, and its payload layout."""

    ANCHOR = struct.Struct("<qq")  # wheel encoder ticks (u), winch encoder ticks (l)
    INCLINOMETER = struct.Struct("<i")  # inclination in micro-degrees
    TRACKER = struct.Struct("<ddd")  # reference pose x, y (m), phi (rad)


@dataclass(frozen=True)
class Source:
    id: int
    name: str
    kind: Kind
    index: int  # anchor number 1..4, or 0 for alpha / 1 for beta, or 0 for the tracker


SOURCES = {
    s.id: s
    for s in (
        *(Source(i, f"anchor{i}", Kind.ANCHOR, i) for i in range(1, 5)),
        Source(5, "inclinometer_alpha", Kind.INCLINOMETER, 0),
        Source(6, "inclinometer_beta", Kind.INCLINOMETER, 1),
        Source(7, "tracker", Kind.TRACKER, 0),
    )
}
SOURCE_BY_NAME = {s.name: s for s in SOURCES.values()}


@dataclass(frozen=True)
class Frame:
    source: Source
    sequence: int
    source_time_ns: int
    values: tuple


class Reason(Enum):
    TRUNCATED = "truncated"
    OVERSIZED = "oversized"
    BAD_MAGIC = "bad_magic"
    UNKNOWN_VERSION = "unknown_version"
    UNKNOWN_SOURCE = "unknown_source"
    BAD_LENGTH = "bad_length"
    BAD_CRC = "bad_crc"


@dataclass(frozen=True)
class Rejection:
    reason: Reason
    detail: str


def encode(source_id: int, sequence: int, source_time_ns: int, values: tuple) -> bytes:
    """One frame's bytes."""
    payload = SOURCES[source_id].kind.value.pack(*values)
    head = HEADER.pack(MAGIC, VERSION, source_id, sequence & 0xFFFFFFFF, source_time_ns, len(payload))
    body = head + payload
    return body + CRC.pack(zlib.crc32(body))


def decode(data: bytes) -> Frame | Rejection:
    """Decode exactly one frame (a datagram); anything else is a Rejection with its reason."""
    if len(data) > MAX_FRAME:
        return Rejection(Reason.OVERSIZED, f"{len(data)} bytes, at most {MAX_FRAME}")
    if len(data) < HEADER.size + CRC.size:
        return Rejection(Reason.TRUNCATED, f"{len(data)} bytes, shorter than header and CRC")
    magic, version, source_id, sequence, stamp, length = HEADER.unpack_from(data)
    if magic != MAGIC:
        return Rejection(Reason.BAD_MAGIC, f"magic {magic!r}")
    if version != VERSION:
        return Rejection(Reason.UNKNOWN_VERSION, f"version {version}, this decoder reads {VERSION}")
    if length > MAX_PAYLOAD:
        return Rejection(Reason.OVERSIZED, f"payload length {length}, at most {MAX_PAYLOAD}")
    end = HEADER.size + length
    if len(data) < end + CRC.size:
        return Rejection(Reason.TRUNCATED, f"{len(data)} bytes, header says {end + CRC.size}")
    if len(data) > end + CRC.size:
        return Rejection(Reason.BAD_LENGTH, f"{len(data)} bytes, header says {end + CRC.size}")
    (crc,) = CRC.unpack_from(data, end)
    if crc != zlib.crc32(memoryview(data)[:end]):
        return Rejection(Reason.BAD_CRC, "CRC mismatch")
    source = SOURCES.get(source_id)
    if source is None:
        return Rejection(Reason.UNKNOWN_SOURCE, f"source id {source_id}")
    layout = source.kind.value
    if length != layout.size:
        return Rejection(Reason.BAD_LENGTH, f"{source.name} payload is {layout.size} bytes, got {length}")
    return Frame(source, sequence, stamp, layout.unpack_from(data, HEADER.size))


class StreamDecoder:
    """Frames from a byte stream (TCP): feed chunks, get whole frames and rejections back.

    A frame boundary is found by the magic and the header's length; after a bad frame the
    decoder resynchronises on the next magic, so one corrupt byte costs one frame.
    """

    def __init__(self) -> None:
        self.buffer = bytearray()

    def feed(self, chunk: bytes) -> list[tuple[bytes, Frame | Rejection]]:
        """Append bytes; return (raw bytes, decoded frame or rejection) for each complete frame."""
        self.buffer += chunk
        out = []
        while True:
            start = self.buffer.find(MAGIC)
            if start < 0:
                keep = 1 if self.buffer.endswith(MAGIC[:1]) else 0
                if len(self.buffer) > keep:
                    out.append((bytes(self.buffer[: len(self.buffer) - keep]),
                                Rejection(Reason.BAD_MAGIC, "bytes between frames")))
                    del self.buffer[: len(self.buffer) - keep]
                return out
            if start:
                out.append((bytes(self.buffer[:start]), Rejection(Reason.BAD_MAGIC, "bytes between frames")))
                del self.buffer[:start]
            if len(self.buffer) < HEADER.size:
                return out
            length = HEADER.unpack_from(self.buffer)[5]
            size = HEADER.size + min(length, MAX_PAYLOAD + 1) + CRC.size
            if length > MAX_PAYLOAD:
                out.append((bytes(self.buffer[:2]), Rejection(Reason.OVERSIZED, f"payload length {length}")))
                del self.buffer[:2]
                continue
            if len(self.buffer) < size:
                return out
            raw = bytes(self.buffer[:size])
            decoded = decode(raw)
            if isinstance(decoded, Rejection):
                out.append((raw[:2], decoded))
                del self.buffer[:2]
            else:
                out.append((raw, decoded))
                del self.buffer[:size]

    def pending(self) -> int:
        """Bytes held for an incomplete frame."""
        return len(self.buffer)
