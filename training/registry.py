"""Writing side of the file-based model registry (layout: docs/model-artifact.md).

A version is staged under a hidden name and renamed into place when complete; the alias file
is replaced atomically; one lock file serialises every writer (fits, promotions, retraining).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

from kinematics.registry import ALIASES, ModelRegistry

LOCK = ".lock"


class RegistryBusy(RuntimeError):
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
            for stale in self.root.glob(".staging-*"):
                shutil.rmtree(stale)  # left by a run that was killed; no writer is active while we hold the lock
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def add(self, write: Callable[[Path], str]) -> tuple[str, bool]:
        """Call with the lock held. Stage a version with `write(folder) -> version` and move it into place; returns the
        version and whether it is new (identical weights registered before are kept as they were)."""
        self.root.mkdir(parents=True, exist_ok=True)
        staging = self.root / f".staging-{uuid.uuid4().hex}"
        staging.mkdir()
        try:
            version = write(staging)
            for path in staging.iterdir():
                _fsync(path)
            target = self.root / version
            if target.exists():
                return version, False
            os.rename(staging, target)
            _fsync(self.root)
            return version, True
        finally:
            if staging.exists():
                shutil.rmtree(staging)

    def set_alias(self, alias: str, name: str) -> str:
        """Point `alias` at a version (resolved from a name or prefix); atomic replace."""
        version = self.resolve(name).name
        aliases = self.aliases() | {alias: version}
        tmp = self.root / f".{ALIASES}.{uuid.uuid4().hex}"
        tmp.write_text(json.dumps(aliases, indent=2, sort_keys=True))
        _fsync(tmp)
        os.replace(tmp, self.root / ALIASES)
        _fsync(self.root)
        return version


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
