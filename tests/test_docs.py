"""The Python examples in the docs run as written (a log example gets a freshly recorded log)."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = [
    (path.name, block)
    for path in sorted((ROOT / "docs").glob("*.md"))
    for block in re.findall(r"```python\n(.*?)```", path.read_text(), re.S)
]


@pytest.fixture(scope="module")
def recorded_log(tmp_path_factory):
    from kinematics.robot import Robot
    from recorder.simulate import CLEAN, DEFAULT_RATES, make_truth, schedule
    from tests.conftest import PAPER_YAML
    from tests.recorder.helpers import record

    robot = Robot.from_yaml(PAPER_YAML)
    frames = schedule(robot, make_truth(robot, "line", 1.0, 0), CLEAN, DEFAULT_RATES, 0, time.time_ns())
    return record(tmp_path_factory.mktemp("docs"), frames)[0]


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    """A trained model artifact for the estimator examples (`model_dir`)."""
    import torch

    from kinematics.robot import Robot
    from testkit.quick_model import train, write_artifact
    from tests.conftest import PAPER_YAML

    robot = Robot.from_yaml(PAPER_YAML)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return write_artifact(tmp_path_factory.mktemp("docs-model") / "model", train(robot), "tanh", robot)
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("name, code", EXAMPLES, ids=[e[0] for e in EXAMPLES])
def test_python_example_runs(name, code, monkeypatch, recorded_log, request):
    monkeypatch.chdir(ROOT)
    names = {"path": recorded_log}
    if "model_dir" in code:
        names["model_dir"] = request.getfixturevalue("model_dir")
    exec(compile(code, name, "exec"), names)
