"""Atomic writes: a file or folder appears complete under its name, or not at all.

Everything is written under a hidden staging name, flushed to disk (fsync of each file and of
the folder) and renamed into place, so a crash or a kill leaves no partial result that looks
complete. A staging folder is paired with a lock file held while its writer lives; the kernel
releases it when the writer is killed, so `remove_abandoned` can tell leftovers from work in
progress.

`writing_to` turns a full disk or a folder that cannot be written met while writing into a
`UserError` that names the place; `require_writable` checks that before a long job starts.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from cablesquad.errors import UserError

STAGING = ".staging-"
WRITE_PROBLEMS = {
    errno.ENOSPC: "no space left on device: {}",
    errno.EDQUOT: "disk quota exceeded: {}",
    errno.EROFS: "cannot write to {}: read-only file system",
    errno.EACCES: "cannot write to {}: permission denied",
}


@contextlib.contextmanager
def writing_to(target: Path) -> Iterator[None]:
    """Report a full disk, a read-only file system or a refused permission met in the block as a `UserError` naming
    `target` (what the command writes); the libraries' wrappers of those errors (pyarrow, Rerun) count too."""
    try:
        yield
    except (OSError, RuntimeError) as exc:
        number = write_errno(exc, Path(target))
        if number is None:
            raise
        raise UserError(WRITE_PROBLEMS[number].format(target)) from None


def write_errno(exc: BaseException, target: Path) -> int | None:
    """The errno of WRITE_PROBLEMS that `exc` (or what it was raised from) stands for, else None. An OSError about a file
    outside the folder that holds `target` (where its staging lies) is not counted: reading an input is not writing."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno in WRITE_PROBLEMS:
            return seen.errno if seen.filename is None or _inside(Path(os.fsdecode(seen.filename)), target.parent) else None
        text = str(seen)
        for number in WRITE_PROBLEMS:
            if os.strerror(number) in text:
                return number
        seen = seen.__cause__ or seen.__context__
    return None


def _inside(path: Path, target: Path) -> bool:
    path, target = path.absolute(), target.absolute()
    return path == target or target in path.parents or path in target.parents


def require_writable(folder: Path, free_bytes: int = 0) -> None:
    """Check that a file can be written in `folder` (or where it would be created: nothing is created) and that
    `free_bytes` are free there, so a long job is refused before it starts rather than after."""
    folder = Path(folder).absolute()
    existing = next(p for p in (folder, *folder.parents) if p.exists())
    if not existing.is_dir():
        raise UserError(f"{existing} is not a folder")
    try:
        _probe(existing)
    except OSError as exc:
        if exc.errno not in WRITE_PROBLEMS:
            raise
        raise UserError(WRITE_PROBLEMS[exc.errno].format(folder)) from None
    free = shutil.disk_usage(existing).free
    if free < free_bytes:
        raise UserError(f"no space left on device: {folder} ({free:,} bytes free, about {free_bytes:,} needed)")


def _probe(folder: Path) -> None:
    """Write, flush and remove a small hidden file in `folder`."""
    probe = folder / f".probe-{uuid.uuid4().hex}"
    try:
        with open(probe, "wb") as handle:
            handle.write(b"\0" * 4096)
            handle.flush()
            os.fsync(handle.fileno())
    finally:
        if os.path.lexists(probe):  # unlinking even a missing file fails on a read-only file system
            probe.unlink()


def fsync_path(path: Path) -> None:
    """Flush one file or folder to disk."""
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def fsync_tree(folder: Path) -> None:
    """Flush every file under `folder`, each folder, and `folder` itself."""
    for path in sorted(folder.rglob("*"), reverse=True):
        fsync_path(path)
    fsync_path(folder)


@contextlib.contextmanager
def staged_file(path: Path) -> Iterator[Path]:
    """A hidden path beside `path` for a writer that wants a file name (numpy, pyarrow); when the
    block ends without error it is fsynced and renamed to `path`, else removed."""
    path = Path(path)
    staging = path.with_name(f".{path.name}.{uuid.uuid4().hex}")
    try:
        yield staging
        fsync_path(staging)
        os.replace(staging, path)
    finally:
        if os.path.lexists(staging):  # unlinking even a missing file fails on a read-only file system
            staging.unlink()
    fsync_path(path.parent)


def write_file(path: Path, data: bytes | str) -> Path:
    """Replace `path` with `data` atomically (staged beside it, fsynced, renamed)."""
    with staged_file(path) as staging:
        if isinstance(data, str):
            staging.write_text(data)
        else:
            staging.write_bytes(data)
    return Path(path)


@contextlib.contextmanager
def staged_folder(parent: Path) -> Iterator[Path]:
    """A new hidden folder in `parent` to write into, locked while this process lives, removed on
    exit unless `publish` moved it into place."""
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    staging = parent / f"{STAGING}{uuid.uuid4().hex}"
    with _held_lock(staging.with_name(staging.name + ".lock")):
        staging.mkdir()
        try:
            yield staging
        finally:
            shutil.rmtree(staging, ignore_errors=True)


@contextlib.contextmanager
def _held_lock(path: Path) -> Iterator[None]:
    """Create `path` and hold an exclusive lock on it until the block ends, then remove it. Made
    again when `remove_abandoned` took the file away between its creation and the lock, so a
    staging folder never exists without a lock file that names it."""
    while True:
        with open(path, "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if _still_named(path, lock):
                try:
                    yield
                finally:
                    path.unlink(missing_ok=True)
                return


def _still_named(path: Path, lock: IO) -> bool:
    """Whether `path` still names the open file `lock` (a remover may have unlinked it before the lock was taken)."""
    try:
        return os.path.samestat(os.fstat(lock.fileno()), os.stat(path))
    except FileNotFoundError:
        return False


def publish(staging: Path, target: Path) -> bool:
    """Flush `staging` and rename it to `target`; False (and nothing moved) when `target` exists,
    so a version built twice keeps the first copy."""
    fsync_tree(staging)
    if target.exists():
        return False
    try:
        os.rename(staging, target)
    except OSError:
        if target.exists():
            return False
        raise
    fsync_path(target.parent)
    return True


def replace_folder(staging: Path, target: Path) -> None:
    """Flush `staging` and put it in place of `target`, removing what was there before."""
    fsync_tree(staging)
    old = None
    if target.exists():
        old = target.with_name(f".{target.name}.old-{uuid.uuid4().hex}")
        os.rename(target, old)
    os.rename(staging, target)
    fsync_path(target.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def remove_abandoned(parent: Path) -> None:
    """Remove staging folders in `parent` whose writer is gone: its lock is free, or missing (a
    writer's lock outlives its folder). Folders of writers still running beside this one are left alone."""
    parent = Path(parent)
    for lock_path in parent.glob(f"{STAGING}*.lock"):
        try:
            lock = open(lock_path)  # noqa: SIM115 (held in the `with` below; opening may race its writer's cleanup)
        except FileNotFoundError:
            continue  # that writer just finished
        with lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                continue
            shutil.rmtree(lock_path.with_suffix(""), ignore_errors=True)
            lock_path.unlink(missing_ok=True)
    for folder in parent.glob(f"{STAGING}*"):
        if folder.is_dir() and not folder.with_name(folder.name + ".lock").exists():
            shutil.rmtree(folder, ignore_errors=True)
