"""What every benchmark reports, and a timer."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Row:
    """One benchmark figure against its baseline, measured in the same run."""

    name: str
    ours: str
    baseline: str
    ratio: float
    goal: str
    met: bool


def best_of(fn: Callable[[], object], repeats: int = 5) -> float:
    """Fastest wall time of `repeats` calls, in seconds (the least disturbed run)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)
