"""mcap's Writer with a batch path: `BatchWriter.add_messages` adds many messages of known data at once, for the
replay's estimates (four messages a sample, a window of samples at a time), where `Writer.add_message`'s Python work
per message (a record object, a dozen stream writes, two more for its index entry) took 2.5 s of each hour of log
replayed, a fifth of the replay. The file it writes is byte for byte the one `add_message` writes for the same
messages (tests/recorder/test_mcap_batch.py), chunk boundaries included: a chunk ends after the message that takes
it past the chunk size, as `Writer` ends it.

It keeps the statistics and the open chunk in the Writer's own state, which mcap keeps private; constraints.txt pins
the mcap release this was written and tested against."""

from __future__ import annotations

from collections.abc import Sequence
from itertools import chain

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import Writer

HEADER = np.dtype(
    [("opcode", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"), ("log", "<u8"), ("publish", "<u8")]
)
FIELDS = HEADER.itemsize - 9  # a message record's bytes before its data, past the opcode and length


class PackedIndex(MessageIndex):
    """One channel's message index in a chunk, its (log time, offset) entries written at once rather than two
    struct writes an entry."""

    def write(self, stream: RecordBuilder) -> None:
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(len(self.records) * 16)
        stream.write(np.array(self.records, dtype="<u8").tobytes())
        stream.finish_record()


class BatchWriter(Writer):
    """`mcap.writer.Writer` (chunked) that also adds messages a batch at a time."""

    def add_messages(self, channels: np.ndarray, log_times: np.ndarray, datas: Sequence[bytes], sequences: np.ndarray) -> None:
        """Messages `datas` in order, on `channels`, at `log_times` (ns, also their publish times), numbered
        `sequences`: as many `add_message` calls would add them."""
        if not len(datas):
            return
        headers = np.empty(len(datas), dtype=HEADER)
        headers["opcode"] = Opcode.MESSAGE
        headers["length"] = sizes = np.fromiter(map(len, datas), dtype=np.int64, count=len(datas)) + FIELDS
        headers["channel"], headers["sequence"], headers["log"], headers["publish"] = channels, sequences, log_times, log_times
        records = sizes + 9
        first = 0
        while first < len(datas):
            last = self._chunk_end(records, first)
            self._add_run(headers[first:last], datas[first:last], records[first:last])
            first = last

    def _chunk_end(self, records: np.ndarray, first: int) -> int:
        """One past the message, from `first` on, whose record takes the open chunk past the chunk size."""
        builder, limit = self._Writer__chunk_builder, self._Writer__chunk_size  # type: ignore[attr-defined]
        over = np.flatnonzero(builder.count + np.cumsum(records[first:]) > limit)
        return first + int(over[0]) + 1 if over.size else len(records)

    def _add_run(self, headers: np.ndarray, datas: Sequence[bytes], records: np.ndarray) -> None:
        """Messages that all go into the open chunk (the last of them may close it)."""
        statistics, builder = self._Writer__statistics, self._Writer__chunk_builder  # type: ignore[attr-defined]
        times = headers["log"]
        low, high = int(times.min()), int(times.max())
        statistics.message_start_time = low if statistics.message_count == 0 else min(low, statistics.message_start_time)
        statistics.message_end_time = max(high, statistics.message_end_time)
        statistics.message_count += len(headers)
        builder.message_start_time = low if builder.num_messages == 0 else min(low, builder.message_start_time)
        builder.message_end_time = max(high, builder.message_end_time)
        offsets = builder.count + np.concatenate([[0], np.cumsum(records[:-1])])
        channels = headers["channel"]
        for channel in dict.fromkeys(channels.tolist()):  # in order of first appearance, as add_message files them
            mine = channels == channel
            statistics.channel_message_counts[channel] += int(mine.sum())
            index = builder.message_indices.setdefault(channel, PackedIndex(channel_id=channel, records=[]))
            index.records.extend(zip(times[mine].tolist(), offsets[mine].tolist()))
        packed = headers.tobytes()
        size = HEADER.itemsize
        builder.record_writer.write(
            b"".join(chain.from_iterable(zip((packed[k : k + size] for k in range(0, len(packed), size)), datas)))
        )
        builder.num_messages += len(headers)
        self._Writer__maybe_finalize_chunk()  # type: ignore[attr-defined]
