"""Writing side of the file-based model registry (layout: docs/model-artifact.md).

A version is staged under a hidden name and renamed into place when complete; the alias file
is replaced atomically; one lock file serialises every writer (fits, promotions, retraining).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
from collections.abc import Callable, Iterator
from pathlib import Path

from cablesquad.atomic import publish, remove_abandoned, staged_folder, write_file
from cablesquad.errors import Busy
from kinematics.registry import ALIASES, ModelRegistry

LOCK = ".lock"


class RegistryBusy(Busy):
    """Another process holds the registry's lock."""


class WritableRegistry(ModelRegistry):
    """A registry that can add versions and move aliases."""

    @contextlib.contextmanager
    def locked(self, wait: bool = True) -> Iterator[None]:
        """Hold the registry's write lock; `wait=False` refuses at once when it is taken."""
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / LOCK, "a+") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
            except BlockingIOError:
                raise RegistryBusy(f"{self.root} is in use by another run (lock {self.root / LOCK})") from None
            remove_abandoned(self.root)  # staging left by a run that was killed
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def add(self, write: Callable[[Path], str]) -> tuple[str, bool]:
        """Call with the lock held. Stage a version with `write(folder) -> version` and move it into place; returns the
        version and whether it is new (identical weights registered before are kept as they were)."""
        with staged_folder(self.root) as staging:
            version = write(staging)
            return version, publish(staging, self.root / version)

    def set_alias(self, alias: str, name: str) -> str:
        """Point `alias` at a version (resolved from a name or prefix); atomic replace."""
        version = self.resolve(name).name
        aliases = self.aliases() | {alias: version}
        write_file(self.root / ALIASES, json.dumps(aliases, indent=2, sort_keys=True))
        return version
