"""`recorder info` over several logs and a folder, and rates that do not depend on where a log ends: a log and a
truncated copy of it give each source the same rate."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from kinematics.robot import Robot
from recorder import info as recorder_info
from recorder.indexed import open_indexed
from recorder.info import describe
from recorder.log_format import TOPIC_JOINTS, stamp
from recorder.mcap_log import LogWriter, run_metadata
from recorder.salvage import MAGIC, salvage
from tests.conftest import PAPER_YAML

BIN = Path(sys.executable).parent
START_NS = 1_800_000_000_000_000_000


def recorder(*args) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "recorder"), *map(str, args)], capture_output=True, text=True, timeout=120)


def write_log(path: Path) -> Path:
    """10 s of anchor1 at 100 Hz and, for its first 3 s only, inclinometer_alpha at 10 Hz; one chunk a second."""
    robot = Robot.from_yaml(PAPER_YAML)
    writer = LogWriter(path, PAPER_YAML.read_bytes(), run_metadata(robot_config_hash=robot.content_hash), START_NS)
    for k in range(1000):
        t = START_NS + k * 10_000_000
        writer.write(TOPIC_JOINTS, joint_state(t, "anchor1", ["l1", "u1"]), t, t)
        if k % 10 == 0 and k < 300:
            writer.write(TOPIC_JOINTS, joint_state(t, "inclinometer_alpha", ["alpha"]), t, t)
        if k % 100 == 99:
            writer.flush()
    writer.close(run_metadata())
    return path


def joint_state(t: int, source: str, names: list[str]) -> dict:
    return {
        "header": {"stamp": stamp(t), "frame_id": source},
        "name": names,
        "position": [0.5] * len(names),
        "velocity": [],
        "effort": [],
    }


def truncated(log: Path, share: float) -> Path:
    """A copy of `log` cut after `share` of its bytes, as a crash leaves a log."""
    data = log.read_bytes()
    copy = log.with_name(f"{log.stem}_cut.mcap")
    copy.write_bytes(data[: int(len(data) * share)])
    return copy


def test_a_log_and_a_truncated_copy_give_each_source_and_topic_the_same_rate(tmp_path):
    log = write_log(tmp_path / "run.mcap")
    full, cut = describe(log), describe(truncated(log, 0.6))
    assert not cut["complete"] and cut["messages"] < full["messages"]
    for described in (full, cut):
        joints = described["topics"][TOPIC_JOINTS]
        assert joints["sources"] == {
            "anchor1": {"messages": joints["sources"]["anchor1"]["messages"], "rate_hz": 100.0},
            "inclinometer_alpha": {"messages": 30, "rate_hz": 10.0},
        }
        assert joints["rate_hz"] == 110.0


def test_info_describes_each_log_and_reports_an_unreadable_one_by_name(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    first, second = write_log(logs / "run_a_0.mcap"), truncated(write_log(logs / "run_b_0.mcap"), 0.5)
    (logs / "run_b_0.mcap").unlink()  # only the truncated copy stays
    junk = logs / "run_c_0.mcap"
    junk.write_bytes(b"junk")
    shown = recorder("info", first, junk, second)
    assert shown.returncode == 1
    assert shown.stderr.strip() == f"Error: {junk} is not an MCAP log (it does not start with the MCAP magic bytes)"
    headers = [line for line in shown.stdout.splitlines() if line.startswith(str(logs))]
    assert [line.split(":")[0] for line in headers] == [str(first), str(second)]
    assert headers[0].endswith("9.99 s, complete") and "damaged" in headers[1]
    listed = recorder("info", "--json", logs)
    assert listed.returncode == 1 and "run_c_0.mcap" in listed.stderr
    assert [d["path"] for d in json.loads(listed.stdout)] == [str(first), str(second)]
    one = recorder("info", "--json", first)
    assert one.returncode == 0 and json.loads(one.stdout)["path"] == str(first)


def without_summary_crc(log: Path) -> Path:
    """A copy of `log` whose footer carries no summary CRC (0, allowed by MCAP): it cannot prove itself intact at
    little cost, so it is salvaged, record by record."""
    data = bytearray(log.read_bytes())
    data[-len(MAGIC) - 4 : -len(MAGIC)] = bytes(4)
    copy = log.with_name(f"{log.stem}_nocrc.mcap")
    copy.write_bytes(bytes(data))
    return copy


def test_an_intact_log_is_described_through_its_index_as_salvage_describes_it(tmp_path, monkeypatch):
    log = write_log(tmp_path / "run.mcap")
    salvaged = without_summary_crc(log)
    assert open_indexed(salvaged) is None and salvage(salvaged).intact
    by_salvage = describe(salvaged)
    cut = describe(truncated(log, 0.6))
    assert cut["state"].startswith("damaged") and not cut["intact"]

    def refused(path):
        raise AssertionError(f"{path} was salvaged")

    monkeypatch.setattr(recorder_info, "salvage", refused)
    by_index = describe(log)
    assert by_index == by_salvage | {"path": str(log)}
    assert by_index["messages"] == 1030 and by_index["chunks"] == 10 and by_index["duration_s"] == 9.99
