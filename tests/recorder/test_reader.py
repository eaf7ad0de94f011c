"""The reader's guard against time going backwards in a log, and the uncertainty of readings
interpolated onto a common timeline."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recorder.log_format import JOINT_NAMES
from recorder.reader import BACKWARDS_TOLERANCE_NS, LogStreams, alignment_spread, forward_in_time

S = 1_000_000_000


def test_frames_reordered_by_the_network_are_kept_and_a_clock_set_back_is_left_out():
    t = np.array([0, 10, 5, 20, 30, 30 - 3 * S, 31 - 3 * S, 40, 35], dtype=np.int64) + 100 * S
    keep, step = forward_in_time(t)
    assert keep.tolist() == [True, True, True, True, True, False, False, True, True]
    assert step == (3 * S) / 1e9
    at_tolerance, none = forward_in_time(np.array([0, BACKWARDS_TOLERANCE_NS, 0, BACKWARDS_TOLERANCE_NS + 1], dtype=np.int64))
    assert at_tolerance.all() and none == 0.0
    _, just_over = forward_in_time(np.array([BACKWARDS_TOLERANCE_NS + 1, 0], dtype=np.int64))
    assert just_over == (BACKWARDS_TOLERANCE_NS + 1) / 1e9


def test_an_empty_stream_has_nothing_to_leave_out():
    keep, step = forward_in_time(np.empty(0, dtype=np.int64))
    assert keep.shape == (0,) and step == 0.0


def streams_of(times_ns: np.ndarray, values: np.ndarray) -> LogStreams:
    """A log whose every joint reads `values` at `times_ns`."""
    joints = {name: (times_ns, values) for name in JOINT_NAMES}
    return LogStreams(Path("made.mcap"), {}, b"", joints, np.empty(0, dtype=np.int64), np.empty((0, 3)), False)


def test_linear_interpolation_of_constant_speed_is_exact_up_to_the_clocks_alignment():
    speed = 0.2  # m/s, sampled at 100 Hz
    t = 100 * S + np.arange(50, dtype=np.int64) * 10_000_000
    streams = streams_of(t, 0.3 + speed * (t - t[0]) * 1e-9)
    query = np.linspace(t[0], t[-1], 333).astype(np.int64)
    aligned = alignment_spread(streams, query, timing_s=0.0)
    assert aligned.shape == (333, len(JOINT_NAMES)) and np.max(aligned) < 1e-12
    late = alignment_spread(streams, query, timing_s=1e-3)
    assert np.allclose(late, speed * 1e-3, rtol=1e-9, atol=0.0)


def test_the_spread_of_accelerating_motion_is_the_true_interpolation_error():
    """x = a t^2 / 2 at 10 Hz: linear interpolation at mid-bracket errs by exactly a dt^2 / 8, and
    not at all at a reading's own time."""
    a, dt = 2.0, 0.1
    t = 100 * S + np.arange(20, dtype=np.int64) * 100_000_000
    seconds = (t - t[0]) * 1e-9
    streams = streams_of(t, a * seconds**2 / 2.0)
    middle = (t[:-1] + t[1:]) // 2
    spread = alignment_spread(streams, middle, timing_s=0.0)
    mid = (seconds[:-1] + seconds[1:]) / 2.0
    error = np.interp(mid, seconds, a * seconds**2 / 2.0) - a * mid**2 / 2.0
    assert np.allclose(error, a * dt**2 / 8.0, rtol=1e-6)
    assert np.allclose(spread, a * dt**2 / 8.0, rtol=1e-9)  # the change of slope gives a exactly: a is constant
    assert np.max(alignment_spread(streams, t, timing_s=0.0)) < 1e-12


def test_an_infinite_reading_counts_as_missing_and_leaves_its_neighbours_finite():
    """A stuck sensor sending inf must not make the spread of the samples beside it infinite
    (their covariance would be NaN while their pose is accepted)."""
    a = 2.0
    t = 100 * S + np.arange(20, dtype=np.int64) * 100_000_000
    values = a * ((t - t[0]) * 1e-9) ** 2 / 2.0
    middle = (t[:-1] + t[1:]) // 2
    spreads = []
    for bad in (np.nan, np.inf, -np.inf):
        faulty = values.copy()
        faulty[10] = bad
        spreads.append(alignment_spread(streams_of(t, faulty), middle, timing_s=1e-3))
    usable = np.ones(len(middle), dtype=bool)
    usable[[9, 10]] = False  # the two brackets that hold the bad reading are not interpolated at all
    assert np.all(np.isfinite(spreads[0][usable]))
    assert np.array_equal(spreads[1][usable], spreads[0][usable]) and np.array_equal(spreads[2][usable], spreads[0][usable])
