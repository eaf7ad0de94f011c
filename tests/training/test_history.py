"""The champion's history: every promotion and rollback recorded, `training history` printing it, rollback refused
with nothing changed when there is nothing to go back to, and a damaged history named line by line, never fatal."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from tests.training.helpers import add_quick_version, training
from training.cli import main
from training.history import HISTORY

MOVE_FIELDS = {"alias", "version", "previous", "time", "command", "user", "reason", "gates", "line"}


@pytest.fixture(scope="module")
def versions(tmp_path_factory) -> tuple[Path, list[str]]:
    """A registry of three real small networks and no champion."""
    registry = tmp_path_factory.mktemp("history") / "models"
    return registry, [add_quick_version(registry, seed) for seed in (0, 1, 2)]


def _copy(versions, tmp_path: Path) -> tuple[Path, list[str]]:
    registry, names = versions
    shutil.copytree(registry, tmp_path / "models")
    return tmp_path / "models", names


def _run(*args: object) -> tuple[int, str]:
    """A `training` command in-process (the start-up of a subprocess costs seconds): exit code and output."""
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return result.exit_code, result.output


def _champion(registry: Path) -> str | None:
    aliases = registry / "aliases.json"
    return json.loads(aliases.read_text()).get("champion") if aliases.exists() else None


def test_promotions_and_rollbacks_are_recorded_and_printed(versions, tmp_path):
    registry, (a, b, c) = _copy(versions, tmp_path)
    assert training("promote", a, "--reason", "first field season", "--registry", registry).returncode == 0
    assert training("promote", b[:6], "--registry", registry).returncode == 0
    back = training("rollback", "--reason", "drifts on cable 3", "--registry", registry)
    assert back.returncode == 0, back.stderr
    assert back.stderr.strip() == f"champion is now {a} (rolled back from {b})" and _champion(registry) == a
    undone = CliRunner().invoke(main, ["rollback", "--registry", str(registry), "--json"])
    assert undone.exit_code == 0 and json.loads(undone.stdout) == {"champion": b, "previous": a}
    assert undone.stderr == f"champion is now {b} (rolled back from {a})\n"
    assert _run("rollback", "--to", c, "--registry", registry)[0] == 0
    printed = training("history", "--json", "--registry", registry)
    assert printed.returncode == 0 and printed.stderr == ""
    history = json.loads(printed.stdout)
    assert history["path"] == str(registry / HISTORY) and history["problems"] == []
    moves = history["moves"]
    assert [(m["version"], m["previous"], m["command"]) for m in moves] == [
        (a, None, "training promote"),
        (b, a, "training promote"),
        (a, b, "training rollback"),
        (b, a, "training rollback"),
        (c, b, "training rollback"),
    ]
    assert all(set(m) == MOVE_FIELDS and m["alias"] == "champion" and m["time"].endswith("+00:00") for m in moves)
    assert [m["reason"] for m in moves] == ["first field season", None, "drifts on cable 3", None, None]
    assert [m["line"] for m in moves] == [1, 2, 3, 4, 5] and len(moves[0]["user"]) > 1
    table = training("history", "--registry", registry)
    assert table.returncode == 0 and "drifts on cable 3" in table.stdout and table.stdout.count("training rollback") == 3


def test_promoting_the_champion_again_records_no_move(versions, tmp_path):
    registry, (a, _, _) = _copy(versions, tmp_path)
    for _ in range(2):
        assert _run("promote", a, "--registry", registry)[0] == 0
    assert len((registry / HISTORY).read_text().splitlines()) == 1


def test_rollback_with_nothing_to_go_back_to_is_refused_and_changes_nothing(versions, tmp_path):
    registry, (a, _, _) = _copy(versions, tmp_path)
    code, output = _run("rollback", "--registry", registry)
    assert (code, output) == (1, f"Error: {registry}: there is no champion to roll back; nothing changed\n")
    (registry / "aliases.json").write_text(json.dumps({"champion": a}))  # a champion from before the history
    code, output = _run("rollback", "--registry", registry)
    assert code == 1 and output == (
        f"Error: {registry / HISTORY}: no champion before {a} is recorded; name one with --to VERSION; nothing changed\n"
    )
    assert _run("rollback", "--to", a, "--registry", registry) == (1, f"Error: {a} is the champion already; nothing changed\n")
    assert _champion(registry) == a and not (registry / HISTORY).exists()


def test_rollback_to_a_version_that_does_not_verify_is_refused(versions, tmp_path):
    registry, (a, b, _) = _copy(versions, tmp_path)
    assert _run("promote", a, "--registry", registry)[0] == 0
    weights = registry / b / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-1] + b"\0")
    before = (registry / HISTORY).read_bytes()
    code, output = _run("rollback", "--to", b, "--registry", registry)
    assert code == 1 and output.startswith("Error: ") and "model.safetensors" in output and len(output.splitlines()) == 1
    assert _champion(registry) == a and (registry / HISTORY).read_bytes() == before


def _cut(lines: list[bytes]) -> list[bytes]:
    return [*lines[:-1], lines[-1][: len(lines[-1]) // 2]]


def _edited(lines: list[bytes]) -> list[bytes]:
    move = json.loads(lines[1])
    return [lines[0], json.dumps(move | {"version": 7}).encode(), *lines[2:]]


DAMAGE = {  # what is done to a history of three moves: the problem named, and at which line
    "cut inside the last line": (_cut, "line 3: not JSON"),
    "a field edited": (_edited, "line 2: version is 7; the line is skipped"),
    "a line removed": (lambda lines: [lines[0], lines[2]], "line 2: moves champion from "),
    "bytes that are no text": (lambda lines: [lines[0], b"\xff\xfe", *lines[1:]], "line 2: not UTF-8 text"),
}


@pytest.mark.parametrize("damage", DAMAGE)
def test_a_damaged_history_is_named_and_the_rest_still_read_and_kept(versions, tmp_path, damage):
    registry, (a, b, c) = _copy(versions, tmp_path)
    for version in (a, b, c):
        assert _run("promote", version, "--registry", registry)[0] == 0
    path = registry / HISTORY
    change, problem = DAMAGE[damage]
    path.write_bytes(b"\n".join(change(path.read_bytes().splitlines())) + b"\n")
    damaged = path.read_bytes()
    code, output = _run("history", "--json", "--registry", registry)
    warnings = [line for line in output.splitlines() if line.startswith("warning: ")]
    assert code == 0 and any(line.startswith(f"warning: {path} {problem}") for line in warnings), output
    assert _run("list", "--registry", registry)[0] == 0  # the registry still opens
    assert _run("promote", a, "--registry", registry)[0] == 0
    assert path.read_bytes().startswith(damaged) and json.loads(path.read_bytes().splitlines()[-1])["version"] == a


def test_a_history_that_is_no_file_refuses_a_move_before_the_alias_moves(versions, tmp_path):
    registry, (a, b, _) = _copy(versions, tmp_path)
    assert _run("promote", a, "--registry", registry)[0] == 0
    (registry / HISTORY).unlink()
    (registry / HISTORY).mkdir()
    code, output = _run("promote", b, "--registry", registry)
    assert (code, output) == (1, f"Error: {registry / HISTORY}: cannot be read (Is a directory); nothing changed\n")
    assert _champion(registry) == a
    code, output = _run("history", "--registry", registry)
    assert code == 0 and output.startswith(f"warning: {registry / HISTORY}: cannot be read (Is a directory)\n")
