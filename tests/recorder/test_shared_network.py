"""The recorder on a shared network: silent or churning TCP connections cannot lock the robot out,
every frame keeps its sender, senders claiming one source are reported, `--allow` admits only the
robots, and a busy port is named and leaves no log behind."""

from __future__ import annotations

import signal
import socket
import subprocess
import threading
import time
from collections import Counter

from mcap.writer import Writer
from mcap_ros2._dynamic import serialize_dynamic

from recorder.info import describe
from recorder.log_format import METADATA_RUN, SCHEMAS, TOPIC_EVENTS, TOPIC_RAW, TOPIC_REJECTED
from recorder.reader import decode_topics, raw_frames
from recorder.salvage import salvage
from recorder.wire import SOURCES, encode
from tests.recorder.helpers import BIN, RecorderProcess

IDLE = 100
CHURN = 1000
SHARE = 8  # recorder.record.MAX_TCP_PER_ADDRESS


def simulate(address: tuple[str, int], transport: str, duration_s: float) -> subprocess.Popen:
    """`recorder simulate` of a clean run, started (not awaited)."""
    command = [str(BIN / "recorder"), "simulate", "--to", "{}:{}".format(*address), "--transport", transport]
    return subprocess.Popen(
        [*command, "--duration", str(duration_s), "--clean"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def sent_by(process: subprocess.Popen) -> int:
    """How many frames a finished `recorder simulate` sent; fails the test when it did not finish cleanly."""
    _, err = process.communicate(timeout=60)
    assert process.returncode == 0, err
    return int(err.split("sent ")[-1].split()[0])


def connect_from(host: str, address: tuple[str, int]) -> socket.socket:
    """A TCP connection to `address` from the loopback address `host` (127.0.0.0/8 is all loopback)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind((host, 0))
    sock.connect(address)
    return sock


def closed_by_peer(sock: socket.socket, timeout_s: float) -> bool:
    sock.settimeout(timeout_s)
    try:
        return sock.recv(1) == b""
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


def senders_of(path) -> Counter:
    """Frames kept per sender, accepted (/squad/raw) and refused (/squad/rejected) together."""
    found = decode_topics(salvage(path), (TOPIC_RAW, TOPIC_REJECTED))
    return Counter(m.sender for topic in (TOPIC_RAW, TOPIC_REJECTED) for m in found.get(topic, []))


def test_idle_and_churning_connections_from_other_addresses_cannot_lock_the_robot_out(tmp_path):
    """100 connections that stay silent (ten from each of ten addresses, past one address's share)
    and 1,000 that open, send junk and close: the robot's TCP stream from 127.0.0.1 is recorded in
    full, and every silent connection is closed."""
    recorder = RecorderProcess(tmp_path, "--tcp-idle-timeout", "1")
    address = recorder.addresses["tcp"]
    idle = [connect_from(f"127.0.0.{2 + k % 10}", address) for k in range(IDLE)]
    churned = []

    def churn() -> None:
        for k in range(CHURN):
            try:
                with connect_from(f"127.0.1.{1 + k % 200}", address) as sock:
                    sock.sendall(b"GET / HTTP/1.0\r\n\r\n")
                churned.append(k)
            except OSError:
                pass  # closed by the recorder to make room before the junk went out

    churner = threading.Thread(target=churn)
    churner.start()
    robot = simulate(address, "tcp", 1.5)
    sent = sent_by(robot)
    churner.join(timeout=60)
    assert all(closed_by_peer(sock, 5.0) for sock in idle)
    for sock in idle:
        sock.close()
    paths, _ = recorder.stop()

    summary = describe(paths[0])["end"]["summary"]
    assert len(churned) > CHURN / 2
    assert set(summary["sources"]) == {s.name for s in SOURCES.values()}
    assert all((c["lost"], c["duplicates"]) == (0, 0) for c in summary["sources"].values()), summary["sources"]
    robot_frames = sum(n for sender, n in senders_of(paths[0]).items() if sender.startswith("127.0.0.1:"))
    assert robot_frames == sent == sum(c["received"] for c in summary["sources"].values())
    closed = summary["rejected"].get("tcp_connection_evicted", 0) + summary["rejected"].get("tcp_connection_idle", 0)
    assert closed >= IDLE - 10 * SHARE  # at least those past their address's share; the rest timed out or made room
    assert summary["conflicting_senders"] == {}
    print(f"robot {robot_frames}/{sent} frames; {len(churned)} of {CHURN} churned; connections {summary['rejected']}")


def test_senders_claiming_one_source_are_reported_and_every_frame_keeps_its_sender(tmp_path):
    """Two UDP simulators and a TCP one on one recorder: a warning per new sender as it happens, an
    event per source and sender, the conflict in the summary; each sender's frames can be told apart."""
    recorder = RecorderProcess(tmp_path)
    runs = [simulate(recorder.addresses[t], t, 3.0) for t in ("udp", "udp", "tcp")]
    sent = [sent_by(run) for run in runs]
    time.sleep(0.3)
    paths, stderr = recorder.stop()

    live = [line for line in stderr.splitlines() if "two senders claim one source" in line]
    # One line per sender seen beside another on some source: two, or three when they started so close
    # together that each was first on a different source.
    assert 2 <= len(live) <= 3 and all(line.startswith("warning: ") for line in live), stderr
    events = [s for m in decode_topics(salvage(paths[0]), (TOPIC_EVENTS,))[TOPIC_EVENTS] for s in m.status]
    claims = Counter(s.name for s in events if s.name.endswith("/second_sender"))
    assert claims == {f"recorder/{s.name}/second_sender": 2 for s in SOURCES.values()}
    conflicts = describe(paths[0])["end"]["summary"]["conflicting_senders"]
    assert set(conflicts) == {s.name for s in SOURCES.values()}
    assert all(
        len(senders) == 3 and sum(s.startswith("tcp://127.0.0.1:") for s in senders) == 1 for senders in conflicts.values()
    )
    assert sum("came from 3 senders at once" in line for line in stderr.splitlines()) == len(SOURCES)
    # Nothing lost: each sender's frames are all kept, accepted or refused as duplicates, under its address.
    assert sorted(senders_of(paths[0]).values()) == sorted(sent)


def test_a_robot_that_reconnects_is_not_a_second_sender(tmp_path):
    """Over TCP the robot's new connection comes from a new port; its old one has closed, so it takes over."""
    recorder = RecorderProcess(tmp_path)
    for _ in range(2):
        sent_by(simulate(recorder.addresses["tcp"], "tcp", 0.5))
    time.sleep(0.3)
    paths, stderr = recorder.stop()
    assert "two senders" not in stderr and describe(paths[0])["end"]["summary"]["conflicting_senders"] == {}
    assert len(senders_of(paths[0])) == 2


def test_a_robot_that_reconnects_while_the_recorder_is_behind_is_not_a_second_sender(tmp_path):
    """The recorder stopped (SIGSTOP: a busy machine) while the robot's first connection sends, closes and its
    second one connects and sends: when the recorder runs again, both are waiting in one wake-up; the first's close
    is read with its last bytes, before the second is, so the second takes over alone."""
    recorder = RecorderProcess(tmp_path)
    recorder.process.send_signal(signal.SIGSTOP)
    try:
        sent = [sent_by(simulate(recorder.addresses["tcp"], "tcp", 0.5)) for _ in range(2)]
    finally:
        recorder.process.send_signal(signal.SIGCONT)
    time.sleep(0.5)
    paths, stderr = recorder.stop()
    assert "two senders" not in stderr and describe(paths[0])["end"]["summary"]["conflicting_senders"] == {}
    assert sorted(senders_of(paths[0]).values()) == sorted(sent)


def test_allow_admits_only_the_listed_robots(tmp_path):
    recorder = RecorderProcess(tmp_path, "--allow", "127.0.0.2")
    udp, tcp = recorder.addresses["udp"], recorder.addresses["tcp"]
    for host in ("127.0.0.2", "127.0.0.1"):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind((host, 0))
            for k in range(5):
                sock.sendto(encode(1, k, time.time_ns(), (74_000, 56_635)), udp)
    stranger = connect_from("127.0.0.1", tcp)
    assert closed_by_peer(stranger, 5.0)
    stranger.close()
    with connect_from("127.0.0.2", tcp) as robot:
        robot.sendall(b"".join(encode(2, k, time.time_ns(), (74_000, 56_635)) for k in range(3)))
    time.sleep(0.3)
    paths, _ = recorder.stop()

    summary = describe(paths[0])["end"]["summary"]
    assert summary["rejected"] == {"not_allowed": 5 + 1}  # five datagrams, one connection
    assert (summary["sources"]["anchor1"]["received"], summary["sources"]["anchor2"]["received"]) == (5, 3)
    assert len(raw_frames(paths[0])) == 8
    assert {s.split(":")[0] for s in senders_of(paths[0])} == {"127.0.0.2", "127.0.0.1"}  # the refused ones kept too

    run = subprocess.run(
        [str(BIN / "recorder"), "record", "--out", str(tmp_path / "none"), "--allow", "robot1", "--duration", "1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 2 and "'--allow'" in run.stderr and "Traceback" not in run.stderr
    assert not (tmp_path / "none").exists()


def test_a_busy_port_is_named_and_leaves_no_log(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp, socket.socket(socket.AF_INET, socket.SOCK_STREAM) as tcp:
        udp.bind(("127.0.0.1", 0))
        tcp.bind(("127.0.0.1", 0))
        tcp.listen()
        for transport, ports in (
            ("udp", ["--udp-port", str(udp.getsockname()[1])]),
            ("tcp", ["--udp-port", "0", "--tcp-port", str(tcp.getsockname()[1])]),
        ):
            out = tmp_path / transport
            run = subprocess.run(
                [str(BIN / "recorder"), "record", "--out", str(out), *ports, "--duration", "1", "--no-status"],
                capture_output=True,
                text=True,
                timeout=60,
            )
            port = ports[-1]
            assert run.returncode == 1 and "Traceback" not in run.stderr, run.stderr
            assert run.stderr.strip().splitlines() == [
                f"Error: cannot listen on {transport}://127.0.0.1:{port}: address already in use"
            ]
            assert not out.exists()


def test_a_version_1_log_without_senders_is_still_read(tmp_path):
    """Logs written before RawFrame had a sender carry their own definition; the reader reads them as before."""
    name = "cablesquad_msgs/msg/RawFrame"
    old = SCHEMAS[name].replace("string sender\n", "")
    assert old != SCHEMAS[name]
    path = tmp_path / "v1.mcap"
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2")
        channel = writer.register_channel(TOPIC_RAW, "cdr", writer.register_schema(name, "ros2msg", old.encode()))
        frame = encode(1, 0, 5, (74_000, 56_635))
        message = {"receive_stamp": {"sec": 1, "nanosec": 0}, "transport": "udp", "reason": "", "data": frame}
        writer.add_message(channel, 10**9, serialize_dynamic(name, old)[name](message), 10**9)
        writer.add_metadata(METADATA_RUN, {"log_format": "1"})
        writer.finish()
    assert raw_frames(path) == [(10**9, frame)]
    assert str(describe(path)["run"]["log_format"]) == "1"
