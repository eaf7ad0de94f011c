"""What a replay produces per sample, the one structure every output (Rerun, MCAP, Parquet,
summary, figure) is written from."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from kinematics.cascade import CascadeResult
    from kinematics.fk import FKResult


@dataclass(frozen=True)
class ReplayResult:
    """Per-sample estimates over one timeline (N samples; SI units, radians).

    `cascade` and `covariance` (N, 3, 3) are NaN wherever `verdict` is not CONVERGED: an
    untrusted pose is never replaced. `statistic` is the acceptance test's T, `stage` how far the
    refinement policy went (kinematics.policy FIRST .. GLOBAL).
    `reference` is None for a log without a reference tracker. `baseline` (random-start
    Newton-Raphson) is None unless it was asked for. `suspect_cable` is 1-4 where a sample that
    failed the test named the cable whose reading explains it, 0 elsewhere (None: not judged).
    """

    name: str
    time_ns: np.ndarray
    q: np.ndarray
    network: np.ndarray
    cascade: np.ndarray
    verdict: np.ndarray
    residual: np.ndarray
    iterations: np.ndarray
    solve_seconds: np.ndarray
    start: np.ndarray
    covariance: np.ndarray
    statistic: np.ndarray
    stage: np.ndarray
    reference: np.ndarray | None = None
    baseline: np.ndarray | None = None
    baseline_verdict: np.ndarray | None = None
    suspect_cable: np.ndarray | None = None
    threshold: float | None = None  # the largest T the estimator accepted; None under a fixed residual tolerance
    solve: str = "batch"  # how the cascade ran: "batch" (all samples together) or "stream" (one at a time, each timed)

    def __len__(self) -> int:
        return len(self.time_ns)

    @property
    def seconds(self) -> np.ndarray:
        """Time since the first sample, in seconds."""
        return (self.time_ns - self.time_ns[0]) * 1e-9 if len(self) else np.empty(0)


def as_replay(
    name: str,
    time_ns: np.ndarray,
    q: np.ndarray,
    cascade: CascadeResult,
    reference: np.ndarray | None,
    network: np.ndarray | None = None,
    baseline: FKResult | None = None,
    threshold: float | None = None,
    solve: str = "batch",
) -> ReplayResult:
    """The cascade's result on samples q as a replay, for the outputs written from one. `network`: the network's
    guess of every sample where the cascade warm-started (else the cascade's own guesses); `time_ns` stands in
    for the times that dataset rows do not have; `threshold` the acceptance test's, for the audit view."""
    return ReplayResult(
        name,
        np.asarray(time_ns, dtype=np.int64),
        q,
        cascade.guesses if network is None else network,
        cascade.poses,
        cascade.verdict,
        cascade.residual,
        cascade.iterations,
        cascade.seconds,
        cascade.start,
        cascade.covariance,
        cascade.statistic,
        cascade.stage,
        reference,
        None if baseline is None else baseline.poses,
        None if baseline is None else baseline.verdict,
        cascade.suspect_cable,
        threshold,
        solve,
    )
