"""The disk guard of `recorder record`: free space on the log folder, checked once a second while recording,
so a run stops with a closed, valid log before the disk is full instead of failing mid-write."""

from __future__ import annotations

import shutil
from pathlib import Path

from cablesquad.errors import UserError
from recorder.mcap_log import SplitPolicy

DEFAULT_MIN_FREE_MB = 500  # room for the system and other tools; ~11 min at the rated load (0.75 MB/s), hours at the field rate
RATE_SMOOTHING = 0.2  # weight of the newest second in the byte rate, so one burst does not swing the estimate
MB = 1_000_000


def free_bytes(folder: Path) -> int:
    """Free bytes (for this user) on the file system of `folder`, or of its nearest existing parent when it is not
    made yet."""
    existing = folder.absolute()
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    return shutil.disk_usage(existing).free


class DiskGuard:
    """Watches free space under `folder` against `min_free_bytes` and the rate the log grows at (bytes/s)."""

    def __init__(self, folder: Path, min_free_bytes: int) -> None:
        self.folder, self.min_free_bytes = folder, min_free_bytes
        self.free = free_bytes(folder)
        self.rate = 0.0
        self._written: tuple[float, int] | None = None

    def refuse_start(self) -> None:
        """A UserError naming the folder, its free space and the threshold when there is less room than that."""
        if self.free < self.min_free_bytes:
            raise UserError(
                f"{self.folder}: {self.free / MB:.0f} MB free, below --min-free-mb {self.min_free_bytes / MB:g}; "
                "free some space or record elsewhere (--out)"
            )

    def check(self, now_s: float, written_bytes: int) -> str | None:
        """Update free space and byte rate from the log's size now; the reason to stop when below the threshold."""
        if self._written is not None:
            then_s, then_bytes = self._written
            if now_s > then_s:
                second = (written_bytes - then_bytes) / (now_s - then_s)
                self.rate = second if self.rate == 0 else (1 - RATE_SMOOTHING) * self.rate + RATE_SMOOTHING * second
        self._written = now_s, written_bytes
        self.free = free_bytes(self.folder)
        if self.free < self.min_free_bytes:
            return f"{self.folder}: {self.free / MB:.0f} MB free, below --min-free-mb {self.min_free_bytes / MB:g}"
        return None

    def minutes_left(self) -> float | None:
        """Minutes until the threshold at the current byte rate (None while nothing has been written yet)."""
        if self.rate <= 0:
            return None
        return max(0.0, self.free - self.min_free_bytes) / self.rate / 60

    def refuse_file(self, policy: SplitPolicy) -> str | None:
        """The reason not to start another split file: one of the policy's size (or its duration at the current byte
        rate, the smaller of the two) would take the free space below the threshold."""
        estimates = [policy.max_bytes] if policy.max_bytes else []
        if policy.max_seconds:
            estimates.append(int(self.rate * policy.max_seconds))
        needed = min(estimates, default=0)
        self.free = free_bytes(self.folder)
        if self.free - needed < self.min_free_bytes:
            return (
                f"{self.folder}: {self.free / MB:.0f} MB free; the next file (~{needed / MB:.1f} MB) would take it below"
                f" --min-free-mb {self.min_free_bytes / MB:g}"
            )
        return None
