"""A log's encoder streams synchronised onto its timeline a time window at a time, so that replaying a long log holds
only one window's readings: the log is read once, in file order, and a window is synchronised as soon as every
stream's readings around it are settled (no reading still to come can sort among them: one stamped more than
BACKWARDS_TOLERANCE_NS before the latest of its stream is left out as a clock set back).

A window's samples see each stream's readings on both sides of its edges: the bracketing readings and one more each
side (the curvature at a bracket's ends), with times counted from the stream's first reading, so they are, to the
bit, what `synchronise` and `alignment_spread` give on the whole log. The one exception is a stream silent for longer
than a window (or `max_gap_s`): the window is then synchronised without waiting for it, which changes nothing for
samples that its silence leaves invalid, only for one stamped exactly at its last reading before the silence."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cablesquad.errors import UserError
from recorder.log_format import JOINT_NAMES, TOPIC_JOINTS, TOPIC_REFERENCE
from recorder.reader import (
    BACKWARDS_TOLERANCE_NS,
    REFERENCE,
    STREAMS,
    add_batch,
    forward_in_time,
    interpolated,
    iter_columns,
    noting_damage,
    open_recorded,
    robot_yaml,
    stream_pieces,
    stream_spread,
)

WINDOW_S = 60.0  # of log read and synchronised at a time, by default
REPEATED = "reference poses logged at a time that already has one were left out: the first at each time is used"
NEIGHBOURS = 2  # readings a window needs beyond its first and last sample: the bracket's end and one more


@dataclass(frozen=True)
class Window:
    """The samples of one time window: times (ns), q (n, 10) (NaN where not valid), the validity mask, the inputs'
    spread from time alignment (n, 10), and the reference pose at each time (the first logged at it; None for a
    log without a reference tracker)."""

    times: np.ndarray
    q: np.ndarray
    valid: np.ndarray
    spread: np.ndarray
    reference: np.ndarray | None


@dataclass
class Tally:
    """What a log's streams held, counted over the whole log as its windows are read: readings kept per stream,
    non-finite values per joint, non-finite reference poses, reference poses logged at a time that already has one
    (the first is the sample's), and readings left out as a clock set back (per stream: how many, the largest step
    back in s)."""

    readings: dict[str, int] = field(default_factory=lambda: dict.fromkeys(STREAMS, 0))
    non_finite: dict[str, int] = field(default_factory=lambda: dict.fromkeys(JOINT_NAMES, 0))
    bad_reference: int = 0
    repeated_reference: int = 0
    backwards: dict[str, tuple[int, float]] = field(default_factory=dict)


def open_windowed(path: Path, error: type[UserError] = UserError) -> tuple[WindowedLog, list[str]]:
    """A log opened to be read window by window, and its damage (warned of as DamagedLogWarning, returned here as
    messages); a log that is refused, or a file that cannot be read, raises `error` naming the file."""
    try:
        return noting_damage(WindowedLog, Path(path))
    except UserError as exc:
        raise error(str(exc)) from None
    except (OSError, ValueError) as exc:
        raise error(f"{path}: cannot read the log ({exc})") from None


class WindowedLog:
    """A log written by `recorder record`, opened (refused by name otherwise; its damage warned of as
    DamagedLogWarning), to be synchronised window by window."""

    def __init__(self, path: Path) -> None:
        self.log, self.run, self.damage = open_recorded(Path(path))
        self.path, self.robot_yaml = self.log.path, robot_yaml(self.log)
        self.has_reference = self.log.holds(TOPIC_REFERENCE)
        self.tally = Tally()

    def windows(self, window_s: float, max_gap_s: float, timing_s: float) -> Iterator[Window]:
        """The log's samples, `window_s` of them at a time: the timeline is the reference tracker's times where the
        log has a tracker, else those of the first winch encoder (l1); see `synchronise` and `alignment_spread`.
        `tally` is complete once the last window is given."""
        streams = {name: _Stream(3 if name == REFERENCE else 0) for name in STREAMS}
        windower = _Windower(self, streams, int(window_s * 1e9), max_gap_s, timing_s)
        pieces = stream_pieces()
        for batch in iter_columns(self.log, (TOPIC_JOINTS, TOPIC_REFERENCE)):
            add_batch(batch, pieces)
            for name, stream in pieces.items():
                self._count(name, *streams[name].add(*stream.take()))
            yield from windower.ready(final=False)
        yield from windower.ready(final=True)

    def _count(self, name: str, values: np.ndarray, left_out: int, step_s: float) -> None:
        """A stream's newly kept readings and those it left out, added to the tally."""
        tally = self.tally
        tally.readings[name] += len(values)
        if name == REFERENCE:
            tally.bad_reference += int(np.sum(~np.all(np.isfinite(values), axis=1)))
        else:
            tally.non_finite[name] += int(np.sum(~np.isfinite(values)))
        if left_out:
            count, step = tally.backwards.get(name, (0, 0.0))
            tally.backwards[name] = (count + left_out, max(step, step_s))


class _Stream:
    """One stream's readings in time order (ties in log order), from the first that the next window needs."""

    def __init__(self, width: int = 0) -> None:
        self.t = np.empty(0, dtype=np.int64)
        self.v = np.empty((0, width) if width else 0)
        self.latest: int | None = None  # the latest stamp so far, against which a clock set back is found
        self.origin: int | None = None  # the stream's first reading, from which its times are counted

    def add(self, t: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, int, float]:
        """New readings in log order; returns those kept, how many were left out, and the largest step back (s)."""
        if self.latest is None:
            keep, step = forward_in_time(t)
        else:
            keep, step = forward_in_time(np.concatenate([[self.latest], t]))
            keep = keep[1:]
        t, v = t[keep], v[keep]
        if len(t):
            self.latest = int(t.max()) if self.latest is None else max(self.latest, int(t.max()))
            self.t, self.v = np.concatenate([self.t, t]), np.concatenate([self.v, v])
            if not np.all(self.t[1:] >= self.t[:-1]):
                order = np.argsort(self.t, kind="stable")
                self.t, self.v = self.t[order], self.v[order]
        return v, int((~keep).sum()), step

    def settled(self, final: bool) -> np.ndarray:
        """The times of the readings that no later reading can sort among (every one, at the end of the log)."""
        return self.t if final or self.latest is None else self.t[self.t < self.latest - BACKWARDS_TOLERANCE_NS]

    def around(self, first_ns: int, last_ns: int) -> tuple[np.ndarray, np.ndarray, int]:
        """The readings that samples from `first_ns` to `last_ns` are synchronised from (NEIGHBOURS each side), and
        the stream's origin."""
        self._keep_origin()
        lo = max(int(np.searchsorted(self.t, first_ns, side="right")) - NEIGHBOURS, 0)
        hi = int(np.searchsorted(self.t, last_ns, side="right")) + NEIGHBOURS
        return self.t[lo:hi], self.v[lo:hi], self.origin or 0

    def drop_before(self, last_ns: int) -> None:
        """Forget the readings that no sample after `last_ns` needs."""
        self._keep_origin()
        lo = max(int(np.searchsorted(self.t, last_ns, side="right")) - NEIGHBOURS, 0)
        self.t, self.v = self.t[lo:], self.v[lo:]

    def _keep_origin(self) -> None:
        if self.origin is None and len(self.t):
            self.origin = int(self.t[0])


class _Windower:
    """Cuts a log's timeline into windows as its readings settle, and synchronises each."""

    def __init__(self, log: WindowedLog, streams: dict[str, _Stream], window_ns: int, max_gap_s: float, timing_s: float):
        self.log, self.streams, self.window_ns = log, streams, window_ns
        self.max_gap_s, self.timing_s = max_gap_s, timing_s
        self.clock = streams[REFERENCE if log.has_reference else JOINT_NAMES[0]]
        self.silent_ns = max(window_ns, int(max_gap_s * 1e9))  # a stream silent this long is not waited for
        self.start: int | None = None  # the next window's first time, at or after it

    def ready(self, final: bool) -> Iterator[Window]:
        """Every window whose readings have settled (all that remain, at the end of the log)."""
        while True:
            settled = self.clock.settled(final)
            times = settled if self.start is None else settled[settled >= self.start]
            if not len(times):
                return
            end = int(times[0]) + self.window_ns
            if not final and not self._timeline_settled(end):
                return
            times = np.unique(times[times < end])
            last = int(times[-1])
            if not final and not all(self._settled_past(self.streams[name], last) for name in JOINT_NAMES):
                return
            yield self._window(times)
            self.start = end
            for stream in self.streams.values():
                stream.drop_before(last)

    def _timeline_settled(self, end_ns: int) -> bool:
        """Whether every time of the timeline before `end_ns` has been read, or the timeline's stream has been silent
        for too long to wait for while the encoders go on."""
        if self.clock.latest is not None and self.clock.latest - BACKWARDS_TOLERANCE_NS >= end_ns:
            return True
        return self._latest_encoder() - BACKWARDS_TOLERANCE_NS > end_ns + self.silent_ns

    def _settled_past(self, stream: _Stream, last_ns: int) -> bool:
        """Whether the readings after `last_ns` that a window ending there needs have settled, or the stream has
        been silent for too long to wait for while the others go on."""
        settled = stream.settled(final=False)
        if len(settled) - int(np.searchsorted(settled, last_ns, side="right")) >= NEIGHBOURS:
            return True
        return self._latest_encoder() - BACKWARDS_TOLERANCE_NS > last_ns + self.silent_ns

    def _latest_encoder(self) -> int:
        """The latest stamp of any encoder stream so far."""
        return max((s.latest for name, s in self.streams.items() if name != REFERENCE and s.latest is not None), default=0)

    def _window(self, times: np.ndarray) -> Window:
        first, last = int(times[0]), int(times[-1])
        q = np.full((len(times), len(JOINT_NAMES)), np.nan)
        spread = np.full_like(q, np.nan)
        valid = np.ones(len(times), dtype=bool)
        for k, name in enumerate(JOINT_NAMES):
            t, v, origin = self.streams[name].around(first, last)
            if len(t) < 2:
                valid[:] = False
                continue
            q[:, k], bracketed = interpolated(t, v, times, self.max_gap_s)
            valid &= bracketed
            spread[:, k] = stream_spread(t, v, times, self.timing_s, origin)
        q[~valid] = np.nan
        return Window(times, q, valid, spread, self._reference(times) if self.log.has_reference else None)

    def _reference(self, times: np.ndarray) -> np.ndarray:
        """The first reference pose logged at each of `times` (the timeline's own stream)."""
        t, poses = self.clock.t, self.clock.v
        inside = np.flatnonzero((t >= times[0]) & (t <= times[-1]))
        _, first = np.unique(t[inside], return_index=True)
        self.log.tally.repeated_reference += len(inside) - len(first)
        return poses[inside[first]]
