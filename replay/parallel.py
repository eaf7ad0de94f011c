"""Several logs replayed at once (`replay run --workers N`): each log in one of N worker processes,
forked after the model is loaded so each has the estimator without loading or copying it per log."""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Generator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import TypeVar

from kinematics.cascade import CascadeEstimator

T = TypeVar("T")
_worker: dict[str, CascadeEstimator] = {}  # a worker process's estimator, set once when it starts


def each_log(
    logs: list[Path], estimator: CascadeEstimator, workers: int, task: Callable[[CascadeEstimator, Path], T]
) -> Generator[tuple[Path, T], None, None]:
    """`task(estimator, log)` for every log, in log order; with more than one worker, `workers` logs at a
    time in worker processes (`task` must then pickle: a module-level function or a partial of one).
    Closing the iterator early cancels the logs not yet started and waits for the running ones."""
    if workers <= 1 or len(logs) <= 1:
        for log in logs:
            yield log, task(estimator, log)
        return
    context = multiprocessing.get_context("fork")
    pool = ProcessPoolExecutor(min(workers, len(logs)), mp_context=context, initializer=_start, initargs=(estimator,))
    try:
        futures = [(log, pool.submit(_run, task, log)) for log in logs]
        for log, future in futures:
            yield log, future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _start(estimator: CascadeEstimator) -> None:
    _worker["estimator"] = estimator


def _run(task: Callable[[CascadeEstimator, Path], T], log: Path) -> T:
    return task(_worker["estimator"], log)
