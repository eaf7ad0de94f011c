"""Every command line in the README, docs/ and deploy/ names a real subcommand and real options,
so the documentation cannot drift from the code (tests/test_docs_journeys.py runs them)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import click
import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "deploy").glob("*.md"))]


def _groups() -> dict[str, click.Group]:
    from kinematics.cli import main as kinematics
    from pipeline.cli import main as pipeline
    from recorder.cli import main as recorder
    from replay.cli import main as replay
    from training.cli import main as training

    return {"kinematics": kinematics, "recorder": recorder, "pipeline": pipeline, "training": training, "replay": replay}


def _command_lines() -> list[tuple[str, str]]:
    """(page, command line) for every line of a shell block that starts with one of our commands."""
    found = []
    for page in PAGES:
        for block in re.findall(r"```(?:sh|bash|)\n(.*?)```", page.read_text(), re.S):
            for line in block.splitlines():
                line = line.split(" #")[0].strip().removeprefix(".venv/bin/")
                if line.split(" ", 1)[0] in {"kinematics", "recorder", "pipeline", "training", "replay"}:
                    found.append((page.name, line))
    return found


COMMANDS = _command_lines()


def test_the_docs_show_commands_of_every_package():
    assert {line.split()[0] for _, line in COMMANDS} == {"kinematics", "recorder", "pipeline", "training", "replay"}


@pytest.mark.parametrize("page, line", COMMANDS, ids=[f"{p}: {line[:60]}" for p, line in COMMANDS])
def test_documented_command_exists_with_its_options(page, line):
    words = shlex.split(line.replace("<", "").replace(">", ""))
    group = _groups()[words[0]]
    command = group.commands.get(words[1])
    assert command is not None, f"{page}: {words[0]} has no subcommand {words[1]!r}"
    known = {name for param in command.params for name in (*param.opts, *param.secondary_opts)}
    for word in words[2:]:
        option = word.split("=", 1)[0]
        if option.startswith("--") or re.fullmatch(r"-[a-z]", option):
            assert option in known, f"{page}: `{words[0]} {words[1]}` has no option {option} (it has {sorted(known)})"


def test_every_test_the_reliability_table_names_exists():
    """docs/reliability.md names the test behind each promise; a renamed or deleted test fails here."""
    named = 0
    for row in (ROOT / "docs" / "reliability.md").read_text().splitlines():
        current = None
        for token in re.findall(r"`((?:tests/[\w/]+\.py)?(?:::\w+)?)`", row):
            path, _, name = token.partition("::")
            current = ROOT / path if path else current
            assert current is not None and current.is_file(), f"reliability.md: no file for `{token}`"
            if name:
                assert re.search(rf"def {name}\b", current.read_text()), f"reliability.md: no test {name} in {current.name}"
            named += 1
    assert named >= 30
