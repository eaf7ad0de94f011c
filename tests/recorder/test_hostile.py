"""A running recorder under a stream of malformed frames keeps the good ones and counts the rest."""

from __future__ import annotations

import socket
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from recorder.info import describe
from recorder.ingest import REJECTED_KEEP_BYTES
from recorder.log_format import TOPIC_REJECTED
from recorder.reader import decode_topics, raw_frames
from recorder.salvage import salvage
from recorder.wire import HEADER, MAX_FRAME, Frame, decode, encode, sealed
from tests.recorder.helpers import RecorderProcess

EXAMPLES = 500
PER_EXAMPLE = 200  # 100,000 malformed frames in all
HUGE = 65_000  # near the largest UDP datagram


valid = st.builds(
    lambda s, q, t, a, b: encode(s, q, t, (a, b)),
    st.integers(1, 4),
    st.integers(0, 2**32 - 1),
    st.integers(-(2**63), 2**63 - 1),
    st.integers(-(2**63), 2**63 - 1),
    st.integers(-(2**63), 2**63 - 1),
)
malformed = st.one_of(
    st.binary(max_size=120),
    st.tuples(valid, st.integers(0, 37), st.integers(1, 255)).map(
        lambda v: v[0][: v[1]] + bytes([v[0][v[1]] ^ v[2]]) + v[0][v[1] + 1 :]
    ),
    st.tuples(valid, st.integers(0, 39)).map(lambda v: v[0][: v[1]]),
    st.tuples(valid, st.binary(min_size=1, max_size=200)).map(lambda v: v[0] + v[1]),
    st.tuples(valid, st.integers(2, 255)).map(lambda v: sealed(v[0][:2] + bytes([v[1]]) + v[0][3:-4])),
    st.tuples(valid, st.integers(8, 255)).map(lambda v: sealed(v[0][:3] + bytes([v[1]]) + v[0][4:-4])),
    st.tuples(st.integers(0, 65535), st.binary(max_size=80)).map(lambda v: sealed(HEADER.pack(b"CQ", 1, 1, 0, 0, v[0]) + v[1])),
    st.tuples(valid, st.sampled_from([MAX_FRAME + 1, 1_000, 9_000, HUGE])).map(lambda v: v[0] + bytes(v[1] - len(v[0]))),
).filter(lambda data: not isinstance(decode(data), Frame))  # malformed: what the decoder must refuse


class Flood:
    def __init__(self, recorder: RecorderProcess) -> None:
        self.recorder = recorder
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.good = 0
        self.bad = 0

    def send(self, frames: list[bytes]) -> None:
        for frame in frames:
            self.sock.sendto(frame, self.recorder.addresses["udp"])
            self.bad += 1
        self.sock.sendto(encode(5, self.good, self.good, (self.good,)), self.recorder.addresses["udp"])
        self.good += 1
        time.sleep(0.002)


@pytest.fixture(scope="module")
def flood(tmp_path_factory):
    recorder = RecorderProcess(tmp_path_factory.mktemp("hostile"))
    yield Flood(recorder)


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.lists(malformed, min_size=PER_EXAMPLE, max_size=PER_EXAMPLE))
def test_malformed_frames_never_stop_the_recorder(flood, frames):
    flood.send(frames)
    assert flood.recorder.process.poll() is None


def test_good_frames_recorded_and_the_rest_counted(flood):
    assert flood.bad >= EXAMPLES * PER_EXAMPLE
    time.sleep(0.5)
    paths, _ = flood.recorder.stop()
    kept = [decode(b) for _, b in raw_frames(paths[0])]
    assert sorted(f.sequence for f in kept if isinstance(f, Frame)) == list(range(flood.good))
    rejected = describe(paths[0])["end"]["summary"]["rejected"]
    assert sum(rejected.values()) == flood.bad
    kept = decode_topics(salvage(paths[0]), (TOPIC_REJECTED,))[TOPIC_REJECTED]
    assert len(kept) == flood.bad and max(len(m.data) for m in kept) == REJECTED_KEEP_BYTES  # huge ones cut, none lost
