"""Sequence bookkeeping and calibration of the ingest step."""

from __future__ import annotations

import itertools

import pytest

from kinematics.robot_config import load_robot_config
from recorder.calibration import Calibration
from recorder.ingest import CLOCK_JUMP_NS, SEQUENCE_WINDOW, SILENCE_NS, Ingest, SourceStats
from recorder.log_format import TOPIC_EVENTS, TOPIC_JOINTS, TOPIC_RAW, TOPIC_REFERENCE, TOPIC_REJECTED
from recorder.wire import encode
from tests.conftest import PAPER_YAML


def book(sequences):
    stats = SourceStats()
    accepted = [stats.accept(s) for s in sequences]
    return stats, accepted


def test_loss_reordering_duplicates_and_jumps_are_counted():
    stats, accepted = book([0, 1, 2, 5, 3, 3, 6, 9])
    assert accepted == [True, True, True, True, True, False, True, True]
    assert (stats.received, stats.duplicates, stats.reordered) == (7, 1, 1)
    assert stats.lost == 3  # 4, 7 and 8 never came
    stats, _ = book([0, 1, 2, 1_000_000, 1_000_001])
    assert stats.jumps == 1 and stats.lost == 0


def test_memory_stays_bounded_on_a_long_lossy_run():
    stats = SourceStats()
    for s in range(0, 50 * SEQUENCE_WINDOW, 2):  # every other frame lost
        stats.accept(s)
    assert stats.lost == 50 * SEQUENCE_WINDOW // 2 - 1
    assert len(stats.missing) <= SEQUENCE_WINDOW and len(stats.skipped) <= SEQUENCE_WINDOW


def test_memory_stays_bounded_when_a_sender_hops_back_and_forth():
    """A hostile sender alternating jumps back with steps forward just inside the window: what
    each epoch skipped is let go at the next jump, so the bookkeeping stays within two windows."""
    stats = SourceStats()
    base = 10**9
    for k in range(2000):
        stats.accept(base - k * (SEQUENCE_WINDOW + 10))
        stats.accept(base - k * (SEQUENCE_WINDOW + 10) + SEQUENCE_WINDOW - 1)
    assert len(stats.skipped) <= 2 * SEQUENCE_WINDOW and len(stats.missing) <= 2 * SEQUENCE_WINDOW
    assert stats.jumps == 2000 - 1 and stats.lost == 2000 * (SEQUENCE_WINDOW - 2)


MS = 1_000_000


def anchor_run(ingest: Ingest, first: int, count: int, receive_ns: int, source_ns: int) -> list[tuple]:
    """`count` anchor-1 frames 10 ms apart, each received 1 ms after its source stamp would say."""
    records = []
    for k in range(count):
        frame = encode(1, first + k, source_ns + k * 10 * MS, (74_000, 56_635))
        records += ingest.datagram(frame, receive_ns + k * 10 * MS + MS, "udp")
    return records


def stamps_and_events(records: list[tuple]) -> tuple[list[int], list[dict]]:
    joints = [r[3] for r in records if r[0] == TOPIC_JOINTS]
    return joints, [r[1]["status"][0] for r in records if r[0] == TOPIC_EVENTS]


def test_a_source_that_goes_away_and_comes_back_is_an_event():
    ingest = Ingest(Calibration(load_robot_config(PAPER_YAML)))
    epoch = 1_000 * 10**9
    before = anchor_run(ingest, 0, 100, epoch, 0)
    quiet = 2_500 * MS
    after = anchor_run(ingest, 100 + 250, 50, epoch + 1_000 * MS + quiet, 1_000 * MS + quiet)
    assert stamps_and_events(before)[1] == []
    _stamps, events = stamps_and_events(after)
    assert [e["name"] for e in events] == ["recorder/anchor1/silence"]
    values = {v["key"]: v["value"] for v in events[0]["values"]}
    assert float(values["silent_s"]) == pytest.approx((quiet + 10 * MS) / 1e9)  # last frame to first frame back
    assert values["sequence"] == "350"
    counts = ingest.summary()["sources"]["anchor1"]
    assert (counts["silences"], counts["silent_s"], counts["lost"]) == (1, round((quiet + 10 * MS) / 1e9, 3), 250)
    assert quiet > SILENCE_NS


def test_a_source_restarting_its_sequence_after_a_silence_is_not_taken_for_duplicates():
    ingest = Ingest(Calibration(load_robot_config(PAPER_YAML)))
    epoch = 1_000 * 10**9
    anchor_run(ingest, 0, 100, epoch, 0)
    again = anchor_run(ingest, 0, 100, epoch + 3_000 * MS, 3_000 * MS)  # the sender process was restarted
    assert sum(r[0] == TOPIC_JOINTS for r in again) == 100
    counts = ingest.summary()["sources"]["anchor1"]
    assert (counts["received"], counts["duplicates"], counts["sequence_jumps"], counts["silences"]) == (200, 0, 1, 1)
    assert ingest.datagram(encode(1, 50, 3_500 * MS, (1, 2)), epoch + 3_995 * MS, "udp")[0][1]["reason"] == "duplicate"


def test_a_slow_source_is_not_taken_for_one_that_went_away():
    """A source configured at 0.4 Hz: its 2.5 s intervals are its rhythm, not silences; a pause
    of ten of them is."""
    ingest = Ingest(Calibration(load_robot_config(PAPER_YAML)))
    epoch, period = 1_000 * 10**9, 2_500 * MS
    records = []
    for k in range(40):
        records += ingest.datagram(encode(5, k, k * period, (33_000_000,)), epoch + k * period, "udp")
    records += ingest.datagram(encode(5, 40, 39 * period + 30 * period, (33_000_000,)), epoch + 69 * period, "udp")
    assert [e["name"] for e in stamps_and_events(records)[1]] == ["recorder/inclinometer_alpha/silence"]


@pytest.mark.parametrize("jump_s", [-5.0, 3.0, -1.5])
def test_a_jumping_sender_clock_is_flagged_and_the_timeline_stays_on_the_receive_clock(jump_s):
    """Stamps are the source time moved onto the receive clock; after the source clock jumps
    (either way, by more than CLOCK_JUMP_NS) they must keep following the receive clock."""
    ingest = Ingest(Calibration(load_robot_config(PAPER_YAML)))
    epoch = 1_000 * 10**9
    jump = int(jump_s * 1e9)
    records = anchor_run(ingest, 0, 100, epoch, 0) + anchor_run(ingest, 100, 100, epoch + 1_000 * MS, 1_000 * MS + jump)
    stamps, events = stamps_and_events(records)
    assert [e["name"] for e in events] == ["recorder/anchor1/clock_jump"]
    assert {v["key"]: v["value"] for v in events[0]["values"]}["jump_s"] == f"{jump_s:+.3f}"
    receive = [r[2] for r in records if r[0] == TOPIC_JOINTS]
    assert max(abs(r - s) for r, s in zip(receive, stamps)) == 0  # every frame here arrives with the least delay
    assert all(b > a for a, b in itertools.pairwise(stamps))
    assert ingest.summary()["sources"]["anchor1"]["clock_jumps"] == 1
    assert abs(jump) > CLOCK_JUMP_NS


def test_network_jitter_below_the_jump_threshold_is_not_a_jump():
    ingest = Ingest(Calibration(load_robot_config(PAPER_YAML)))
    epoch = 1_000 * 10**9
    records = []
    for k in range(300):
        delay = (k * 7919) % 400 * MS  # up to 0.4 s late, as on a congested radio link
        records += ingest.datagram(encode(1, k, k * 10 * MS, (1, 2)), epoch + k * 10 * MS + delay, "udp")
    assert stamps_and_events(records)[1] == []
    assert ingest.summary()["sources"]["anchor1"]["clock_jumps"] == 0


def test_frames_become_calibrated_messages():
    config = load_robot_config(PAPER_YAML)
    ingest = Ingest(Calibration(config))
    records = ingest.datagram(encode(2, 0, 5_000, (74_000, 56_635)), 9_000, "udp")
    assert [r[0] for r in records] == [TOPIC_RAW, TOPIC_JOINTS]
    joints = records[1][1]
    assert joints["name"] == ["l2", "u2"]
    assert joints["position"] == pytest.approx([0.56635, 0.74], abs=1e-12)
    assert records[1][3] == 5_000 + 4_000  # source time moved onto the receive clock
    pose = ingest.datagram(encode(7, 0, 5_000, (0.1, 0.2, 0.5)), 9_000, "udp")[1]
    assert pose[0] == TOPIC_REFERENCE and pose[1]["pose"]["orientation"]["z"] == pytest.approx(0.2474039593)
    again = ingest.datagram(encode(2, 0, 5_000, (74_000, 56_635)), 9_100, "udp")
    assert [r[0] for r in again] == [TOPIC_REJECTED] and again[0][1]["reason"] == "duplicate"
    assert ingest.datagram(b"\x00" * 10, 9_200, "udp")[0][1]["reason"] == "truncated"
    assert ingest.summary()["rejected"] == {"duplicate": 1, "truncated": 1}
