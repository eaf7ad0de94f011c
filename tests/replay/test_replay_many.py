"""`replay run` over several logs as a batch job: each log into its own subfolder, a bad one skipped with a warning
naming it (or, with --strict, fatal with nothing written), a table of all at the end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from kinematics.robot import Robot
from testkit.quick_model import champion_registry
from tests.conftest import PAPER_YAML
from tests.recorder.test_damaged_logs import write_log

BIN = Path(sys.executable).parent
OUTPUTS = ["errors.png", "estimates.mcap", "replay.rrd", "samples.parquet", "summary.json"]


def table_rows(text: str) -> list[list[str]]:
    """The cells of each row of a printed table that names a log."""
    return [[cell.strip() for cell in line.strip("│ ").split("│")] for line in text.splitlines() if ".mcap" in line]


def replay(*args) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "replay"), *map(str, args)], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def registry(tmp_path_factory) -> Path:
    """A registry whose champion is a small network trained in seconds."""
    return champion_registry(tmp_path_factory.mktemp("many-models") / "models", Robot.from_yaml(PAPER_YAML))


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    """A folder of two good logs of 100 samples and, between them in name order, a file that is no MCAP."""
    folder = tmp_path_factory.mktemp("many-logs")
    write_log(folder / "a_first.mcap")
    (folder / "b_broken.mcap").write_bytes(b"not a log at all")
    write_log(folder / "c_second.mcap")
    return folder


def test_a_folder_is_replayed_log_by_log_and_a_bad_log_is_skipped_by_name(registry, logs, tmp_path):
    out = tmp_path / "batch"
    done = replay("run", logs, "--registry", registry, "--out", out)
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == ["a_first", "c_second"]
    for name in ("a_first", "c_second"):
        assert sorted(p.name for p in (out / name).iterdir()) == OUTPUTS
        summary = json.loads((out / name / "summary.json").read_text())
        assert summary["samples"] == 100 and summary["log"] == str(logs / f"{name}.mcap")
    assert f"warning: skipped {logs / 'b_broken.mcap'}: " in done.stderr and "is not an MCAP log" in done.stderr
    rows = {cells[0]: cells[1:] for cells in table_rows(done.stdout)}
    assert rows["b_broken.mcap"][0] == "skipped"
    converged = json.loads((out / "a_first" / "summary.json").read_text())["cascade_convergence"]
    assert rows["a_first.mcap"][:2] == ["100", f"{converged:.2%}"] and rows["c_second.mcap"][0] == "100"


def test_strict_makes_a_bad_log_fatal_and_writes_nothing(registry, logs, tmp_path):
    out = tmp_path / "batch"
    done = replay(
        "run",
        logs / "a_first.mcap",
        logs / "b_broken.mcap",
        logs / "c_second.mcap",
        "--strict",
        "--out",
        out,
        "--registry",
        registry,
    )
    assert done.returncode == 1
    assert done.stderr.strip().splitlines()[-1].startswith(f"Error: {logs / 'b_broken.mcap'} is not an MCAP log")
    assert "(--strict: no replay written)" in done.stderr and "Traceback" not in done.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_batch_where_no_log_replays_fails(registry, logs, tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "x.mcap").write_bytes(b"")
    (bad / "y.mcap").write_bytes(b"junk")
    done = replay("run", bad, "--out", tmp_path / "out", "--registry", registry)
    assert done.returncode == 1 and done.stderr.strip().splitlines()[-1] == "Error: none of the 2 logs could be replayed"
    assert done.stderr.count("warning: skipped") == 2 and not (tmp_path / "out").exists()


def test_workers_replay_logs_at_once_into_the_same_folders_and_still_skip_a_bad_log(registry, logs, tmp_path):
    out = tmp_path / "batch"
    done = replay("run", logs, "--workers", "2", "--registry", registry, "--out", out)
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == ["a_first", "c_second"]
    for name in ("a_first", "c_second"):
        assert sorted(p.name for p in (out / name).iterdir()) == OUTPUTS
        assert json.loads((out / name / "summary.json").read_text())["samples"] == 100
    assert f"warning: skipped {logs / 'b_broken.mcap'}: " in done.stderr
    assert [cells[:2] for cells in table_rows(done.stdout)] == [
        ["a_first.mcap", "100"],
        ["b_broken.mcap", "skipped"],
        ["c_second.mcap", "100"],
    ]
