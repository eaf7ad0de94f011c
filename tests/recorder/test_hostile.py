"""A running recorder under a stream of malformed frames keeps the good ones and counts the rest."""

from __future__ import annotations

import socket
import struct
import time
import zlib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from recorder.info import describe
from recorder.reader import raw_frames
from recorder.wire import HEADER, Frame, decode, encode
from tests.recorder.helpers import RecorderProcess

EXAMPLES = 250
PER_EXAMPLE = 40  # 10,000 malformed frames in all


def resealed(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


valid = st.builds(lambda s, q, t, a, b: encode(s, q, t, (a, b)), st.integers(1, 4), st.integers(0, 2**32 - 1),
                  st.integers(-2**63, 2**63 - 1), st.integers(-2**63, 2**63 - 1), st.integers(-2**63, 2**63 - 1))
malformed = st.one_of(
    st.binary(max_size=120),
    st.tuples(valid, st.integers(0, 37), st.integers(1, 255)).map(lambda v: v[0][: v[1]] + bytes([v[0][v[1]] ^ v[2]]) + v[0][v[1] + 1 :]),
    st.tuples(valid, st.integers(0, 39)).map(lambda v: v[0][: v[1]]),
    st.tuples(valid, st.binary(min_size=1, max_size=200)).map(lambda v: v[0] + v[1]),
    st.tuples(valid, st.integers(2, 255)).map(lambda v: resealed(v[0][:2] + bytes([v[1]]) + v[0][3:-4])),
    st.tuples(valid, st.integers(8, 255)).map(lambda v: resealed(v[0][:3] + bytes([v[1]]) + v[0][4:-4])),
    st.tuples(st.integers(0, 65535), st.binary(max_size=80)).map(lambda v: resealed(HEADER.pack(b"CQ", 1, 1, 0, 0, v[0]) + v[1])),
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
