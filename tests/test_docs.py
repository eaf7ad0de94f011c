"""The Python examples in the docs run as written (a log example gets a freshly recorded log)."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = [(path.name, block) for path in sorted((ROOT / "docs").glob("*.md"))
            for block in re.findall(r"```python\n(.*?)```", path.read_text(), re.S)]


@pytest.fixture(scope="module")
def recorded_log(tmp_path_factory):
    from kinematics.robot import Robot
    from recorder.simulate import CLEAN, DEFAULT_RATES, make_truth, schedule
    from tests.conftest import PAPER_YAML
    from tests.recorder.helpers import record

    robot = Robot.from_yaml(PAPER_YAML)
    frames = schedule(robot, make_truth(robot, "line", 1.0, 0), CLEAN, DEFAULT_RATES, 0, time.time_ns())
    return record(tmp_path_factory.mktemp("docs"), frames)[0]


@pytest.mark.parametrize("name, code", EXAMPLES, ids=[e[0] for e in EXAMPLES])
def test_python_example_runs(name, code, monkeypatch, recorded_log):
    monkeypatch.chdir(ROOT)
    exec(compile(code, name, "exec"), {"path": recorded_log})
