"""The console commands, run as a user runs them: real subprocesses."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent  # the console scripts installed beside this interpreter


def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / args[0]), *args[1:]], capture_output=True, text=True, timeout=120, cwd=cwd)


@pytest.mark.parametrize("command", ["kinematics", "recorder", "pipeline", "training", "replay"])
def test_every_console_command_explains_itself(command):
    result = run(command, "--help")
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"Usage: {command}")


def _subcommands() -> list[tuple[str, str]]:
    from kinematics.cli import main as kinematics
    from pipeline.cli import main as pipeline
    from recorder.cli import main as recorder
    from replay.cli import main as replay
    from training.cli import main as training

    groups = {"kinematics": kinematics, "recorder": recorder, "pipeline": pipeline, "training": training, "replay": replay}
    return [(name, sub) for name, group in groups.items() for sub in group.commands]


@pytest.mark.parametrize("command, sub", _subcommands())
def test_every_subcommand_explains_itself(command, sub):
    result = run(command, sub, "--help")
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"Usage: {command} {sub}") and len(result.stdout.splitlines()) > 3


def test_demo_solves_the_published_trajectory():
    result = run("kinematics", "demo", "--points", "20")
    assert result.returncode == 0, result.stderr
    refined = re.search(r"refinement: (\d+)/20 converged, max error (\S+) m, (\S+) rad", result.stdout)
    assert refined, result.stdout
    assert int(refined.group(1)) == 20
    assert float(refined.group(2)) < 1e-9 and float(refined.group(3)) < 1e-9
    baseline = re.search(r"baseline\s*: (\d+)/20 converged", result.stdout)
    assert baseline and 0 < int(baseline.group(1)) <= 20


def test_demo_refuses_a_robot_without_a_nominal_configuration(tmp_path):
    source = Path(__file__).resolve().parent.parent / "configs" / "robot" / "paper-table3.yaml"
    text = source.read_text()
    path = tmp_path / "no-nominal.yaml"
    path.write_text(text[: text.index("nominal:")])
    result = run("kinematics", "demo", "--robot", str(path))
    assert result.returncode == 1
    assert "has no nominal configuration" in result.stderr
    assert "Traceback" not in result.stderr


def test_a_packaged_config_is_named_and_an_unknown_name_lists_the_packaged_ones(tmp_path):
    checked = run("kinematics", "check", "paper-table3", cwd=tmp_path)
    assert checked.returncode == 0 and "robot paper-table3" in checked.stdout, checked.stderr
    unknown = run("kinematics", "check", "paper-table4", cwd=tmp_path)
    assert unknown.returncode == 1 and "Traceback" not in unknown.stderr
    assert unknown.stderr.strip().splitlines() == [
        "Error: paper-table4: no such file, nor a packaged robot config (packaged: paper-table3)"
    ]
    recipe = run("pipeline", "build-dataset", "nightly", cwd=tmp_path)
    assert recipe.returncode == 1
    assert "nor a packaged dataset config (packaged: demo, envelope, paper, paper-wide)" in recipe.stderr


def test_defaults_live_under_the_data_home_whatever_the_folder(tmp_path, data_home):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    done = run("recorder", "record", "--duration", "0.5", "--udp-port", "0", "--robot", "paper-table3", cwd=elsewhere)
    assert done.returncode == 0, done.stderr
    assert [Path(p).parent for p in re.findall(r"^wrote (\S+) ", done.stdout, re.M)] == [data_home / "logs"]
    assert list(elsewhere.iterdir()) == []
    listed = run("training", "list", cwd=elsewhere)
    assert listed.returncode == 0 and f"nomodelsin{data_home / 'models'}" in "".join(listed.stderr.split())  # rich wraps at 80
    assert "$CABLESQUAD_HOME/models" in run("training", "list", "--help").stdout
