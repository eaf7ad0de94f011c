"""A source's clock offset estimate (kept up to date frame by frame rather than recomputed) stays the smallest
receive-minus-source difference of this second and the last CLOCK_WINDOW_S, however the seconds roll and the clock jumps."""

from __future__ import annotations

import math

from hypothesis import example, given, settings
from hypothesis import strategies as st

from recorder.ingest import CLOCK_JUMP_NS, CLOCK_WINDOW_S, SourceStats

MS = 1_000_000
jitter = st.integers(-50 * MS, 50 * MS)
jump = st.integers(-3 * CLOCK_JUMP_NS, 3 * CLOCK_JUMP_NS)
step = st.one_of(st.none(), jitter, jitter, jitter, st.none(), jitter, jitter, jitter, jump)  # seconds of frames, rare jumps


@settings(max_examples=300, deadline=None)
@given(st.lists(step, max_size=300))
@example([MS, None, *[5 * MS, None] * CLOCK_WINDOW_S])  # the smallest difference leaves the window
def test_the_offset_is_the_smallest_difference_of_the_last_seconds(steps):
    """Each step is one frame's difference (receive clock minus source clock), or None: a second ends."""
    stats = SourceStats()
    seconds: list[list[int]] = [[]]  # the differences of each second since the source clock last jumped, this one last
    for difference in steps:
        if difference is None:
            stats.roll_second()
            seconds.append([])
        elif stats.observe_clock(difference, 0) is None:
            seconds[-1].append(difference)
        else:
            seconds = [[difference]]
        kept = [min(second) for second in seconds[:-1] if second][-CLOCK_WINDOW_S:]
        assert stats.offset_ns() == min([*kept, *seconds[-1]], default=math.inf)
