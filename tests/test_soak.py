"""One minute of the soak (testkit/soak.py; `make soak` runs the hour): a field run at twenty times
the field rate is recorded with nothing lost and flat recorder memory, then replayed and built
into a dataset, every tracker sample accounted for."""

from __future__ import annotations

import math

from recorder.simulate import DEFAULT_RATES
from recorder.wire import Kind
from testkit.soak import FIELD_SCALE, MINUTE_S, soak

LEAK_BOUND_MB = 20.0  # 40 bytes kept per frame would show as 21 MB in this minute (528,000 frames)


def test_a_minute_at_twenty_times_the_field_rate(trained, tmp_path):
    report = soak(1.0, tmp_path, trained["registry"], trained["version"])

    field_rate = sum(
        rate * (4 if kind is Kind.ANCHOR else 2 if kind is Kind.INCLINOMETER else 1) for kind, rate in DEFAULT_RATES.items()
    )
    assert report.frames_per_s == FIELD_SCALE * field_rate
    assert report.sent == int(MINUTE_S * report.frames_per_s)
    assert (report.recorded, report.lost, report.rejected) == (report.sent, 0, 0)
    assert report.recorder_growth_mb < LEAK_BOUND_MB, report.recorder_rss_mb

    tracker_frames = int(MINUTE_S * DEFAULT_RATES[Kind.TRACKER] * FIELD_SCALE)
    assert sum(r["samples"] for r in report.replays) == tracker_frames
    # A file holds a contiguous stretch of time, so a tracker sample lacks a reading on one side
    # only within one period of the slowest stream of the file's start or end: at most
    # ceil(tracker rate / slowest rate) samples per edge, reported as invalid input. Every
    # other sample converges on the published trajectory.
    per_edge = math.ceil(DEFAULT_RATES[Kind.TRACKER] / min(DEFAULT_RATES.values()))
    unbracketed = 2 * len(report.replays) * per_edge
    assert sum(r["converged"] for r in report.replays) >= tracker_frames - unbracketed
    assert tracker_frames - unbracketed <= report.build["samples"] <= tracker_frames
