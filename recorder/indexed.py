"""Reading an intact log through its summary and index, chunk by chunk.

A log is read this way only when it proves intact at little cost: it ends in a footer whose
summary passes the footer's CRC, and the data section passes the CRC in its end record, so every
byte is as the recorder wrote it and salvage (recorder/salvage.py) would find nothing wrong. Any
other file (damaged, not closed, written without CRCs or message indexes) is salvaged as before.
Only the chunks' records of the channels asked for are touched, found through the message indexes.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import lz4.frame
import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, ChunkIndex, Metadata, Schema, Statistics

from recorder.batch import BATCH, MessageBatch
from recorder.salvage import CHUNK_HEAD, MAGIC, RECORD_HEAD, UNREADABLE

FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, summary CRC
DATA_END = struct.Struct("<BQI")  # opcode, length, data section CRC
MESSAGE_HEAD = 1 + 8 + 2 + 4 + 8 + 8  # opcode, length, channel id, sequence, log time, publish time
LOG_TIME_AT = 1 + 8 + 2 + 4  # a message record's log time, after its opcode, length, channel id and sequence
INDEX_HEAD = struct.Struct("<BQHI")  # a message index record: opcode, length, channel id, entries length
CRC_BLOCK = 1 << 20


@dataclass(frozen=True)
class IndexedLog:
    """An intact log's summary (what salvage finds in a log it finds intact), and the file to read its chunks from."""

    path: Path
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    metadata: list[Metadata]
    attachments: list[Attachment]
    chunk_indexes: list[ChunkIndex]
    statistics: Statistics | None

    def damage(self) -> list[str]:
        return []

    def holds(self, topic: str) -> bool:
        """Whether any message of `topic` is in the log (its chunks' message indexes name its channel)."""
        ids = {c.id for c in self.channels.values() if c.topic == topic}
        return any(ids & index.message_index_offsets.keys() for index in self.chunk_indexes)

    def batches(self, channel_ids: set[int]) -> Iterator[MessageBatch]:
        """The messages of those channels in file order, as salvage gives them, the chunks' taken together
        until they make up BATCH messages."""
        pending: list[MessageBatch] = []
        with open(self.path, "rb") as stream:
            for index in self.chunk_indexes:
                if channel_ids & index.message_index_offsets.keys():
                    pending.append(_chunk_messages(stream, index, channel_ids))
                if sum(map(len, pending)) >= BATCH:
                    yield MessageBatch.merged(pending)
                    pending = []
        if pending:
            yield MessageBatch.merged(pending)


def open_indexed(path: Path) -> IndexedLog | None:
    """The log at `path` read through its index, or None when it does not prove intact."""
    try:
        with open(path, "rb") as stream:
            if not _crcs_pass(stream, path.stat().st_size):
                return None
            stream.seek(0)
            reader = SeekingReader(stream)
            summary = reader.get_summary()
            if summary is None or not all(c.message_index_offsets for c in summary.chunk_indexes):
                return None
            return IndexedLog(
                path,
                dict(summary.schemas),
                dict(summary.channels),
                list(reader.iter_metadata()),
                list(reader.iter_attachments()),
                sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset),
                summary.statistics,
            )
    except (OSError, *UNREADABLE):
        return None


def _crcs_pass(stream: BinaryIO, size: int) -> bool:
    """Whether the file ends in a footer and magic, and its summary and data section pass their (non-zero) CRCs."""
    footer_at = size - len(MAGIC) - FOOTER.size
    if footer_at < len(MAGIC) + DATA_END.size:
        return False
    stream.seek(footer_at)
    tail = stream.read()
    opcode, length, summary_start, _, summary_crc = FOOTER.unpack_from(tail)
    if tail[FOOTER.size :] != MAGIC or opcode != Opcode.FOOTER or length != FOOTER.size - RECORD_HEAD.size:
        return False
    data_end_at = summary_start - DATA_END.size
    if not summary_crc or not len(MAGIC) <= data_end_at < footer_at:
        return False
    stream.seek(data_end_at)
    opcode, length, data_crc = DATA_END.unpack(stream.read(DATA_END.size))
    if opcode != Opcode.DATA_END or length != 4 or not data_crc:
        return False
    summary = stream.read(footer_at + FOOTER.size - 4 - summary_start)  # up to the summary CRC itself
    return zlib.crc32(summary) == summary_crc and _crc_of(stream, data_end_at) == data_crc


def _crc_of(stream: BinaryIO, length: int) -> int:
    """CRC32 of the first `length` bytes of the file, read a block at a time."""
    stream.seek(0)
    crc = 0
    while length > 0:
        block = stream.read(min(CRC_BLOCK, length))
        if not block:
            break
        crc = zlib.crc32(block, crc)
        length -= len(block)
    return crc


def _chunk_messages(stream: BinaryIO, index: ChunkIndex, channel_ids: set[int]) -> MessageBatch:
    """The messages of those channels in one chunk, found through its message indexes, in file order."""
    records = _decompressed(stream, index)
    offsets, channels = _indexed_offsets(stream, index, channel_ids)
    order = np.argsort(offsets, kind="stable")
    offsets, channels = offsets[order], channels[order]
    raw = np.frombuffer(records, dtype=np.uint8)
    lengths = _fields(raw, offsets, 1)
    log_times = _fields(raw, offsets, LOG_TIME_AT)
    return MessageBatch(records, channels, offsets + MESSAGE_HEAD, lengths - (MESSAGE_HEAD - RECORD_HEAD.size), log_times)


def _fields(raw: np.ndarray, offsets: np.ndarray, at: int) -> np.ndarray:
    """The little-endian 8-byte field `at` bytes into each record starting at `offsets`, as int64."""
    return raw[offsets[:, None] + np.arange(at, at + 8)].copy().view("<u8").ravel().astype(np.int64)


def _decompressed(stream: BinaryIO, index: ChunkIndex) -> bytes:
    """The records of one chunk, decompressed."""
    stream.seek(index.chunk_start_offset + RECORD_HEAD.size)
    body = stream.read(index.chunk_length - RECORD_HEAD.size)
    _, _, uncompressed_size, _ = CHUNK_HEAD.unpack_from(body)
    (name_length,) = struct.unpack_from("<I", body, CHUNK_HEAD.size)
    payload = memoryview(body)[CHUNK_HEAD.size + 4 + name_length + 8 :]
    if index.compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(payload, max_output_size=uncompressed_size)
    if index.compression == "lz4":
        return lz4.frame.decompress(payload)
    if index.compression == "":
        return bytes(payload)
    raise McapError(f"unknown chunk compression {index.compression!r}")


def _indexed_offsets(stream: BinaryIO, index: ChunkIndex, channel_ids: set[int]) -> tuple[np.ndarray, np.ndarray]:
    """Offsets in the decompressed chunk of the messages of those channels, and each one's channel."""
    stream.seek(min(index.message_index_offsets.values()))
    block = stream.read(index.message_index_length)
    base = min(index.message_index_offsets.values())
    offsets, channels = [], []
    for channel in sorted(channel_ids & index.message_index_offsets.keys()):
        at = index.message_index_offsets[channel] - base
        _, _, channel_id, entries = INDEX_HEAD.unpack_from(block, at)
        pairs = np.frombuffer(block, dtype="<u8", count=entries // 8, offset=at + INDEX_HEAD.size)
        offsets.append(pairs[1::2].astype(np.int64))
        channels.append(np.full(len(pairs) // 2, channel_id, dtype=np.int64))
    return np.concatenate(offsets), np.concatenate(channels)
