"""Wire format of the frames the robot sends (docs/wire-format.md), versions 1 and 2.

    offset  size  field
    0       2     magic b"CQ"
    2       1     version: 1, or 2 for an authenticated frame
    3       1     source id (SOURCES)
    4       4     sequence number, uint32, per source, wraps
    8       8     source timestamp, int64 nanoseconds on the source's own clock
    16      2     payload length, uint16
    18      n     payload (layout by source kind)
    18+n    4     CRC-32 (zlib/IEEE) of bytes 0 .. 18+n
    22+n    16    version 2 only: HMAC-SHA256 of bytes 0 .. 22+n with the shared key, first 16 bytes

All integers little-endian. One decoder serves the recorder and the tests; it never raises on
bad bytes, it returns a `Rejection` that says why. With a key, a decoder accepts only version 2
frames whose MAC matches (field networks are shared radio links); without one, only version 1.
"""

from __future__ import annotations

import hashlib
import hmac
import struct
import zlib
from dataclasses import dataclass
from enum import Enum

MAGIC = b"CQ"
VERSION = 1
AUTHENTICATED = 2
HEADER = struct.Struct("<2sBBIqH")
CRC = struct.Struct("<I")
MAC_SIZE = 16
MIN_KEY_BYTES = 16
MAX_PAYLOAD = 64
MAX_FRAME = HEADER.size + MAX_PAYLOAD + CRC.size + MAC_SIZE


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
LAYOUTS = {s.id: s.kind.value for s in SOURCES.values()}  # each source's payload layout, looked up once (Enum.value is slow)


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
    MISSING_MAC = "missing_mac"
    BAD_MAC = "bad_mac"
    UNEXPECTED_MAC = "unexpected_mac"


@dataclass(frozen=True)
class Rejection:
    reason: Reason
    detail: str


def encode(source_id: int, sequence: int, source_time_ns: int, values: tuple, key: bytes | None = None) -> bytes:
    """One frame's bytes; with a shared `key`, an authenticated (version 2) frame."""
    payload = SOURCES[source_id].kind.value.pack(*values)
    version = VERSION if key is None else AUTHENTICATED
    head = HEADER.pack(MAGIC, version, source_id, sequence & 0xFFFFFFFF, source_time_ns, len(payload))
    frame = sealed(head + payload)
    return frame if key is None else frame + mac(key, frame)


def sealed(body: bytes) -> bytes:
    """Header and payload with their CRC appended."""
    return body + CRC.pack(zlib.crc32(body))


def mac(key: bytes, signed: bytes) -> bytes:
    """The MAC of a frame's bytes up to and including its CRC."""
    return hmac.new(key, signed, hashlib.sha256).digest()[:MAC_SIZE]


def check_key(key: bytes) -> bytes:
    """A shared key must be long enough to resist guessing; returns it unchanged."""
    if len(key) < MIN_KEY_BYTES:
        raise ValueError(f"the shared key has {len(key)} bytes, at least {MIN_KEY_BYTES} are needed")
    return key


def frame_size(version: int, length: int) -> int:
    """Bytes of a frame of this version and payload length."""
    return HEADER.size + length + CRC.size + (MAC_SIZE if version == AUTHENTICATED else 0)


def decode(data: bytes, key: bytes | None = None) -> Frame | Rejection:
    """Decode exactly one frame (a datagram); anything else is a Rejection with its reason.
    With `key`, only authenticated frames with a matching MAC are accepted."""
    received = len(data)
    if received > MAX_FRAME:
        return Rejection(Reason.OVERSIZED, f"{received} bytes, at most {MAX_FRAME}")
    if received < HEADER.size + CRC.size:
        return Rejection(Reason.TRUNCATED, f"{received} bytes, shorter than header and CRC")
    magic, version, source_id, sequence, stamp, length = HEADER.unpack_from(data)
    if magic != MAGIC:
        return Rejection(Reason.BAD_MAGIC, f"magic {magic!r}")
    if version not in (VERSION, AUTHENTICATED):
        return Rejection(Reason.UNKNOWN_VERSION, f"version {version}, this decoder reads {VERSION} and {AUTHENTICATED}")
    if length > MAX_PAYLOAD:
        return Rejection(Reason.OVERSIZED, f"payload length {length}, at most {MAX_PAYLOAD}")
    end, size = HEADER.size + length, frame_size(version, length)
    if received < size:
        return Rejection(Reason.TRUNCATED, f"{received} bytes, header says {size}")
    if received > size:
        return Rejection(Reason.BAD_LENGTH, f"{received} bytes, header says {size}")
    (crc,) = CRC.unpack_from(data, end)
    if crc != zlib.crc32(data[:end]):
        return Rejection(Reason.BAD_CRC, "CRC mismatch")
    if key is not None and version != AUTHENTICATED:
        return Rejection(Reason.MISSING_MAC, "frame without a MAC; this recorder requires authenticated frames")
    if key is None and version == AUTHENTICATED:
        return Rejection(Reason.UNEXPECTED_MAC, "authenticated frame, but this recorder has no key to check it")
    if key is not None and not hmac.compare_digest(data[end + CRC.size :], mac(key, data[: end + CRC.size])):
        return Rejection(Reason.BAD_MAC, "MAC mismatch (wrong key or forged frame)")
    source = SOURCES.get(source_id)
    if source is None:
        return Rejection(Reason.UNKNOWN_SOURCE, f"source id {source_id}")
    layout = LAYOUTS[source_id]
    if length != layout.size:
        return Rejection(Reason.BAD_LENGTH, f"{source.name} payload is {layout.size} bytes, got {length}")
    return Frame(source, sequence, stamp, layout.unpack_from(data, HEADER.size))


class StreamDecoder:
    """Frames from a byte stream (TCP): feed chunks, get whole frames and rejections back.

    A frame boundary is found by the magic and the header's length; after a bad frame the
    decoder resynchronises on the next magic, so one corrupt byte costs one frame.
    """

    def __init__(self, key: bytes | None = None) -> None:
        self.buffer = bytearray()
        self.key = key

    def feed(self, chunk: bytes) -> list[tuple[bytes, Frame | Rejection]]:
        """Append bytes; return (raw bytes, decoded frame or rejection) for each complete frame."""
        self.buffer += chunk
        out: list[tuple[bytes, Frame | Rejection]] = []
        while True:
            start = self.buffer.find(MAGIC)
            if start < 0:
                keep = 1 if self.buffer.endswith(MAGIC[:1]) else 0
                if len(self.buffer) > keep:
                    out.append(
                        (bytes(self.buffer[: len(self.buffer) - keep]), Rejection(Reason.BAD_MAGIC, "bytes between frames"))
                    )
                    del self.buffer[: len(self.buffer) - keep]
                return out
            if start:
                out.append((bytes(self.buffer[:start]), Rejection(Reason.BAD_MAGIC, "bytes between frames")))
                del self.buffer[:start]
            if len(self.buffer) < HEADER.size:
                return out
            version, length = self.buffer[2], HEADER.unpack_from(self.buffer)[5]
            size = frame_size(version, min(length, MAX_PAYLOAD + 1))
            if length > MAX_PAYLOAD:
                out.append((bytes(self.buffer[:2]), Rejection(Reason.OVERSIZED, f"payload length {length}")))
                del self.buffer[:2]
                continue
            if len(self.buffer) < size:
                return out
            raw = bytes(self.buffer[:size])
            decoded = decode(raw, self.key)
            if isinstance(decoded, Rejection):
                out.append((raw[:2], decoded))
                del self.buffer[:2]
            else:
                out.append((raw, decoded))
                del self.buffer[:size]

    def pending(self) -> int:
        """Bytes held for an incomplete frame."""
        return len(self.buffer)
