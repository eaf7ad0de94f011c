"""What a replay produces per sample, the one structure every output (Rerun, MCAP, Parquet,
summary, figure) is written from; a long log's, a time window at a time, with the few columns of
the whole log that its summary, worst moments and figure need gathered as a `Digest`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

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


@dataclass(frozen=True)
class Digest:
    """The columns of a replay that its summary, worst moments and figure are made from: `ReplayResult`'s, without
    the inputs and the solver's details, and with the covariance's diagonal (`variance`, (N, 3)) for the covariance;
    about 150 bytes a sample, so a whole field log's is kept while its outputs are written window by window."""

    name: str
    time_ns: np.ndarray
    network: np.ndarray
    cascade: np.ndarray
    verdict: np.ndarray
    residual: np.ndarray
    solve_seconds: np.ndarray
    start: np.ndarray
    stage: np.ndarray
    variance: np.ndarray
    reference: np.ndarray | None = None
    baseline: np.ndarray | None = None
    baseline_verdict: np.ndarray | None = None
    suspect_cable: np.ndarray | None = None
    threshold: float | None = None
    solve: str = "batch"

    def __len__(self) -> int:
        return len(self.time_ns)

    @property
    def seconds(self) -> np.ndarray:
        """Time since the first sample, in seconds."""
        return (self.time_ns - self.time_ns[0]) * 1e-9 if len(self) else np.empty(0)


def concatenated(results: list[ReplayResult]) -> ReplayResult:
    """Replays of consecutive windows of one log as one (a small log's: it holds every column of every sample)."""
    first = results[0]
    columns: dict[str, Any] = {}
    for f in dataclasses.fields(ReplayResult):
        value = getattr(first, f.name)
        columns[f.name] = np.concatenate([getattr(r, f.name) for r in results]) if isinstance(value, np.ndarray) else value
    return ReplayResult(**columns)


COLUMNS = tuple(f.name for f in dataclasses.fields(Digest) if f.name not in ("name", "threshold", "solve"))


def digest(result: ReplayResult | Digest) -> Digest:
    """The digest of a replay (a digest as it is)."""
    if isinstance(result, Digest):
        return result
    columns = {name: getattr(result, name) for name in COLUMNS if name != "variance"}
    variance = np.diagonal(result.covariance, axis1=1, axis2=2).copy()
    return Digest(result.name, variance=variance, threshold=result.threshold, solve=result.solve, **columns)


class Digests:
    """A log's digest gathered window by window (`add`), joined column by column at the end (`joined`), so that
    joining holds little more than the digest itself."""

    def __init__(self) -> None:
        self.columns: dict[str, list[np.ndarray | None]] = {name: [] for name in COLUMNS}
        self.about: dict = {}  # name, threshold and solve, the same in every window

    def add(self, result: ReplayResult) -> None:
        part = digest(result)
        self.about = {"name": part.name, "threshold": part.threshold, "solve": part.solve}
        for name, pieces in self.columns.items():
            pieces.append(getattr(part, name))

    def joined(self) -> Digest:
        """The whole log's digest (its windows let go)."""
        columns: dict[str, Any] = {}
        for name in COLUMNS:
            pieces = self.columns.pop(name)
            columns[name] = None if pieces[0] is None else np.concatenate(pieces)  # type: ignore[arg-type]
        return Digest(**self.about, **columns)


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


def position_error(poses: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """|p - p_ref| in metres per sample of poses (N, 3) against the reference; NaN where either is unknown."""
    d = np.asarray(poses, dtype=float)[:, :2] - np.asarray(reference, dtype=float)[:, :2]
    return np.hypot(d[:, 0], d[:, 1])


def phi_error(poses: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """phi - phi_ref wrapped to [-pi, pi), radians, per sample."""
    d = np.asarray(poses, dtype=float)[:, 2] - np.asarray(reference, dtype=float)[:, 2]
    return (d + np.pi) % (2 * np.pi) - np.pi
