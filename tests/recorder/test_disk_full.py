"""The disk filling up mid-run (a file-size limit on the recorder process): the recorder stops
writing cleanly, says why, exits 1, and the log recovers with what was flushed."""

from __future__ import annotations

import resource
import socket
import subprocess
import sys
import time
from pathlib import Path

from recorder.reader import raw_frames
from recorder.wire import decode, encode
from testkit.recorder import start_recorder

BIN = Path(sys.executable).parent
LIMIT_BYTES = 64_000


def _limited() -> None:
    resource.setrlimit(resource.RLIMIT_FSIZE, (LIMIT_BYTES, LIMIT_BYTES))


def test_a_full_disk_stops_the_recorder_cleanly_and_the_log_recovers(tmp_path):
    recorder = start_recorder("--out", str(tmp_path), "--udp-port", "0", "--no-status", preexec_fn=_limited)
    process, address = recorder.process, recorder.addresses["udp"]
    sent = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        deadline = time.monotonic() + 20
        while process.poll() is None and time.monotonic() < deadline:
            for _ in range(200):
                sender.sendto(
                    encode(1 + sent % 4, sent, time.time_ns(), (sent * 7919 % 100_000, sent * 104729 % 300_000)), address
                )
                sent += 1
            time.sleep(0.01)
    _out, err = process.communicate(timeout=30)
    assert process.returncode == 1, err
    assert "stopped recording: cannot write the log (File too large)" in err and "recorder recover" in err
    assert "Traceback" not in err
    log = next(tmp_path.glob("*.mcap"))
    assert log.stat().st_size <= LIMIT_BYTES
    recovered = subprocess.run([str(BIN / "recorder"), "recover", str(log)], capture_output=True, text=True, timeout=60)
    assert recovered.returncode == 0, recovered.stderr
    frames = raw_frames(log.with_suffix(".recovered.mcap"))
    sequences = [decode(data).sequence for _, data in frames]
    assert len(frames) > 100 and sequences == sorted(sequences) and sequences[0] == 0
