"""The wire format: round trips, every rejection reason, stream framing, arbitrary bytes."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recorder.wire import HEADER, MAX_FRAME, SOURCES, Frame, Reason, Rejection, StreamDecoder, decode, encode, sealed

EXAMPLES = [(1, (12345, -678)), (4, (0, 2**40)), (5, (-33_100_000,)), (6, (45_000_000,)), (7, (0.1, -0.2, 0.85))]


@pytest.mark.parametrize("source_id, values", EXAMPLES)
def test_round_trip(source_id, values):
    frame = decode(encode(source_id, 7, 1_797_000_000_123_456_789, values))
    assert frame == Frame(SOURCES[source_id], 7, 1_797_000_000_123_456_789, values)


GOOD = encode(1, 3, 42, (10, 20))
BAD = {
    Reason.TRUNCATED: GOOD[:-1],
    Reason.OVERSIZED: GOOD + bytes(MAX_FRAME),
    Reason.BAD_MAGIC: sealed(b"XX" + GOOD[2:-4]),
    Reason.UNKNOWN_VERSION: sealed(GOOD[:2] + bytes([3]) + GOOD[3:-4]),
    Reason.UNKNOWN_SOURCE: sealed(GOOD[:3] + bytes([99]) + GOOD[4:-4]),
    Reason.BAD_LENGTH: sealed(HEADER.pack(b"CQ", 1, 5, 0, 0, 8) + bytes(8)),
    Reason.BAD_CRC: GOOD[:-1] + bytes([GOOD[-1] ^ 1]),
}


@pytest.mark.parametrize("reason", list(BAD), ids=[r.value for r in BAD])
def test_each_malformed_frame_is_rejected_with_its_reason(reason):
    result = decode(BAD[reason])
    assert isinstance(result, Rejection) and result.reason == reason, result


def test_a_lying_length_field_is_rejected():
    lying = sealed(HEADER.pack(b"CQ", 1, 1, 0, 0, 60000) + bytes(16))
    assert decode(lying).reason in (Reason.OVERSIZED, Reason.BAD_LENGTH)


def test_stream_decoder_reassembles_frames_across_any_split_and_resyncs():
    frames = [encode(1 + i % 4, i, i * 10, (i, -i)) for i in range(50)]
    stream = b"".join(frames[:20]) + b"garbage" + frames[20][:-1] + b"\x00" + b"".join(frames[21:])
    for step in (1, 7, 64, len(stream)):
        decoder = StreamDecoder()
        out = []
        for start in range(0, len(stream), step):
            out += decoder.feed(stream[start : start + step])
        good = [d for _, d in out if isinstance(d, Frame)]
        assert [f.sequence for f in good] == [i for i in range(50) if i != 20]
        assert sum(len(raw) for raw, _ in out) + decoder.pending() == len(stream)


@settings(max_examples=3000, deadline=None)
@given(st.binary(max_size=200))
def test_decode_never_raises_and_never_accepts_noise(data):
    result = decode(data)
    assert isinstance(result, (Frame, Rejection))
    if isinstance(result, Frame):
        assert encode(result.source.id, result.sequence, result.source_time_ns, result.values) == data


@settings(max_examples=500, deadline=None)
@given(st.lists(st.one_of(st.binary(max_size=40), st.sampled_from([GOOD, *BAD.values()])), max_size=30), st.integers(1, 50))
def test_stream_decoder_accounts_for_every_byte(pieces, step):
    stream = b"".join(pieces)
    decoder = StreamDecoder()
    out = []
    for start in range(0, len(stream), step):
        out += decoder.feed(stream[start : start + step])
    assert sum(len(raw) for raw, _ in out) + decoder.pending() == len(stream)
    assert sum(isinstance(d, Frame) for _, d in out) >= stream.count(GOOD) - (1 if decoder.pending() else 0)
