"""Frame authentication: with a shared key on both sides, only frames with a valid MAC are
recorded; forged, unsigned and wrongly keyed frames are refused and counted."""

from __future__ import annotations

import json
import secrets
import socket
import subprocess
import sys
import time
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

from recorder.reader import raw_frames
from recorder.wire import AUTHENTICATED, MAC_SIZE, Frame, Reason, Rejection, StreamDecoder, decode, encode
from tests.recorder.helpers import RecorderProcess

BIN = Path(sys.executable).parent
KEY, OTHER = secrets.token_bytes(32), secrets.token_bytes(32)


def test_an_authenticated_frame_round_trips_only_with_its_key():
    frame = encode(1, 7, 123, (10, 20), KEY)
    assert frame[2] == AUTHENTICATED and len(frame) == len(encode(1, 7, 123, (10, 20))) + MAC_SIZE
    decoded = decode(frame, KEY)
    assert isinstance(decoded, Frame) and decoded.values == (10, 20) and decoded.sequence == 7
    for data, key, reason in (
        (frame, OTHER, Reason.BAD_MAC),
        (encode(1, 7, 123, (10, 20)), KEY, Reason.MISSING_MAC),
        (frame, None, Reason.UNEXPECTED_MAC),
    ):
        rejected = decode(data, key)
        assert isinstance(rejected, Rejection) and rejected.reason is reason


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 21), st.integers(1, 255))
def test_changing_any_byte_of_payload_or_tag_is_caught(position, flip):
    """A forger who also fixes the CRC still cannot produce the MAC."""
    import zlib

    frame = bytearray(encode(1, 7, 123, (10, 20), KEY))
    end = len(frame) - MAC_SIZE - 4
    index = (18 + position) if position < 16 else len(frame) - MAC_SIZE + position - 16
    frame[index] ^= flip
    if index < end:
        frame[end : end + 4] = zlib.crc32(bytes(frame[:end])).to_bytes(4, "little")
    rejected = decode(bytes(frame), KEY)
    assert isinstance(rejected, Rejection) and rejected.reason is Reason.BAD_MAC


def test_the_stream_decoder_frames_authenticated_frames():
    frames = [encode(2, k, k * 1000, (k, -k), KEY) for k in range(5)]
    decoded = StreamDecoder(KEY).feed(b"".join(frames))
    assert [d.sequence for _, d in decoded] == list(range(5))


def test_a_forged_frame_is_not_recorded(tmp_path):
    (tmp_path / "squad.key").write_text(KEY.hex() + "\n")
    recorder = RecorderProcess(tmp_path / "logs", "--auth-key-file", str(tmp_path / "squad.key"))
    genuine = [encode(1, k, time.time_ns(), (k, 1000 + k), KEY) for k in range(20)]
    forged = [encode(1, 100 + k, time.time_ns(), (0, 0), OTHER) for k in range(5)]
    unsigned = [encode(1, 200 + k, time.time_ns(), (0, 0)) for k in range(5)]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        for data in genuine + forged + unsigned:
            sender.sendto(data, recorder.addresses["udp"])
            time.sleep(0.001)
    time.sleep(0.3)
    (log,), stderr = recorder.stop()
    assert "authenticated frames only" in stderr
    recorded = {decode(data, KEY).sequence for _, data in raw_frames(log)}
    assert recorded == set(range(20))
    rejected = json.loads(stderr.split("rejected: ", 1)[1].splitlines()[0].replace("'", '"'))
    assert rejected == {"bad_mac": 5, "missing_mac": 5}


def test_a_short_or_unreadable_key_is_refused(tmp_path):
    (tmp_path / "short.key").write_text("00ff")
    (tmp_path / "text.key").write_text("not hex at all")
    for key, words in (
        ("short.key", "at least 16 are needed"),
        ("text.key", "expected hex text"),
        ("missing.key", "cannot read the key file"),
    ):
        done = subprocess.run(
            [
                str(BIN / "recorder"),
                "record",
                "--out",
                str(tmp_path / "logs"),
                "--udp-port",
                "0",
                "--duration",
                "0.1",
                "--auth-key-file",
                str(tmp_path / key),
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert done.returncode != 0 and words in done.stderr and "Traceback" not in done.stderr
