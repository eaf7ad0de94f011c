"""A flood from a second process at several times the rated load: the recorder keeps running
with bounded memory, every good frame it can receive is recorded, and it counts what it could not."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time

from recorder.info import describe
from recorder.reader import raw_frames
from recorder.wire import Frame, decode, encode
from testkit.memory import rss_kb
from tests.conftest import ROOT
from tests.recorder.helpers import RecorderProcess

RATED_FRAMES_PER_S = 20 * 440  # twenty times one robot at the default rates (docs/reliability.md)
PACED_LOAD = 2  # times the rated load; three is past what one Python thread decodes and writes on 2 cores
FLOOD_S = 4.0
GOOD_HZ = 100
MEMORY_GROWTH_BOUND_MB = 64  # one 4 MB chunk in the making, the socket buffer and the bookkeeping windows, with room


def good_stream(address: tuple[str, int], transport: str, source_id: int, seconds: float) -> int:
    """Frames of one genuine source at GOOD_HZ for `seconds`; returns how many were sent."""
    if transport == "tcp":
        sock = socket.create_connection(address, timeout=10)
        emit = sock.sendall
    else:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        emit = lambda data: sock.sendto(data, address)
    count = int(seconds * GOOD_HZ)
    values = (0.1, 0.2, 0.3) if source_id == 7 else (33_000_000,)
    for k in range(count):
        emit(encode(source_id, k, time.time_ns(), values))
        time.sleep(1 / GOOD_HZ)
    sock.close()
    return count


def flood(tmp_path, rate: float = 0.0) -> dict:
    """A recorder with a genuine TCP and a genuine UDP source beside a flooder process (unpaced,
    or at `rate` datagrams a second); what was sent, kept, counted, and the recorder's memory."""
    recorder = RecorderProcess(tmp_path)
    host, port = recorder.addresses["udp"]
    baseline_kb = rss_kb(recorder.process.pid)
    flooder = subprocess.Popen(
        [sys.executable, "-m", "tests.recorder.flooder", host, str(port), str(FLOOD_S), str(rate)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    sent = {}

    def genuine(transport: str, source_id: int) -> None:
        sent[source_id] = good_stream(recorder.addresses[transport], transport, source_id, FLOOD_S + 1)

    senders = [threading.Thread(target=genuine, args=pair) for pair in (("tcp", 7), ("udp", 5))]
    for sender in senders:
        sender.start()
    peak_kb = baseline_kb
    while flooder.poll() is None:
        peak_kb = max(peak_kb, rss_kb(recorder.process.pid))
        assert recorder.process.poll() is None, "the recorder stopped under the flood"
        time.sleep(0.1)
    offered = json.loads(flooder.stdout.read())
    for sender in senders:
        sender.join(timeout=30)
    time.sleep(0.5)
    paths, stderr = recorder.stop()
    kept = [d for d in (decode(b) for _, b in raw_frames(paths[0])) if isinstance(d, Frame)]
    summary = describe(paths[0])["end"]["summary"]
    return {
        "offered": offered,
        "sent": sent,
        "growth_mb": (peak_kb - baseline_kb) / 1024,
        "stderr": stderr,
        "tracker": sorted(f.sequence for f in kept if f.source.id == 7),
        "inclinometer": summary["sources"]["inclinometer_alpha"],
        "rejected": summary["rejected"],
        "flood_recorded": sum(summary["sources"].get(f"anchor{i}", {}).get("received", 0) for i in range(1, 5)),
    }


def test_a_flood_far_beyond_capacity_does_not_stop_the_recorder_or_starve_tcp(tmp_path):
    """Unpaced: the kernel drops most datagrams before the recorder sees them."""
    found = flood(tmp_path)
    assert found["offered"]["rate"] >= 3 * RATED_FRAMES_PER_S, found["offered"]
    assert found["growth_mb"] < MEMORY_GROWTH_BOUND_MB
    assert found["tracker"] == list(range(found["sent"][7]))  # TCP: the flood on UDP cannot starve it
    inclinometer = found["inclinometer"]
    assert inclinometer["received"] + inclinometer["lost"] == found["sent"][5]  # UDP: what the kernel dropped is counted
    assert inclinometer["received"] > 0
    assert {"bad_magic", "bad_crc", "oversized", "bad_length", "unknown_source", "truncated"} <= set(found["rejected"])
    assert "rejected:" in found["stderr"]
    print(
        f"flood {found['offered']['rate']:,.0f} datagrams/s; memory +{found['growth_mb']:.1f} MB; "
        f"inclinometer {inclinometer['received']}/{found['sent'][5]} received; rejected {sum(found['rejected'].values()):,}"
    )


def test_a_flood_at_twice_the_rated_load_loses_no_good_frame(tmp_path):
    """Paced at twice the rated load, within what the recorder can take (about 25,000 datagrams
    a second of this mix on a 2-core VM, one thread): every good frame is recorded, every
    hostile one is counted."""
    found = flood(tmp_path, rate=PACED_LOAD * RATED_FRAMES_PER_S)
    assert found["offered"]["rate"] >= 0.95 * PACED_LOAD * RATED_FRAMES_PER_S, found["offered"]
    assert found["growth_mb"] < MEMORY_GROWTH_BOUND_MB
    assert found["tracker"] == list(range(found["sent"][7]))
    assert (found["inclinometer"]["received"], found["inclinometer"]["lost"]) == (found["sent"][5], 0)
    # Every flood datagram reached the recorder: each is recorded (its valid anchor frames) or counted.
    assert found["flood_recorded"] + sum(found["rejected"].values()) == found["offered"]["sent"]
    print(
        f"paced flood {found['offered']['rate']:,.0f} datagrams/s; memory +{found['growth_mb']:.1f} MB; "
        f"rejected {sum(found['rejected'].values()):,}"
    )
