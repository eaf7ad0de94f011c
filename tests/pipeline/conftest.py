"""Recorded field logs for the pipeline tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.pipeline.helpers import record_run


@pytest.fixture(scope="session")
def field_logs(tmp_path_factory) -> dict[str, Path]:
    """Three short clean runs: two with the reference tracker, one without."""
    folder = tmp_path_factory.mktemp("logs")
    return {
        "walk": record_run(folder / "a", "walk", 2.0, 1),
        "zigzag": record_run(folder / "b", "zigzag", 2.0, 2),
        "untracked": record_run(folder / "c", "line", 1.0, 3, tracker=False),
    }
