"""A running recorder whose senders go away and come back, or whose clocks jump: it keeps
recording, the log says what happened (/squad/events), and the timeline stays sound."""

from __future__ import annotations

import socket
import subprocess
import time

import numpy as np
import pytest

from recorder.info import describe
from recorder.log_format import TOPIC_EVENTS, TOPIC_JOINTS, stamp_ns
from recorder.reader import decode_topics
from recorder.salvage import salvage
from recorder.wire import SOURCES, encode
from tests.recorder.helpers import BIN, RecorderProcess

PAUSE_S = 2.0


def events(path) -> list[dict]:
    """(name, message, values) of every /squad/events status."""
    found = decode_topics(salvage(path), (TOPIC_EVENTS,))[TOPIC_EVENTS]
    return [{"name": s.name, "message": s.message, **{v.key: v.value for v in s.values}} for m in found for s in m.status]


def simulate(address: tuple[str, int], transport: str) -> None:
    command = [
        str(BIN / "recorder"),
        "simulate",
        "--to",
        f"{address[0]}:{address[1]}",
        "--transport",
        transport,
        "--duration",
        "1.5",
        "--clean",
    ]
    run = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr


@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_a_sender_that_goes_away_and_comes_back_is_recorded_with_the_gap(tmp_path, transport):
    """The robot-side process stops and is started again (its sequence numbers restart at 0,
    over TCP it reconnects): both runs are recorded in full and the silence is an event."""
    recorder = RecorderProcess(tmp_path)
    simulate(recorder.addresses[transport], transport)
    time.sleep(PAUSE_S)
    simulate(recorder.addresses[transport], transport)
    time.sleep(0.3)
    paths, stderr = recorder.stop()

    silences = [e for e in events(paths[0]) if e["name"].endswith("/silence")]
    assert sorted(e["name"] for e in silences) == sorted(f"recorder/{s.name}/silence" for s in SOURCES.values())
    assert all(PAUSE_S <= float(e["silent_s"]) < 30 for e in silences)
    assert all(e["sequence"] == "0" for e in silences)  # back from the start of the second run
    counts = describe(paths[0])["end"]["summary"]["sources"]
    for name, c in counts.items():
        assert (c["silences"], c["duplicates"], c["lost"]) == (1, 0, 0), (name, c)
        assert c["received"] % 2 == 0  # two identical runs, each delivered in full
    assert counts["anchor1"]["received"] == 2 * 150
    assert "silences 1" in stderr


def test_sender_clock_jumps_are_flagged_and_stamps_stay_on_the_receive_clock(tmp_path):
    """An anchor at 100 Hz whose clock is set back 3 s, then forward 6 s: two events naming the
    jumps, and every measurement stamp still within network delay of when it was received."""
    recorder = RecorderProcess(tmp_path)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    jumps = [0.0, -3.0, 3.0]  # clock error of each second of the run
    sequence = 0
    for error in jumps:
        for _ in range(100):
            sock.sendto(encode(1, sequence, time.time_ns() + int(error * 1e9), (74_000, 56_635)), recorder.addresses["udp"])
            sequence += 1
            time.sleep(0.01)
    time.sleep(0.3)
    paths, _ = recorder.stop()

    flagged = [e for e in events(paths[0]) if e["name"] == "recorder/anchor1/clock_jump"]
    assert [float(e["jump_s"]) for e in flagged] == pytest.approx([-3.0, 6.0], abs=0.05)  # 50 ms: loopback delay and sleep jitter
    assert [int(e["sequence"]) for e in flagged] == [100, 200]
    found = salvage(paths[0])
    joints = decode_topics(found, (TOPIC_JOINTS,))[TOPIC_JOINTS]
    stamps = np.array([stamp_ns(m.header.stamp) for m in joints])
    received = np.array([m.log_time for m in found.messages if found.channels[m.channel_id].topic == TOPIC_JOINTS])
    assert len(stamps) == 300
    assert np.all(np.diff(stamps) > 0)
    assert np.max(np.abs(received - stamps)) < 50e6
    assert describe(paths[0])["end"]["summary"]["sources"]["anchor1"]["clock_jumps"] == 2
