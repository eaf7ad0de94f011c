"""The reader's guard against time going backwards in a log."""

from __future__ import annotations

import numpy as np

from recorder.reader import BACKWARDS_TOLERANCE_NS, forward_in_time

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
