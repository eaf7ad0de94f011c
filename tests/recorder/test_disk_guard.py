"""The disk guard of `recorder record`: it refuses to start without room, stops with a valid, closed log when free
space falls below its threshold, never starts a split file it cannot finish, and a disk that fills between its
checks (ENOSPC on a write) still leaves a valid log of everything flushed. The disk is a real small tmpfs (mounting
needs root, as in CI and the dev VM), filled by the test as another program on the laptop would."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from recorder.disk_guard import DiskGuard, free_bytes
from recorder.log_format import METADATA_END
from recorder.mcap_log import LogSeries, SplitPolicy
from recorder.reader import raw_frames
from recorder.salvage import salvage
from recorder.wire import decode, encode
from tests.recorder.helpers import RecorderProcess, tmpfs

BIN = Path(sys.executable).parent
MB = 1_000_000
DISK_MB = 8


@pytest.fixture
def disk(tmp_path):
    """An 8 MB tmpfs mounted for this test and unmounted after it; skipped where mounting is not permitted."""
    with tmpfs(tmp_path / "disk", DISK_MB) as root:
        yield root


def fill(root: Path, leave: int) -> None:
    """Take the disk's free space down to `leave` bytes with a filler file, as another program would."""
    with open(root / "filler", "ab", buffering=0) as filler:
        while free_bytes(root) > leave:
            try:
                filler.write(b"\0" * min(65536, free_bytes(root) - leave))
            except OSError:
                return


class Sender(threading.Thread):
    """Frames of one anchor at about 5,000 frames/s until stopped, numbered from 0."""

    def __init__(self, address: tuple[str, int]) -> None:
        super().__init__(daemon=True)
        self.address, self.sent, self.done = address, 0, threading.Event()

    def run(self) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            while not self.done.is_set():
                for _ in range(50):
                    value = self.sent * 7919 % 100_000, self.sent * 104729 % 300_000
                    sock.sendto(encode(1, self.sent, time.time_ns(), value), self.address)
                    self.sent += 1
                time.sleep(0.01)


def run_until_stopped(recorder: RecorderProcess, fill_to: int, wait_flushed: bool = False) -> tuple[str, Path, int]:
    """Stream to `recorder`, fill the disk to `fill_to` free bytes once it has written (with `wait_flushed`: once a
    chunk of frames is flushed, whose count is returned), and wait for it to stop by itself; its stderr and log."""
    sender = Sender(recorder.addresses["udp"])
    sender.start()
    flushed, start_size = 0, recorder.log.stat().st_size
    deadline = time.monotonic() + 20
    while wait_flushed and recorder.log.stat().st_size == start_size and time.monotonic() < deadline:
        time.sleep(0.05)
    if wait_flushed:
        flushed = sum(1 for m in salvage(recorder.log).messages)
    fill(recorder.log.parent, fill_to)
    try:
        _, err = recorder.process.communicate(timeout=20)
    finally:
        sender.done.set()
        sender.join()
    return err, recorder.log, flushed


def end_of_run(log: Path) -> dict[str, str]:
    found = salvage(log)
    assert found.intact, found.damage()
    return next(m.metadata for m in found.metadata if m.name == METADATA_END)


def test_it_refuses_to_start_without_the_room_it_keeps(tmp_path):
    out = tmp_path / "logs"
    done = subprocess.run(
        [str(BIN / "recorder"), "record", "--out", str(out), "--udp-port", "0", "--min-free-mb", "1e12", "--duration", "1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 1, done.stderr
    free_mb = free_bytes(tmp_path) / MB
    lines = [line for line in done.stderr.splitlines() if line.startswith("Error: ")]
    assert len(lines) == 1 and "Traceback" not in done.stderr
    assert lines[0].startswith(f"Error: {out}: ") and "below --min-free-mb 1e+12" in lines[0]
    assert abs(float(lines[0].split(": ")[2].split(" MB")[0]) - free_mb) < 100  # others write to this disk meanwhile
    assert not out.exists()


def test_below_the_threshold_it_stops_with_a_closed_valid_log(disk):
    recorder = RecorderProcess(disk, "--min-free-mb", "4")
    err, log, _ = run_until_stopped(recorder, 3 * MB)
    assert recorder.process.returncode == 1, err
    [line] = [line for line in err.splitlines() if line.startswith("Error: ")]
    assert line.startswith(f"Error: stopped recording: low disk space: {disk}: ") and "below --min-free-mb 4" in line
    assert "recover" not in err and "Traceback" not in err
    end = end_of_run(log)
    assert end["stopped"].startswith(f"low disk space: {disk}: ")
    sequences = [decode(data).sequence for _, data in raw_frames(log)]
    assert sequences[0] == 0 and sequences == sorted(sequences)


def test_a_disk_filled_between_checks_still_leaves_a_valid_log_of_what_was_flushed(disk):
    recorder = RecorderProcess(disk, "--min-free-mb", "0")
    err, log, flushed = run_until_stopped(recorder, 8 * 1024, wait_flushed=True)
    assert recorder.process.returncode == 1, err
    assert "stopped recording: cannot write the log (No space left on device); the log ends at its last flush" in err
    assert "recover" not in err and "Traceback" not in err
    assert end_of_run(log)["stopped"] == "cannot write the log (No space left on device)"
    found = salvage(log)
    assert len(found.messages) >= flushed > 0
    assert [p.name for p in disk.iterdir()] == sorted(["filler", log.name])


def test_json_output_says_why_the_run_stopped(disk):
    recorder = RecorderProcess(disk, "--min-free-mb", "4", "--json")
    sender = Sender(recorder.addresses["udp"])
    sender.start()
    fill(disk, 3 * MB)
    out, _ = recorder.process.communicate(timeout=20)
    sender.done.set()
    sender.join()
    assert json.loads(out)["stopped"].startswith(f"low disk space: {disk}: ")


@pytest.mark.parametrize(("rate", "splits"), [(1e3, True), (1e12, False)])
def test_a_split_file_that_would_cross_the_threshold_is_not_started(tmp_path, rate, splits):
    guard = DiskGuard(tmp_path, free_bytes(tmp_path) - 100 * MB)  # others write to this disk: a margin of 100 MB
    guard.check(0.0, 0)
    guard.check(1.0, int(rate))  # the log grows at `rate` bytes/s
    series = LogSeries(tmp_path, "run", b"name: test\n", {}, SplitPolicy(max_seconds=1.0), guard.refuse_file)
    series.writer(0)
    series.writer(2 * 10**9)  # past the split duration
    assert (len(series.paths) == 2) is splits
    assert (series.refused is None) is splits
    if not splits:
        assert (
            series.refused.startswith(f"{tmp_path}: ") and "the next file (~1000000.0 MB) would take it below" in series.refused
        )
    series.close({})
    assert all(salvage(path).intact for path in series.paths)


def test_minutes_left_are_the_room_above_the_threshold_at_the_smoothed_byte_rate(tmp_path):
    guard = DiskGuard(tmp_path, 0)
    assert guard.minutes_left() is None  # nothing written yet
    guard.check(0.0, 0)
    guard.check(2.0, 2 * MB)  # the first rate is taken as it is: 1 MB/s
    assert guard.rate == MB
    guard.check(3.0, 5 * MB)  # 3 MB/s, weighted 0.2 against the 1 MB/s before
    assert guard.rate == pytest.approx(1.4 * MB)
    assert guard.minutes_left() == pytest.approx(guard.free / (1.4 * MB) / 60)
