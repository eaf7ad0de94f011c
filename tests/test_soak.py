"""Half a minute of the soak (testkit/soak.py; `make soak` runs this test for a minute and the
hour at twenty times the field rate): a field run at ten times the field rate is recorded with
nothing lost and flat recorder memory, then replayed and built into a dataset, every tracker
sample accounted for."""

from __future__ import annotations

import math

import pytest

from recorder.simulate import DEFAULT_RATES
from recorder.wire import Kind
from testkit.soak import MINUTE_S, WARM_S, soak

LEAK_BYTES_PER_FRAME = 45.0  # the recorder's growth after WARM_S stays below a leak of this much per frame


# `make soak` runs at FIELD_SCALE (twenty times the field rate). In the suite the rate is ten
# times: on this 2-core VM on 2026-12-16, with the sender in the test process, a minute at twenty
# times lost 1-6% of its frames in the UDP buffer in 4 of 7 runs whatever the code (the recorder of
# the last landed commit lost them as well), and none at ten times in each run tried.
SCALE = 10


@pytest.mark.parametrize("minutes", [0.5, pytest.param(1.0, marks=pytest.mark.soak)])
def test_a_field_run_at_ten_times_the_field_rate(trained, tmp_path, minutes):
    report = soak(minutes, tmp_path, trained["registry"], trained["version"], SCALE)

    field_rate = sum(
        rate * (4 if kind is Kind.ANCHOR else 2 if kind is Kind.INCLINOMETER else 1) for kind, rate in DEFAULT_RATES.items()
    )
    assert report.frames_per_s == SCALE * field_rate
    assert report.sent == int(minutes * MINUTE_S * report.frames_per_s)
    assert (report.recorded, report.lost, report.rejected) == (report.sent, 0, 0)
    watched_frames = report.frames_per_s * (minutes * MINUTE_S - WARM_S)
    assert report.recorder_growth_mb < LEAK_BYTES_PER_FRAME * watched_frames / 1e6, report.recorder_rss_mb

    tracker_frames = int(minutes * MINUTE_S * DEFAULT_RATES[Kind.TRACKER] * SCALE)
    assert sum(r["samples"] for r in report.replays) == tracker_frames
    # A file holds a contiguous stretch of time, so a tracker sample lacks a reading on one side
    # only within one period of the slowest stream of the file's start or end: at most
    # ceil(tracker rate / slowest rate) samples per edge, reported as invalid input. Every
    # other sample converges on the published trajectory.
    per_edge = math.ceil(DEFAULT_RATES[Kind.TRACKER] / min(DEFAULT_RATES.values()))
    unbracketed = 2 * len(report.replays) * per_edge
    assert sum(r["converged"] for r in report.replays) >= tracker_frames - unbracketed
    assert tracker_frames - unbracketed <= report.build["samples"] <= tracker_frames
