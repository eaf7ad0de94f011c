"""The registry's history of alias moves (docs/model-artifact.md, "History"): one JSON object a line in `history.jsonl`.

A move is recorded under the registry's lock by rewriting the file atomically (the old lines byte for byte, then the new
one), so it is there whole or not at all. Reading never fails on the content: a line that cannot be read (cut short,
edited) or that does not follow from the line before is named with its line number and kept, and the rest is read.
"""

from __future__ import annotations

import datetime
import getpass
import os
import socket
from dataclasses import dataclass
from pathlib import Path

from cablesquad.atomic import write_file
from cablesquad.errors import UserError
from cablesquad.jsonfile import from_json, to_json

HISTORY = "history.jsonl"
FIELDS: dict[str, tuple[type, ...]] = {
    "alias": (str,),
    "version": (str,),
    "previous": (str, type(None)),
    "time": (str,),
    "command": (str,),
    "user": (str,),
    "reason": (str, type(None)),
    "gates": (dict, type(None)),
}


@dataclass(frozen=True)
class Move:
    """Why an alias moves: the command that moves it, the user's reason, and the gates that justified it (if any)."""

    command: str
    reason: str | None = None
    gates: dict | None = None


@dataclass(frozen=True)
class History:
    """The readable moves (each with its `line`), oldest first, and what is wrong with the file, one line per problem."""

    path: Path
    moves: list[dict]
    problems: list[str]

    def previous(self, alias: str, version: str) -> str | None:
        """The version `alias` pointed at before the last recorded move onto `version` (None: none is recorded)."""
        onto = [move for move in self.moves if move["alias"] == alias and move["version"] == version]
        return onto[-1]["previous"] if onto else None

    def last(self, alias: str) -> dict | None:
        """The last recorded move of `alias` (None: none is recorded)."""
        moves = [move for move in self.moves if move["alias"] == alias]
        return moves[-1] if moves else None


def history_bytes(root: Path) -> bytes:
    """The history file's bytes (empty when there is none); a history that is no readable file is refused, so that a
    move is refused before anything changes rather than recorded nowhere."""
    path = Path(root) / HISTORY
    try:
        return path.read_bytes()
    except FileNotFoundError:
        if path.is_symlink():
            raise UserError(f"{path}: a link to {os.readlink(path)}, which does not exist; nothing changed") from None
        return b""
    except OSError as exc:
        raise UserError(f"{path}: cannot be read ({exc.strerror}); nothing changed") from None


def read_history(root: Path) -> History:
    """Every readable move of the registry at `root`; an unreadable file is one problem and no moves."""
    path = Path(root) / HISTORY
    try:
        data = history_bytes(root)
    except UserError as exc:
        return History(path, [], [str(exc).removesuffix("; nothing changed")])
    moves: list[dict] = []
    problems: list[str] = []
    for number, line in enumerate(data.splitlines(), start=1):
        move, problem = _parse(line)
        if problem:
            problems.append(f"{path} line {number}: {problem}; the line is skipped")
            continue
        before = next((m for m in reversed(moves) if m["alias"] == move["alias"]), None)
        if before is not None and before["version"] != move["previous"]:
            problems.append(
                f"{path} line {number}: moves {move['alias']} from {move['previous'] or 'unset'}, but line {before['line']} "
                f"left it on {before['version']} (lines missing or edited)"
            )
        moves.append(move | {"line": number})
    return History(path, moves, problems)


def _parse(line: bytes) -> tuple[dict, str]:
    """One line as a move, or what is wrong with it."""
    try:
        move = from_json(line.decode("utf-8"))
    except UnicodeDecodeError:
        return {}, "not UTF-8 text"
    except (ValueError, RecursionError) as exc:
        return {}, f"not JSON ({exc})"
    if not isinstance(move, dict):
        return {}, f"a JSON {type(move).__name__}, not an object"
    missing = [name for name in FIELDS if name not in move]
    if missing:
        return {}, f"no {', '.join(missing)}"
    wrong = next((name for name, types in FIELDS.items() if not isinstance(move[name], types)), None)
    if wrong:
        return {}, f"{wrong} is {move[wrong]!r}"
    try:
        datetime.datetime.fromisoformat(move["time"])
    except ValueError:
        return {}, f"time {move['time']!r} is no ISO 8601 time"
    return move, ""


def record_move(root: Path, before: bytes, alias: str, version: str, previous: str | None, move: Move) -> None:
    """Call with the registry's lock held: write the history as `before` (its bytes when the move began) plus this move."""
    entry = {
        "alias": alias,
        "version": version,
        "previous": previous,
        "time": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": move.command,
        "user": _user(),
        "reason": move.reason,
        "gates": move.gates,
    }
    if before and not before.endswith(b"\n"):
        before += b"\n"  # a cut last line stays as it was, on a line of its own
    write_file(Path(root) / HISTORY, before + to_json(entry, indent=None).encode() + b"\n")


def _user() -> str:
    """user@host of this process (a numeric id where the user has no name, as in some containers)."""
    try:
        user = getpass.getuser()
    except (KeyError, OSError):
        user = f"uid {os.getuid()}"
    return f"{user}@{socket.gethostname()}"
