"""The disk filling up mid-run (a file-size limit on the recorder process): the recorder stops
writing cleanly, says why, exits 1, and the log ends at its last flush as a valid MCAP that standard
readers open without `recorder recover`."""

from __future__ import annotations

import resource
import socket
import time

from mcap.reader import make_reader

from recorder.log_format import TOPIC_RAW
from recorder.reader import raw_frames
from recorder.salvage import salvage
from recorder.wire import decode, encode
from testkit.recorder import start_recorder

LIMIT_BYTES = 64_000


def _limited() -> None:
    resource.setrlimit(resource.RLIMIT_FSIZE, (LIMIT_BYTES, LIMIT_BYTES))


def test_a_full_disk_stops_the_recorder_cleanly_with_a_valid_log_of_what_was_flushed(tmp_path):
    recorder = start_recorder("--out", str(tmp_path), "--udp-port", "0", "--no-status", preexec_fn=_limited)
    process, address = recorder.process, recorder.addresses["udp"]
    sent = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        deadline = time.monotonic() + 20
        while process.poll() is None and time.monotonic() < deadline:
            for _ in range(5):  # 500 frames/s: a few chunks are flushed before one crosses the limit
                sender.sendto(
                    encode(1 + sent % 4, sent, time.time_ns(), (sent * 7919 % 100_000, sent * 104729 % 300_000)), address
                )
                sent += 1
            time.sleep(0.01)
    _out, err = process.communicate(timeout=30)
    assert process.returncode == 1, err
    assert "stopped recording: cannot write the log (File too large); the log ends at its last flush" in err
    assert "recover" not in err and "Traceback" not in err
    log = next(tmp_path.glob("*.mcap"))
    assert log.stat().st_size <= LIMIT_BYTES
    assert salvage(log).intact
    with open(log, "rb") as stream:
        read = sum(1 for _ in make_reader(stream).iter_messages(topics=[TOPIC_RAW]))
    frames = raw_frames(log)
    sequences = [decode(data).sequence for _, data in frames]
    assert len(frames) == read > 100
    assert sequences == sorted(sequences) and sequences[0] == 0
