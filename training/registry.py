"""Writing side of the file-based model registry (layout: docs/model-artifact.md).

A version is staged under a hidden name and renamed into place when complete; the alias file
is replaced atomically; one lock file serialises every writer (fits, promotions, retraining), and
a promotion is a compare-and-set under it. Every move of an alias is recorded in the history
(`training/history.py`) under the same lock. A full disk or a read-only registry is one line naming it.
"""

from __future__ import annotations

import contextlib
import fcntl
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO

from cablesquad.atomic import publish, remove_abandoned, staged_folder, write_file, writing_to
from cablesquad.errors import Busy, UserError
from cablesquad.jsonfile import to_json
from kinematics.registry import ALIASES, ModelRegistry
from training.history import Move, history_bytes, record_move

LOCK = ".lock"


class RegistryBusy(Busy):
    """Another process holds the registry's lock."""


class AliasChanged(UserError):
    """An alias moved between the moment a command read it and the moment it took the lock."""


class WritableRegistry(ModelRegistry):
    """A registry that can add versions and move aliases."""

    @contextlib.contextmanager
    def locked(self, wait: bool = True, timeout_s: float | None = None) -> Iterator[None]:
        """Hold the registry's write lock; `wait=False` refuses at once when it is taken, `timeout_s` after waiting that
        long. A registry that cannot be written is refused here, before anything is done under the lock."""
        with writing_to(self.root):
            self.root.mkdir(parents=True, exist_ok=True)
            handle = open(self.root / LOCK, "a+")  # noqa: SIM115 (held in the `with` below)
        with handle:
            if not _take(handle, wait, timeout_s):
                raise RegistryBusy(f"{self.root} is in use by another run (lock {self.root / LOCK})")
            remove_abandoned(self.root)  # staging left by a run that was killed
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def add(self, write: Callable[[Path], str]) -> tuple[str, bool]:
        """Call with the lock held. Stage a version with `write(folder) -> version` and move it into place; returns the
        version and whether it is new (identical weights registered before are kept as they were)."""
        with writing_to(self.root), staged_folder(self.root) as staging:
            version = write(staging)
            return version, publish(staging, self.root / version)

    def set_alias(self, alias: str, name: str, move: Move) -> str:
        """Call with the lock held. Point `alias` at a version (resolved from a name or prefix; atomic replace) and record
        the move in the history. A history that cannot be read is refused before the alias moves; pointing the alias
        where it points already records nothing."""
        version = self.resolve(name).name
        aliases = self.aliases()
        previous = aliases.get(alias)
        history = history_bytes(self.root)
        if previous == version:
            return version
        with writing_to(self.root):
            write_file(self.root / ALIASES, to_json(aliases | {alias: version}))
            record_move(self.root, history, alias, version, previous, move)
        return version

    def move_alias(self, alias: str, name: str, expected: str | None, move: Move) -> str:
        """Call with the lock held. `set_alias` only while `alias` still points at `expected` (what the caller saw before
        it took the lock; None: unset), so of two promotions at once the later cannot silently undo the earlier."""
        current = self.aliases().get(alias)
        if current != expected:
            raise AliasChanged(
                f"{self.root}: {alias} changed meanwhile: it is now {current or 'unset'} "
                f"(it was {expected or 'unset'} when this started); nothing changed"
            )
        return self.set_alias(alias, name, move)


def _take(handle: IO, wait: bool, timeout_s: float | None) -> bool:
    """Take an exclusive lock on `handle`: at once, or waiting (for ever, or up to `timeout_s`); whether it was taken."""
    if wait and timeout_s is None:
        fcntl.flock(handle, fcntl.LOCK_EX)
        return True
    deadline = time.monotonic() + (timeout_s or 0.0)
    while True:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            if not wait or time.monotonic() >= deadline:
                return False
        time.sleep(0.05)
