"""Reading damaged MCAP files: every intact record, including the messages of a partly
written last chunk, and what could not be read. `recorder recover` writes the result out as a
valid indexed MCAP; the log reader uses it to open damaged logs."""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

MAGIC = b"\x89MCAP0\r\n"
RECORD_HEAD = struct.Struct("<BQ")
CHUNK_HEAD = struct.Struct("<QQQI")
READERS: dict[int, type[Schema | Channel | Attachment | Metadata]] = {
    Opcode.SCHEMA: Schema,
    Opcode.CHANNEL: Channel,
    Opcode.ATTACHMENT: Attachment,
    Opcode.METADATA: Metadata,
}


@dataclass
class Salvage:
    """What a possibly damaged MCAP held."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    complete: bool = False  # the footer was reached
    unreadable_bytes: int = 0  # bytes at the end that held no intact record
    partial_chunk_messages: int = 0  # messages rescued from a chunk cut short

    def count(self, topic: str) -> int:
        ids = {c.id for c in self.channels.values() if c.topic == topic}
        return sum(1 for m in self.messages if m.channel_id in ids)


def salvage(path: Path) -> Salvage:
    """Parse every intact record of the file at `path`."""
    data = Path(path).read_bytes()
    found = Salvage()
    if not data.startswith(MAGIC):
        found.unreadable_bytes = len(data)
        return found
    end = _records(memoryview(data)[len(MAGIC) :], found, top_level=True)
    found.unreadable_bytes = len(data) - len(MAGIC) - end
    return found


def _records(data: memoryview, found: Salvage, top_level: bool) -> int:
    """Parse records until the data ends or stops making sense; returns the bytes consumed."""
    pos = 0
    while pos + RECORD_HEAD.size <= len(data):
        opcode, length = RECORD_HEAD.unpack_from(data, pos)
        body_start = pos + RECORD_HEAD.size
        body = data[body_start : body_start + length]
        if opcode == Opcode.CHUNK and top_level:
            if not _chunk(body, found, cut_short=len(body) < length):
                return pos
            if len(body) < length:
                return pos
        elif len(body) < length:
            return pos
        elif opcode == Opcode.MESSAGE:
            found.messages.append(Message.read(ReadDataStream(BytesIO(body)), length))
        elif opcode in READERS:
            record = READERS[opcode].read(ReadDataStream(BytesIO(body)))
            _keep(record, found)
        elif opcode == Opcode.FOOTER:
            found.complete = True
            return body_start + length
        elif opcode not in Opcode.__members__.values():
            return pos
        pos = body_start + length
    return pos


def _keep(record, found: Salvage) -> None:
    if isinstance(record, Schema):
        found.schemas[record.id] = record
    elif isinstance(record, Channel):
        found.channels[record.id] = record
    elif isinstance(record, Attachment):
        found.attachments.append(record)
    elif isinstance(record, Metadata):
        found.metadata.append(record)


def _chunk(body: memoryview, found: Salvage, cut_short: bool) -> bool:
    """The records of one chunk, as far as its (possibly truncated) bytes go."""
    if len(body) < CHUNK_HEAD.size + 4:
        return False
    offset = CHUNK_HEAD.size
    (name_length,) = struct.unpack_from("<I", body, offset)
    offset += 4
    compression = bytes(body[offset : offset + name_length]).decode(errors="replace")
    offset += name_length + 8
    payload = bytes(body[offset:])
    try:
        if compression == "zstd":
            inner = zstandard.ZstdDecompressor().decompressobj().decompress(payload)
        elif compression == "lz4":
            inner = lz4.frame.LZ4FrameDecompressor().decompress(payload)
        elif compression == "":
            inner = payload
        else:
            return False
    except (zstandard.ZstdError, RuntimeError):
        return False
    before = len(found.messages)
    _records(memoryview(inner), found, top_level=False)
    if cut_short:
        found.partial_chunk_messages += len(found.messages) - before
    return True


def write_salvage(found: Salvage, out: Path) -> None:
    """A valid, indexed MCAP holding everything salvaged, in log-time order."""
    with open(out, "xb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="cablesquad recorder recover")
        schema_ids = {old: writer.register_schema(s.name, s.encoding, s.data) for old, s in found.schemas.items()}
        channel_ids = {
            old: writer.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), c.metadata)
            for old, c in found.channels.items()
        }
        for attachment in found.attachments:
            writer.add_attachment(
                attachment.create_time, attachment.log_time, attachment.name, attachment.media_type, attachment.data
            )
        for metadata in found.metadata:
            writer.add_metadata(metadata.name, metadata.metadata)
        for message in sorted(found.messages, key=lambda m: m.log_time):
            if message.channel_id in channel_ids:
                writer.add_message(
                    channel_ids[message.channel_id], message.log_time, message.data, message.publish_time, message.sequence
                )
        writer.finish()
