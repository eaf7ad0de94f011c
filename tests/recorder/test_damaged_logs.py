"""Damaged logs and files that are no log: a flipped byte inside a chunk costs that chunk only, and
every command says exactly what was lost; a file that is no MCAP gets one clear line from each."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from kinematics.paper import published_trajectory
from kinematics.robot import Robot
from recorder.log_format import JOINT_NAMES, TOPIC_JOINTS, TOPIC_REFERENCE, pose_message, stamp
from recorder.mcap_log import LogWriter, run_metadata
from recorder.reader import read_log
from recorder.salvage import MAGIC, NotMcap, salvage
from testkit.quick_model import champion_registry
from tests.conftest import PAPER_YAML
from tests.pipeline.helpers import write_recipe

BIN = Path(sys.executable).parent
SAMPLES, PER_CHUNK = 100, 20  # 10 Hz: five chunks of 2 s, each of 20 joint states and 20 reference poses
START_NS = 1_800_000_000_000_000_000
LOST_LINE = "1 of 5 chunks unreadable (CRC mismatch): 40 messages lost, logged 2.000-3.900 s after the log's first message"


def command(*args, limit_bytes: int | None = None) -> subprocess.CompletedProcess:
    """A console command as a user runs it, optionally with a file-size limit (a disk that fills up)."""

    def limited() -> None:
        if limit_bytes is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return subprocess.run(
        [str(BIN / args[0]), *map(str, args[1:])], capture_output=True, text=True, timeout=120, preexec_fn=limited
    )


def write_log(path: Path) -> Path:
    """The published trajectory at the nominal configuration as a log of five chunks (one per flush)."""
    robot = Robot.from_yaml(PAPER_YAML)
    poses = published_trajectory(SAMPLES)
    config = robot.nominal_configuration()
    q = np.column_stack([robot.inverse(poses, config), np.tile(config, (SAMPLES, 1))])
    writer = LogWriter(path, PAPER_YAML.read_bytes(), run_metadata(robot_config_hash=robot.content_hash), START_NS)
    for k, (row, pose) in enumerate(zip(q, poses)):
        t = START_NS + k * 100_000_000
        joints = {"name": list(JOINT_NAMES), "position": row.tolist(), "velocity": [], "effort": []}
        writer.write(TOPIC_JOINTS, {"header": {"stamp": stamp(t), "frame_id": "test"}, **joints}, t, t)
        writer.write(TOPIC_REFERENCE, pose_message(t, "tracker", *pose.tolist()), t, t)
        if k % PER_CHUNK == PER_CHUNK - 1:
            writer.flush()
    writer.close(run_metadata())
    return path


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    """A good log and a copy with one byte flipped in the middle of its second chunk's compressed data."""
    folder = tmp_path_factory.mktemp("damaged-logs")
    good = write_log(folder / "good.mcap")
    with open(good, "rb") as stream:
        chunks = make_reader(stream).get_summary().chunk_indexes
    assert len(chunks) == 5
    data = bytearray(good.read_bytes())
    data[chunks[1].chunk_start_offset + chunks[1].chunk_length // 2] ^= 0x40
    flipped = folder / "flipped.mcap"
    flipped.write_bytes(bytes(data))
    return {"good": good, "flipped": flipped}


@pytest.fixture(scope="module")
def registry(tmp_path_factory) -> Path:
    """A registry whose champion is a small network trained in seconds: replay must get as far as reading the log."""
    return champion_registry(tmp_path_factory.mktemp("damaged-models") / "models", Robot.from_yaml(PAPER_YAML))


def test_a_byte_flipped_anywhere_is_found_and_never_alters_a_message(logs, tmp_path):
    """Every 101st byte of the good log flipped in turn: what is read is exactly as written, and any loss is reported."""
    good = logs["good"].read_bytes()
    written = salvage(logs["good"])
    original = {(m.channel_id, m.log_time, m.data) for m in written.messages}
    damaged = tmp_path / "flipped.mcap"
    for position in range(0, len(good), 101):
        data = bytearray(good)
        data[position] ^= 0x10
        damaged.write_bytes(bytes(data))
        try:
            found = salvage(damaged)
        except NotMcap:
            assert position < len(MAGIC)
            continue
        kept = {(m.channel_id, m.log_time, m.data) for m in found.messages}
        assert kept <= original, position
        lost = len(original) - len(kept)
        assert found.damage() or not lost, position
        if found.complete:
            assert found.lost_messages == lost if found.lost_chunks else not lost, position
        assert (found.metadata, found.channels, found.attachments) == (
            written.metadata,
            written.channels,
            written.attachments,
        ) or found.damage()


def test_info_of_a_flipped_byte_names_the_lost_chunk_with_exact_counts(logs):
    shown = command("recorder", "info", logs["flipped"])
    assert shown.returncode == 0, shown.stderr
    assert f"damaged: {LOST_LINE}" in " ".join(shown.stdout.split())
    described = json.loads(command("recorder", "info", "--json", logs["flipped"]).stdout)
    assert (described["intact"], described["chunks"], described["messages"], described["messages_lost"]) == (False, 5, 160, 40)
    lost = described["lost_chunks"]
    assert [(c["start_ns"] - START_NS, c["end_ns"] - START_NS, c["messages"]) for c in lost] == [
        (2_000_000_000, 3_900_000_000, 40)
    ]
    assert command("recorder", "info", logs["good"]).stdout.split("\n")[0].endswith("9.9 s, complete")


def test_recover_keeps_every_intact_chunk_and_says_exactly_what_it_lost(logs, tmp_path):
    elsewhere = tmp_path / "other-disk"
    elsewhere.mkdir()
    recovered = command("recorder", "recover", logs["flipped"], "--out", elsewhere)
    assert recovered.returncode == 0, recovered.stderr
    assert recovered.stderr.strip().endswith(f"{LOST_LINE}; 160 messages kept, 40 lost")
    out = elsewhere / "flipped.recovered.mcap"
    streams = read_log(out)
    assert len(streams.reference_times) == 80 and not streams.damaged
    assert not {(t - START_NS) // 1_000_000_000 for t in streams.reference_times} & {2, 3}
    intact = command("recorder", "recover", logs["good"], "--out", tmp_path / "good.mcap")
    assert intact.stderr.strip() == f"{logs['good']}: complete; 200 messages kept, none lost"


def test_a_recover_that_runs_out_of_disk_leaves_nothing_and_the_next_try_works(logs, tmp_path):
    out = tmp_path / "recovered.mcap"
    failed = command("recorder", "recover", logs["flipped"], "--out", out, limit_bytes=4000)
    assert failed.returncode == 1
    assert failed.stderr.strip() == f"Error: cannot write {out}: File too large; nothing was written"
    assert os.listdir(tmp_path) == []
    again = command("recorder", "recover", logs["flipped"], "--out", out)
    assert again.returncode == 0, again.stderr
    assert len(read_log(out).reference_times) == 80


def test_replay_and_dataset_build_read_a_damaged_log_as_far_as_intact_with_the_counts(logs, registry, tmp_path):
    replayed = command(
        "replay", "run", logs["flipped"], "--registry", registry, "--out", tmp_path / "replay", "--residual-tol-mm", "1e-6"
    )
    assert replayed.returncode == 0, replayed.stderr
    assert LOST_LINE in " ".join(replayed.stderr.split())
    summary = json.loads((tmp_path / "replay" / "summary.json").read_text())
    assert any(LOST_LINE in w and "160 messages read" in w for w in summary["warnings"])
    assert summary["samples"] == 80

    store = tmp_path / "store"
    built = command(
        "pipeline", "build-dataset", write_recipe(tmp_path), "--log", logs["flipped"], "--no-synthetic", "--store", store
    )
    assert built.returncode == 0, built.stderr
    assert f"warning: {logs['flipped']}: {LOST_LINE}; 160 messages read; its intact part was used" in " ".join(
        built.stderr.split()
    )
    manifest = json.loads(next(store.glob("*/manifest.json")).read_text())
    assert manifest["rows"] == 80 and LOST_LINE in manifest["inputs"][0]["damaged"]


NO_MCAP = {
    "empty": (b"", "the file is empty"),
    "8-bytes": (b"\x13\x37" * 4, "it does not start with the MCAP magic bytes"),
    "random": (np.random.default_rng(7).bytes(4096), "it does not start with the MCAP magic bytes"),
}


def refused_alike(runs: dict[str, subprocess.CompletedProcess], line: str) -> None:
    """Each command exits 1 with `line` as its last line of output, no traceback, no hint at the robot config."""
    for name, run in runs.items():
        assert (run.returncode, run.stderr.strip().splitlines()[-1:]) == (1, [line]), f"{name}: {run.stderr}"
        assert "Traceback" not in run.stderr and "robot config" not in run.stderr, name


@pytest.mark.parametrize("kind", NO_MCAP)
def test_a_file_that_is_no_mcap_gets_one_clear_line_from_info_and_recover(tmp_path, kind):
    content, why = NO_MCAP[kind]
    path = tmp_path / "log.mcap"
    path.write_bytes(content)
    refused_alike(
        {"info": command("recorder", "info", path), "recover": command("recorder", "recover", path)},
        f"Error: {path} is not an MCAP log ({why})",
    )
    assert os.listdir(tmp_path) == ["log.mcap"] and path.read_bytes() == content


def test_replay_and_dataset_build_refuse_a_file_that_is_no_mcap_with_the_same_line(tmp_path, registry):
    content, why = NO_MCAP["8-bytes"]
    path = tmp_path / "log.mcap"
    path.write_bytes(content)
    runs = {
        "replay": command("replay", "run", path, "--registry", registry, "--out", tmp_path / "replay"),
        "build": command(
            "pipeline", "build-dataset", write_recipe(tmp_path), "--log", path, "--no-synthetic", "--store", tmp_path / "s"
        ),
    }
    refused_alike(runs, f"Error: {path} is not an MCAP log ({why})")
    assert not (tmp_path / "replay").exists() and path.read_bytes() == content
