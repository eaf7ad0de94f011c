"""The Rerun recording and the error figure of a replay, read back with rerun-sdk and matplotlib."""

from __future__ import annotations

import dataclasses
import socket
from collections import defaultdict
from pathlib import Path
from urllib.parse import urlsplit

import matplotlib.image
import numpy as np
import pytest
from rerun.chunk import RrdReader

from kinematics.fk import Verdict
from kinematics.paper import PAPER_ROBOT, published_trajectory
from kinematics.robot import Robot
from replay import figure, view
from replay.results import ReplayResult

NETWORK_OFFSET = np.array([0.002, -0.003, np.radians(1.5)])
CASCADE_OFFSET = np.array([1e-4, -2e-4, np.radians(0.01)])
NOT_CONVERGED_ROWS = [7, 21]
STEP = 10
PERIOD_NS = 20_000_000


@pytest.fixture(scope="module")
def paper_robot() -> Robot:
    return Robot.from_yaml(PAPER_ROBOT)


def replay_result(robot: Robot, with_reference: bool = True) -> ReplayResult:
    """The published trajectory in the published configuration, with known estimation errors."""
    poses = published_trajectory()
    n = len(poses)
    config = robot.nominal_configuration()
    q = np.column_stack([robot.inverse(poses, config), np.broadcast_to(config, (n, 6))])
    cascade = poses + CASCADE_OFFSET
    cascade[NOT_CONVERGED_ROWS] = np.nan
    verdict = np.full(n, Verdict.CONVERGED, dtype=np.int8)
    verdict[NOT_CONVERGED_ROWS] = Verdict.NOT_CONVERGED
    network = poses + NETWORK_OFFSET
    return ReplayResult(
        name="published-trajectory",
        time_ns=1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * PERIOD_NS,
        q=q,
        network=network,
        cascade=cascade,
        verdict=verdict,
        residual=np.linspace(1e-12, 1e-10, n),
        iterations=np.arange(n) % 7 + 1,
        solve_seconds=np.full(n, 25e-6),
        start=network,
        covariance=np.where(verdict[:, None, None] == Verdict.CONVERGED, np.eye(3) * 1e-8, np.nan),
        statistic=np.linspace(0.0, 2.0, n),
        stage=np.zeros(n, dtype=np.int8),
        reference=poses if with_reference else None,
    )


class Recording:
    """Every chunk of an .rrd, by entity: static rows and temporal rows keyed by sample."""

    def __init__(self, path: Path) -> None:
        reader = RrdReader(path)
        self.static: dict[str, dict] = defaultdict(dict)
        self.temporal: dict[str, dict[int, dict]] = defaultdict(dict)
        self.seconds: dict[int, float] = {}
        for chunk in reader.stream().to_chunks():
            rows = chunk.to_record_batch().to_pylist()
            for row in rows:
                row.pop("rerun.controls.RowId")
                if chunk.is_static:
                    self.static[chunk.entity_path].update(row)
                else:
                    self.seconds[row["sample"]] = row["time"].total_seconds()
                    self.temporal[chunk.entity_path].setdefault(row.pop("sample"), {}).update(row)
        self.blueprint = [
            row for store in reader.blueprints() for chunk in reader.stream(store=store).to_chunks() for row in _with_path(chunk)
        ]

    @property
    def entities(self) -> set[str]:
        return set(self.static) | set(self.temporal)

    def at(self, entity: str, component: str, sample: int):
        return self.temporal[entity][sample][component]

    def series(self, entity: str) -> dict[int, float]:
        return {k: row["Scalars:scalars"][0] for k, row in self.temporal[entity].items()}


def _with_path(chunk) -> list[dict]:
    return [{"path": chunk.entity_path, **row} for row in chunk.to_record_batch().to_pylist()]


@pytest.fixture(scope="module")
def recorded(paper_robot: Robot, tmp_path_factory) -> tuple[ReplayResult, Recording]:
    result = replay_result(paper_robot)
    path = view.write_recording(tmp_path_factory.mktemp("rrd") / "replay.rrd", paper_robot, result)
    return result, Recording(path)


@pytest.fixture(scope="module")
def recorded_without_reference(paper_robot: Robot, tmp_path_factory) -> tuple[ReplayResult, Recording]:
    result = replay_result(paper_robot, with_reference=False)
    path = view.write_recording(tmp_path_factory.mktemp("rrd") / "replay.rrd", paper_robot, result)
    return result, Recording(path)


def outline(pose: np.ndarray) -> np.ndarray:
    """B_1..B_4 of the published platform rotated by phi and moved to (x, y), closed."""
    b = np.array([[-0.095, -0.095], [0.095, -0.095], [0.095, 0.095], [-0.095, 0.095], [-0.095, -0.095]])
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return b @ np.array([[c, s], [-s, c]]) + pose[:2]


def test_scene_and_series_entities_exist(recorded):
    _, rec = recorded
    expected = {
        "/scene/stay_cables",
        "/scene/anchors",
        "/scene/cables",
        "/series/residual_m",
        "/series/iterations",
        "/series/solve_time_us",
        "/series/verdict",
    }
    for name in ("reference", "network", "cascade"):
        expected |= {f"/scene/{name}/platform", f"/scene/{name}/trajectory", f"/scene/{name}/position"}
    for name in ("network", "cascade"):
        expected |= {f"/series/error/{axis}/{name}" for axis in ("x_mm", "y_mm", "phi_deg")}
    assert expected <= rec.entities


def test_timelines_are_seconds_and_samples(recorded):
    result, rec = recorded
    assert sorted(rec.seconds) == list(range(len(result)))
    assert rec.seconds[STEP] == pytest.approx(STEP * PERIOD_NS * 1e-9)


def test_platform_outlines_are_the_rotated_attachment_points(recorded):
    result, rec = recorded
    for name, poses in (("reference", result.reference), ("network", result.network), ("cascade", result.cascade)):
        (strip,) = rec.at(f"/scene/{name}/platform", "LineStrips2D:strips", STEP)
        np.testing.assert_allclose(np.array(strip), outline(poses[STEP]), atol=1e-6)


def test_colours_are_the_papers(recorded):
    _, rec = recorded
    packed = {
        name: rec.static[f"/scene/{name}/platform"]["LineStrips2D:colors"][0] for name in ("reference", "network", "cascade")
    }
    (r, g, b), black, red = ([(c >> shift) & 255 for shift in (24, 16, 8)] for c in packed.values())
    assert b > max(r, g) and black == [0, 0, 0] and red[0] > max(red[1:])


def test_anchors_and_cables_follow_the_configuration(recorded, paper_robot):
    result, rec = recorded
    anchors = paper_robot.anchors(result.q[STEP, 4:])[0]
    np.testing.assert_allclose(np.array(rec.at("/scene/anchors", "Points2D:positions", STEP)), anchors, atol=1e-6)
    cables = np.array(rec.at("/scene/cables", "LineStrips2D:strips", STEP))
    np.testing.assert_allclose(cables[:, 0], anchors, atol=1e-6)
    np.testing.assert_allclose(cables[:, 1], outline(result.reference[STEP])[:4], atol=1e-6)
    lengths = np.linalg.norm(cables[:, 1] - cables[:, 0], axis=1)
    np.testing.assert_allclose(lengths, result.q[STEP, :4], atol=1e-6)


def test_stay_cables_pass_every_anchor(recorded, paper_robot):
    result, rec = recorded
    stays = np.array(rec.at("/scene/stay_cables", "LineStrips2D:strips", STEP))
    anchors = paper_robot.anchors(result.q[STEP, 4:])[0]
    for anchor, column in zip(anchors, paper_robot.angle_column):
        start, end = stays[column]
        along = np.dot(anchor - start, end - start) / np.dot(end - start, end - start)
        assert 0.0 <= along < 1.0
        np.testing.assert_allclose(start + along * (end - start), anchor, atol=1e-6)


def test_error_series_are_the_constructed_offsets(recorded):
    result, rec = recorded
    scale = np.array([1e3, 1e3, np.degrees(1.0)])
    for name, offset, missing in (("network", NETWORK_OFFSET, []), ("cascade", CASCADE_OFFSET, NOT_CONVERGED_ROWS)):
        for axis, expected in zip(("x_mm", "y_mm", "phi_deg"), offset * scale):
            series = rec.series(f"/series/error/{axis}/{name}")
            assert sorted(series) == [k for k in range(len(result)) if k not in missing]
            np.testing.assert_allclose(list(series.values()), expected, atol=1e-6)


def test_solver_series_are_logged_per_sample(recorded):
    result, rec = recorded
    assert rec.series("/series/residual_m")[STEP] == pytest.approx(result.residual[STEP])
    assert rec.series("/series/iterations")[STEP] == result.iterations[STEP]
    assert rec.series("/series/solve_time_us")[STEP] == pytest.approx(25.0)
    verdicts = rec.series("/series/verdict")
    assert [k for k, v in verdicts.items() if v != Verdict.CONVERGED] == NOT_CONVERGED_ROWS


def test_no_cascade_pose_where_it_did_not_converge(recorded):
    result, rec = recorded
    for k in NOT_CONVERGED_ROWS:
        assert rec.at("/scene/cascade/platform", "LineStrips2D:strips", k) == []
        assert rec.at("/scene/cascade/position", "Points2D:positions", k) == []
        assert "NOT_CONVERGED" in rec.at("/scene/network/platform", "LineStrips2D:labels", k)[0]
    assert rec.at("/scene/network/platform", "LineStrips2D:labels", STEP) == ["network"]
    segments = rec.temporal["/scene/cascade/trajectory"]
    assert not set(segments) & {k for r in NOT_CONVERGED_ROWS for k in (r, r + 1)}
    assert len(segments) == len(result) - 1 - 2 * len(NOT_CONVERGED_ROWS)


def test_blueprint_puts_the_scene_beside_time_series(recorded):
    _, rec = recorded
    kind = "ViewBlueprint:class_identifier"
    views = [row[kind][0] for row in rec.blueprint if kind in row]
    assert views.count("2D") == 1 and views.count("TimeSeries") == 7
    ranges = {row["path"].split("/overrides/")[1] for row in rec.blueprint if "VisibleTimeRanges:ranges" in row}
    assert ranges == {f"scene/{name}/trajectory/visualizers" for name in ("reference", "network", "cascade")}


def test_without_reference_no_reference_entities_nor_errors_and_a_note(recorded_without_reference):
    _, rec = recorded_without_reference
    assert not [e for e in rec.entities if "reference" in e or e.startswith("/series/error")]
    assert rec.static["/note"]["TextDocument:text"] == [view.NO_REFERENCE_NOTE]
    assert "/scene/cascade/platform" in rec.entities
    cables = rec.temporal["/scene/cables"]
    assert all(cables[k]["LineStrips2D:strips"] == [] for k in NOT_CONVERGED_ROWS)
    assert len(cables[STEP]["LineStrips2D:strips"]) == 4


def test_recording_can_be_written_twice_in_one_process(paper_robot, tmp_path):
    result = replay_result(paper_robot)
    first = Recording(view.write_recording(tmp_path / "a.rrd", paper_robot, result))
    second = Recording(view.write_recording(tmp_path / "b.rrd", paper_robot, result))
    assert first.entities == second.entities


def test_an_empty_replay_writes_a_recording_and_a_figure(paper_robot, tmp_path):
    full = replay_result(paper_robot)
    empty = dataclasses.replace(
        full,
        **{f.name: getattr(full, f.name)[:0] for f in dataclasses.fields(full) if isinstance(getattr(full, f.name), np.ndarray)},
    )
    rec = Recording(view.write_recording(tmp_path / "empty.rrd", paper_robot, empty))
    assert not rec.temporal
    assert figure.error_figure(tmp_path / "empty.png", empty).stat().st_size > 0


@pytest.mark.parametrize("with_reference", [True, False])
def test_error_figure_is_a_png(paper_robot, tmp_path, with_reference):
    path = figure.error_figure(tmp_path / "errors.png", replay_result(paper_robot, with_reference))
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
    width, height = (int(v * figure.DPI) for v in figure.FIGSIZE_IN)
    assert matplotlib.image.imread(path).shape[:2] == (height, width)


def test_serve_listens_on_loopback(paper_robot, tmp_path):
    path = view.write_recording(tmp_path / "replay.rrd", paper_robot, replay_result(paper_robot))
    try:
        url = view.open_viewer(path, spawn=False, serve=True)
        parts = urlsplit(url)
        assert parts.hostname == "127.0.0.1" and "rerun%2Bhttp%3A%2F%2F127.0.0.1" in parts.query
        with socket.create_connection((parts.hostname, parts.port), timeout=5):
            pass
    finally:
        view.stop_serving()
    with pytest.raises(OSError), socket.create_connection((parts.hostname, parts.port), timeout=1):
        pass


def test_neither_spawn_nor_serve_opens_nothing(paper_robot, tmp_path):
    path = view.write_recording(tmp_path / "replay.rrd", paper_robot, replay_result(paper_robot))
    assert view.open_viewer(path, spawn=False, serve=False) is None
