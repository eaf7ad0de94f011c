"""`BatchWriter.add_messages` writes the file `Writer.add_message` writes for the same messages, byte for byte:
chunks, their message indexes, the statistics and the summary, at chunk sizes that cut batches anywhere."""

from __future__ import annotations

import io

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from recorder.mcap_batch import BatchWriter

CHANNELS = ("/a", "/b", "/c")


def written(writer_type: type[Writer], chunk_size: int, batches: list[list[tuple[int, int, bytes]]], batched: bool) -> bytes:
    """A file of `batches` of (channel index, log time, data), each added at once (`batched`) or one by one."""
    stream = io.BytesIO()
    writer = writer_type(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_data_crcs=True)
    writer.start(profile="ros2", library="test")
    schema = writer.register_schema("s", "ros2msg", b"int8 x")
    ids = [writer.register_channel(topic, "cdr", schema) for topic in CHANNELS]
    sequence = 0
    for batch in batches:
        if batched:
            channels = np.array([ids[c] for c, _, _ in batch], dtype=np.int64)
            times = np.array([t for _, t, _ in batch], dtype=np.int64)
            writer.add_messages(channels, times, [d for _, _, d in batch], sequence + np.arange(len(batch)))
            sequence += len(batch)
        else:
            for c, t, data in batch:
                writer.add_message(ids[c], t, data, t, sequence)
                sequence += 1
    writer.finish()
    return stream.getvalue()


MESSAGES = st.lists(
    st.lists(st.tuples(st.integers(0, 2), st.integers(0, 2**40), st.binary(max_size=120)), max_size=40), max_size=8
)


@settings(max_examples=150, deadline=None)
@given(batches=MESSAGES, chunk_size=st.sampled_from([1, 64, 200, 1000, 1 << 20]))
def test_a_batch_writes_the_bytes_add_message_writes(batches, chunk_size):
    assert written(BatchWriter, chunk_size, batches, batched=True) == written(Writer, chunk_size, batches, batched=False)


def test_the_batched_file_reads_back_in_order_through_its_index():
    rng = np.random.default_rng(5)
    batch = [
        (int(c), int(t), rng.bytes(int(n)))
        for c, t, n in zip(rng.integers(0, 3, 500), np.arange(500) * 10, rng.integers(0, 90, 500))
    ]
    data = written(BatchWriter, 2000, [batch[:123], batch[123:]], batched=True)
    reader = make_reader(io.BytesIO(data))
    assert reader.get_summary().statistics.message_count == 500
    assert len(reader.get_summary().chunk_indexes) > 5
    read = [(channel.topic, message.log_time, message.data) for _, channel, message in reader.iter_messages()]
    assert read == [(CHANNELS[c], t, d) for c, t, d in batch]


def test_a_chunk_filled_exactly_stays_open_as_add_message_leaves_it():
    """Writer closes a chunk once it holds more than the chunk size, not when it holds exactly that much."""
    batch = [(k % 3, k, b"") for k in range(12)]  # 31-byte records: after the first chunk, 3 fill one exactly
    assert written(BatchWriter, 93, [batch], batched=True) == written(Writer, 93, [batch], batched=False)
