"""Sequence bookkeeping and calibration of the ingest step."""

from __future__ import annotations

import pytest

from kinematics.robot_config import load_robot_config
from recorder.calibration import Calibration
from recorder.ingest import SEQUENCE_WINDOW, Ingest, SourceStats
from recorder.log_format import TOPIC_JOINTS, TOPIC_RAW, TOPIC_REFERENCE, TOPIC_REJECTED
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
    assert len(stats.missing) <= SEQUENCE_WINDOW and len(stats.gaps) <= SEQUENCE_WINDOW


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
