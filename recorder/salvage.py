"""Reading possibly damaged MCAP files: every intact record, including the messages of a partly
written last chunk, and an exact account of what could not be read. A chunk that fails its CRC or
does not decompress is skipped whole and counted: its messages from the message indexes written
after it, their time span from its header. `recorder recover` writes the result out as a valid
indexed MCAP; `recorder info` and the log reader use it to open any log."""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, McapRecord, Message, MessageIndex, Metadata, Schema, Statistics
from mcap.stream_reader import CRCValidationError, breakup_chunk
from mcap.writer import CompressionType, Writer

from cablesquad.atomic import staged_file
from cablesquad.errors import UserError
from recorder.batch import BATCH, MessageBatch

MAGIC = b"\x89MCAP0\r\n"
RECORD_HEAD = struct.Struct("<BQ")
CHUNK_HEAD = struct.Struct("<QQQI")
READERS: dict[int, type[Schema | Channel | Attachment | Metadata | Statistics]] = {
    Opcode.SCHEMA: Schema,
    Opcode.CHANNEL: Channel,
    Opcode.ATTACHMENT: Attachment,
    Opcode.METADATA: Metadata,
    Opcode.STATISTICS: Statistics,
}
OPCODES = set(Opcode.__members__.values())
UNREADABLE = (McapError, ValueError, struct.error, zstandard.ZstdError, RuntimeError)  # what damaged bytes raise when parsed


class NotMcap(UserError):
    """A file that is no MCAP log at all: empty, cut before its header, or another kind of file."""


@dataclass
class LostChunk:
    """A chunk skipped whole because its data failed its CRC or did not decompress."""

    offset: int  # of its record in the file
    start_ns: int  # log time of its first and last message, from its header
    end_ns: int
    reason: str
    messages: int | None = None  # from the message indexes written after it; None when those are gone too


@dataclass
class Salvage:
    """What a possibly damaged MCAP held, and what of it could not be read."""

    path: Path
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    complete: bool = False  # the footer was reached
    unreadable_bytes: int = 0  # bytes at the end that held no intact record
    partial_chunk_messages: int = 0  # messages rescued from a chunk cut short
    chunks: int = 0  # chunk records met, the lost ones included
    lost_chunks: list[LostChunk] = field(default_factory=list)
    damaged_records: int = 0  # records outside chunks that did not parse or failed their CRC, skipped
    recorded_messages: int | None = None  # the count in the summary's statistics, when it was reached
    section_crc_failed: bool = False  # the data section's CRC (in its end record) does not match its bytes
    summary_crc_failed: bool = False  # the footer's CRC of the summary section does not match: its records were not used

    def batches(self, channel_ids: set[int]) -> Iterator[MessageBatch]:
        """The messages read of those channels, in file order, BATCH at a time."""
        wanted = [(m.channel_id, m.log_time, m.data) for m in self.messages if m.channel_id in channel_ids]
        for first in range(0, len(wanted), BATCH):
            yield MessageBatch.joined(wanted[first : first + BATCH])

    def holds(self, topic: str) -> bool:
        """Whether any message of `topic` was read."""
        return self.count(topic) > 0

    def count(self, topic: str) -> int:
        ids = {c.id for c in self.channels.values() if c.topic == topic}
        return sum(1 for m in self.messages if m.channel_id in ids)

    @property
    def orphans(self) -> int:
        """Messages whose channel record was lost with a damaged chunk: they cannot be decoded."""
        return sum(1 for m in self.messages if m.channel_id not in self.channels)

    @property
    def lost_messages(self) -> int | None:
        """Messages of the lost chunks, from their message indexes; where one of those is gone too, the
        summary's count less those read (None without a summary)."""
        counts = [c.messages for c in self.lost_chunks]
        if None not in counts:
            return sum(c or 0 for c in counts)
        return None if self.recorded_messages is None else self.recorded_messages - len(self.messages)

    @property
    def intact(self) -> bool:
        damage = self.lost_chunks or self.damaged_records or self.orphans or self.section_crc_failed or self.summary_crc_failed
        return self.complete and not damage and not self.unreadable_bytes

    def damage(self) -> list[str]:
        """What could not be read, one sentence each, with exact counts; empty for an intact log."""
        notes = []
        if self.lost_chunks:
            notes.append(self._lost_chunks_note())
        if self.damaged_records:
            notes.append(f"{self.damaged_records} records outside chunks unreadable (skipped)")
        if self.section_crc_failed and not (self.lost_chunks or self.damaged_records):
            notes.append(
                "the data section fails its CRC though every chunk passes its own: a record outside the chunks "
                "(metadata, a message index) is damaged"
            )
        if self.summary_crc_failed:
            notes.append("the summary section (the index) fails its CRC and was not used; `recorder recover` rebuilds it")
        if self.orphans:
            notes.append(f"{self.orphans} messages whose channel record was lost cannot be decoded")
        if self.complete and self.unreadable_bytes:
            notes.append(f"{self.unreadable_bytes} bytes after the log's end are not part of it (ignored)")
        if not self.complete:
            rescued = self.partial_chunk_messages
            notes.append(
                f"not closed properly, or a record header damaged: the last {self.unreadable_bytes} bytes hold no intact record"
                + (f", {rescued} messages rescued from a chunk cut short" if rescued else "")
            )
        return notes

    def _lost_chunks_note(self) -> str:
        lost = self.lost_messages
        origin = min([c.start_ns for c in self.lost_chunks] + [m.log_time for m in self.messages])
        spans = ", ".join(f"{(c.start_ns - origin) / 1e9:.3f}-{(c.end_ns - origin) / 1e9:.3f} s" for c in self.lost_chunks)
        reasons = sorted({c.reason for c in self.lost_chunks})
        return (
            f"{len(self.lost_chunks)} of {self.chunks} chunks unreadable ({'; '.join(reasons)}): "
            f"{'an unknown number of' if lost is None else lost} messages lost, logged {spans} after the log's first message"
        )


def salvage(path: Path) -> Salvage:
    """Parse every intact record of the file at `path`; a file that is no MCAP is refused (NotMcap)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise UserError(f"cannot read {path}: {exc.strerror or exc}") from None
    _refuse_unless_mcap(path, data)
    found = Salvage(path)
    end = _records(memoryview(data)[len(MAGIC) :], found, top_level=True)
    found.unreadable_bytes = len(data) - len(MAGIC) - end
    return found


def _refuse_unless_mcap(path: Path, data: bytes) -> None:
    """An MCAP file starts with the magic bytes and a complete header record."""
    head = data[len(MAGIC) : len(MAGIC) + RECORD_HEAD.size]
    opcode, length = RECORD_HEAD.unpack(head) if len(head) == RECORD_HEAD.size else (0, 0)
    if not data:
        why = "the file is empty"
    elif not data.startswith(MAGIC):
        why = "it does not start with the MCAP magic bytes"
    elif opcode != Opcode.HEADER or len(data) < len(MAGIC) + RECORD_HEAD.size + length:
        why = f"no complete header record after the magic; {len(data)} bytes in all"
    else:
        return
    raise NotMcap(f"{path} is not an MCAP log ({why})")


def _records(data: memoryview, found: Salvage, top_level: bool) -> int:
    """Parse records until the data ends or stops making sense; returns the bytes consumed."""
    pos = 0
    lost: LostChunk | None = None  # the chunk just skipped, whose message indexes count its messages
    summary: list[McapRecord | None] | None = None  # records after the data section, kept once the footer's CRC passes
    summary_start = 0
    while pos + RECORD_HEAD.size <= len(data):
        opcode, length = RECORD_HEAD.unpack_from(data, pos)
        body_start = pos + RECORD_HEAD.size
        body = data[body_start : body_start + length]
        if opcode == Opcode.CHUNK and top_level:
            found.chunks += 1
            if len(body) < length:
                _partial_chunk(body, found)
                return pos
            lost = _chunk(body, found, len(MAGIC) + pos)
        elif len(body) < length:
            return pos
        elif opcode == Opcode.MESSAGE_INDEX and lost is not None:
            _count_lost(body, lost)
        elif opcode == Opcode.DATA_END and top_level:
            found.section_crc_failed = _fails_crc(body, 0, data[:pos], MAGIC)
            summary, summary_start = [], body_start + length
        elif opcode == Opcode.FOOTER and top_level:
            found.complete = True
            if summary is not None:
                found.summary_crc_failed = _fails_crc(body, 16, data[summary_start : body_start + 16])
                for record in [] if found.summary_crc_failed else summary:
                    _keep(record, found)
            end = body_start + length
            return end + len(MAGIC) if bytes(data[end : end + len(MAGIC)]) == MAGIC else end
        elif opcode == Opcode.MESSAGE or opcode in READERS:
            if summary is None:
                _keep(_parsed(opcode, body), found)
            else:
                summary.append(_parsed(opcode, body))
        elif opcode not in OPCODES:
            return pos
        if opcode not in (Opcode.CHUNK, Opcode.MESSAGE_INDEX):
            lost = None
        pos = body_start + length
    return pos


def _fails_crc(body: memoryview, at: int, covered: memoryview, prefix: bytes = b"") -> bool:
    """Whether the bytes a CRC covers (`prefix` then `covered`) fail the one at `at` in `body`; a CRC of 0 is none written."""
    (expected,) = struct.unpack_from("<I", body, at) if len(body) >= at + 4 else (0,)
    return bool(expected) and expected != zlib.crc32(covered, zlib.crc32(prefix))


def _parsed(opcode: int, body: memoryview) -> McapRecord | None:
    """One record outside a chunk, None when it does not parse or an attachment fails its CRC."""
    stream = ReadDataStream(BytesIO(body))
    try:
        record = Message.read(stream, len(body)) if opcode == Opcode.MESSAGE else READERS[opcode].read(stream)
    except UNREADABLE:
        return None
    if opcode == Opcode.ATTACHMENT:
        (crc,) = struct.unpack_from("<I", body, len(body) - 4)
        if crc and crc != zlib.crc32(body[:-4]):
            return None
    return record


def _keep(record: McapRecord | None, found: Salvage) -> None:
    if record is None:
        found.damaged_records += 1
    elif isinstance(record, Message):
        found.messages.append(record)
    elif isinstance(record, Schema):
        found.schemas.setdefault(record.id, record)  # the first seen: a chunk's copy is checked by its CRC
    elif isinstance(record, Channel):
        found.channels.setdefault(record.id, record)
    elif isinstance(record, Attachment):
        found.attachments.append(record)
    elif isinstance(record, Metadata):
        found.metadata.append(record)
    elif isinstance(record, Statistics):
        found.recorded_messages = record.message_count


def _chunk(body: memoryview, found: Salvage, offset: int) -> LostChunk | None:
    """The records of one complete chunk, checked against its CRC; a chunk that fails is skipped and returned."""
    try:
        records = breakup_chunk(Chunk.read(ReadDataStream(BytesIO(body))), validate_crc=True)
    except CRCValidationError:
        reason = "CRC mismatch"
    except UNREADABLE as exc:
        reason = f"unreadable: {exc}"
    else:
        for record in records:
            _keep(record, found)
        return None
    start, end = CHUNK_HEAD.unpack_from(body)[:2] if len(body) >= CHUNK_HEAD.size else (0, 0)
    found.lost_chunks.append(LostChunk(offset, start, end, reason))
    return found.lost_chunks[-1]


def _count_lost(body: memoryview, lost: LostChunk) -> None:
    """Add the entries of one message index written after a lost chunk to its message count."""
    try:
        index = MessageIndex.read(ReadDataStream(BytesIO(body)))
    except UNREADABLE:
        return
    lost.messages = (lost.messages or 0) + len(index.records)


def _partial_chunk(body: memoryview, found: Salvage) -> None:
    """The records of a chunk cut short, as far as its compressed bytes go (no CRC can be checked)."""
    if len(body) < CHUNK_HEAD.size + 4:
        return
    offset = CHUNK_HEAD.size
    (name_length,) = struct.unpack_from("<I", body, offset)
    offset += 4
    compression = bytes(body[offset : offset + name_length]).decode(errors="replace")
    payload = bytes(body[offset + name_length + 8 :])
    try:
        if compression == "zstd":
            inner = zstandard.ZstdDecompressor().decompressobj().decompress(payload)
        elif compression == "lz4":
            inner = lz4.frame.LZ4FrameDecompressor().decompress(payload)
        elif compression == "":
            inner = payload
        else:
            return
    except (zstandard.ZstdError, RuntimeError):
        return
    before = len(found.messages)
    _records(memoryview(inner), found, top_level=False)
    found.partial_chunk_messages += len(found.messages) - before


def write_salvage(found: Salvage, out: Path) -> int:
    """A valid, indexed MCAP holding everything salvaged, in log-time order, staged beside `out` and
    renamed into place (a failure leaves nothing at `out`); returns the messages written."""
    written = 0
    with staged_file(out) as staging, open(staging, "xb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD, enable_data_crcs=True)  # so readers can tell it intact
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
                written += 1
        writer.finish()
    return written
