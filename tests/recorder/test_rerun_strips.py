"""`strips` builds the LineStrip2D array Rerun's own conversion builds from the same points, to the bit."""

from __future__ import annotations

import numpy as np
import pytest
import rerun as rr

from recorder.rerun_scene import strips


@pytest.mark.parametrize("shape", [(0, 2), (1, 2), (7, 5), (300, 33)])
def test_strips_are_the_array_rerun_makes_of_them(shape):
    points = np.random.default_rng(1).normal(size=(*shape, 2)) * 3.0  # finite: only finite rows are sent
    assert strips(points).equals(rr.components.LineStrip2DBatch(points).as_arrow_array())
