"""The Rerun recording and the error figure of a replay, read back with rerun-sdk and matplotlib."""

from __future__ import annotations

import dataclasses
import shutil
import socket
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from urllib.parse import parse_qs, urlsplit
from urllib.request import urlopen

import matplotlib.image
import numpy as np
import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader

from kinematics.fk import Verdict
from kinematics.paper import PAPER_ROBOT, published_trajectory
from kinematics.robot import Robot
from replay import figure, view
from replay.outputs import write_parquet
from replay.results import ReplayResult

NETWORK_OFFSET = np.array([0.002, -0.003, np.radians(1.5)])
CASCADE_OFFSET = np.array([1e-4, -2e-4, np.radians(0.01)])
BASELINE_OFFSET = np.array([-0.004, 0.0, 0.0])
NOT_CONVERGED_ROWS = [7, 21]
BASELINE_FAILED_ROWS = [3, 4]
STEP = 10
PERIOD_NS = 20_000_000
THRESHOLD = 15.1  # the acceptance test's largest accepted T (chi-square(1) at a false alarm of 1e-4)


@pytest.fixture(scope="module")
def paper_robot() -> Robot:
    return Robot.from_yaml(PAPER_ROBOT)


def replay_result(robot: Robot, with_reference: bool = True, with_baseline: bool = False) -> ReplayResult:
    """The published trajectory in the published configuration, with known estimation errors (and a random-start
    baseline off by BASELINE_OFFSET that did not converge on BASELINE_FAILED_ROWS)."""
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
        start=np.zeros(n, dtype=np.int8),
        covariance=np.where(verdict[:, None, None] == Verdict.CONVERGED, np.eye(3) * 1e-8, np.nan),
        statistic=np.linspace(0.0, 2.0, n),
        stage=np.zeros(n, dtype=np.int8),
        reference=poses if with_reference else None,
        baseline=poses + BASELINE_OFFSET if with_baseline else None,
        baseline_verdict=np.where(np.isin(np.arange(n), BASELINE_FAILED_ROWS), Verdict.SINGULAR, Verdict.CONVERGED)
        if with_baseline
        else None,
        threshold=THRESHOLD,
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
        "/scene/no_pose",
        "/scene/suspect_cable",
        "/scene/legend",
        "/scene/frame",
        "/follow",
        "/audit/worst_moments",
        "/series/position_error_mm/network",
        "/series/phi_error_deg/network",
        "/series/cascade_error/position_um",
        "/series/cascade_error/phi_mdeg",
        "/series/residual_um",
        "/series/cable_residual_um/l1",
        "/series/std/position_um",
        "/scene/cascade/uncertainty",
        "/series/iterations",
        "/series/solve_time_us",
        "/series/verdict",
    }
    for name in ("reference", "network", "cascade"):
        expected |= {f"/scene/{name}/platform", f"/scene/{name}/trajectory", f"/scene/{name}/position"}
    assert expected <= rec.entities
    assert not [e for e in rec.entities if "baseline" in e]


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
    """Position error norm and phi error, the network's in mm and deg, the cascade's in um and mdeg on its own axis."""
    result, rec = recorded
    converged = [k for k in range(len(result)) if k not in NOT_CONVERGED_ROWS]
    for entity, expected, rows in (
        ("/series/position_error_mm/network", np.hypot(*NETWORK_OFFSET[:2]) * 1e3, list(range(len(result)))),
        ("/series/phi_error_deg/network", np.degrees(NETWORK_OFFSET[2]), list(range(len(result)))),
        ("/series/cascade_error/position_um", np.hypot(*CASCADE_OFFSET[:2]) * 1e6, converged),
        ("/series/cascade_error/phi_mdeg", np.degrees(CASCADE_OFFSET[2]) * 1e3, converged),
    ):
        series = rec.series(entity)
        assert sorted(series) == rows
        np.testing.assert_allclose(list(series.values()), expected, rtol=1e-6)


def test_solver_series_are_logged_per_sample(recorded):
    result, rec = recorded
    # The acceptance test: T of every sample beside the threshold it was held to.
    assert rec.series("/series/acceptance/statistic") == pytest.approx(dict(enumerate(result.statistic)))
    assert set(rec.series("/series/acceptance/threshold").values()) == {THRESHOLD}
    assert rec.series("/series/residual_um")[STEP] == pytest.approx(result.residual[STEP] * 1e6)
    assert rec.series("/series/iterations")[STEP] == result.iterations[STEP]
    assert rec.series("/series/solve_time_us")[STEP] == pytest.approx(25.0)
    verdicts = rec.series("/series/verdict")
    assert [k for k, v in verdicts.items() if v != Verdict.CONVERGED] == NOT_CONVERGED_ROWS


def test_the_cascades_uncertainty_is_drawn_to_scale(paper_robot, tmp_path):
    """The 3-sigma ellipse of the position covariance (every point at Mahalanobis distance 3) and the orientation
    band's two rays at phi -/+ 3 sigma, one platform radius long; nothing where the cascade has no pose."""
    result = replay_result(paper_robot)
    covariance = np.array([[4e-6, 1.5e-6, 0.0], [1.5e-6, 1e-6, 0.0], [0.0, 0.0, np.radians(2.0) ** 2]])
    converged = result.verdict == Verdict.CONVERGED
    result = dataclasses.replace(result, covariance=np.where(converged[:, None, None], covariance, np.nan))
    rec = Recording(view.write_recording(tmp_path / "replay.rrd", paper_robot, result))
    ellipse, *rays = (np.array(strip) for strip in rec.at("/scene/cascade/uncertainty", "LineStrips2D:strips", STEP))
    d = ellipse - result.cascade[STEP, :2]
    # float32 positions (~0.5 m, rounding 3e-8 m) on offsets of ~6 mm: d^2 to about 1e-5 relative
    np.testing.assert_allclose(np.einsum("pi,ij,pj->p", d, np.linalg.inv(covariance[:2, :2]), d), 9.0, rtol=1e-3)
    assert np.abs(np.diff(np.unwrap(np.arctan2(d[:, 1], d[:, 0])))).sum() == pytest.approx(2 * np.pi, rel=1e-3)
    for ray, sign in zip(rays, (-1.0, 1.0)):
        tip = ray[-1] - ray[0]
        np.testing.assert_allclose(ray[0], result.cascade[STEP, :2], atol=1e-6)
        assert np.hypot(*tip) == pytest.approx(paper_robot.platform_radius, rel=1e-5)
        assert np.arctan2(tip[1], tip[0]) == pytest.approx(result.cascade[STEP, 2] + sign * np.radians(6.0), abs=1e-5)
    for k in NOT_CONVERGED_ROWS:
        assert rec.at("/scene/cascade/uncertainty", "LineStrips2D:strips", k) == []
    std = rec.series("/series/std/position_um")
    assert sorted(std) == np.flatnonzero(converged).tolist()
    assert std[STEP] == pytest.approx(np.hypot(2e-3, 1e-3) * 1e6)
    assert rec.series("/series/std/phi_mdeg")[STEP] == pytest.approx(2000.0)


def test_per_cable_residuals_are_the_cascade_poses_lengths_minus_the_measured(recorded, paper_robot):
    result, rec = recorded
    converged = [k for k in range(len(result)) if k not in NOT_CONVERGED_ROWS]
    lengths = paper_robot.inverse(result.cascade[converged], result.q[converged, 4:])
    for cable in range(4):
        series = rec.series(f"/series/cable_residual_um/l{cable + 1}")
        assert sorted(series) == converged
        np.testing.assert_allclose(list(series.values()), (lengths[:, cable] - result.q[converged, cable]) * 1e6, rtol=1e-6)


def test_no_cascade_pose_where_it_did_not_converge_but_a_marker_where_the_platform_is(recorded):
    result, rec = recorded
    for k in NOT_CONVERGED_ROWS:
        assert rec.at("/scene/cascade/platform", "LineStrips2D:strips", k) == []
        assert rec.at("/scene/cascade/position", "Points2D:positions", k) == []
        assert rec.at("/scene/no_pose", "Points2D:labels", k) == ["no pose: not converged"]
        np.testing.assert_allclose(rec.at("/scene/no_pose", "Points2D:positions", k), [result.reference[k, :2]], atol=1e-6)
    assert rec.at("/scene/no_pose", "Points2D:positions", STEP) == []
    segments = rec.temporal["/scene/cascade/trajectory"]
    assert not set(segments) & {k for r in NOT_CONVERGED_ROWS for k in (r, r + 1)}
    assert len(segments) == len(result) - 1 - 2 * len(NOT_CONVERGED_ROWS)


def views(rec: Recording) -> dict[str, dict]:
    """Each view of the blueprint by its name: its class, origin and the blueprint rows of its properties."""
    found = {row["path"]: row for row in rec.blueprint if "ViewBlueprint:class_identifier" in row}
    return {
        row["ViewBlueprint:display_name"][0]: {
            "class": row["ViewBlueprint:class_identifier"][0],
            "origin": row["ViewBlueprint:space_origin"][0],
            **{k: v for other in rec.blueprint if other["path"].startswith(path + "/") for k, v in other.items() if v},
        }
        for path, row in found.items()
    }


def test_blueprint_an_overview_a_follow_view_the_worst_moments_and_five_rows_of_plots(recorded):
    _, rec = recorded
    shown = views(rec)
    assert sorted(v["class"] for v in shown.values()).count("2D") == 2
    assert [v["origin"] for v in shown.values() if v["class"] == "TextDocument"] == ["audit/worst_moments"]
    series = sorted(v["origin"] for v in shown.values() if v["class"] == "TimeSeries")
    assert series == sorted(
        [
            "series/position_error_mm",
            "series/phi_error_deg",
            "series/cascade_error",
            "series/acceptance",
            "series/residual_um",
            "series/cable_residual_um",
            "series/std",
            "series/iterations",
            "series/solve_time_us",
            "series/verdict",
        ]
    )
    right = [
        row for row in rec.blueprint if row.get("ContainerBlueprint:contents") and len(row["ContainerBlueprint:contents"]) == 5
    ]
    assert len(right) == 1  # three error plots, the solver's series as one row of tabs, the verdict
    assert all(not v["PlotLegend:visible"][0] for v in shown.values() if v["class"] == "TimeSeries")
    ranges = {row["path"].split("/overrides/")[1] for row in rec.blueprint if "VisibleTimeRanges:ranges" in row}
    assert ranges == {f"scene/{name}/trajectory/visualizers" for name in ("reference", "network", "cascade")}
    panels = {row["path"]: row["PanelBlueprint:state"][0] for row in rec.blueprint if "PanelBlueprint:state" in row}
    assert panels == {"/blueprint_panel": 2, "/selection_panel": 2}  # collapsed


def test_verdict_plot_has_a_fixed_range_over_every_verdict(recorded):
    _, rec = recorded
    (verdict,) = [v for v in views(rec).values() if v["origin"] == "series/verdict"]
    low, high = verdict["ScalarAxis:range"][0]
    assert low < min(Verdict) and high > max(Verdict) and verdict["ScalarAxis:zoom_lock"] == [True]
    assert all(f"{v.value} {v.name.lower().replace('_', ' ')}" in view.VERDICT_TITLE for v in Verdict)


def test_scene_is_drawn_y_up_in_fixed_bounds_around_the_workspace(recorded, paper_robot):
    """Rerun's 2D views draw +y down: the scene's transform mirrors y, and the overview's bounds (in the mirrored
    space) hold every anchor and platform corner of the replay."""
    result, rec = recorded
    assert rec.static["/scene"]["Transform3D:scale"] == [[1.0, -1.0, 1.0]]
    (overview,) = [v for v in views(rec).values() if v["origin"] == "/"]
    bounds = overview["VisualBounds2D:range"][0]
    (x0, x1), (y0, y1) = bounds["x_range"], bounds["y_range"]
    anchors = paper_robot.anchors(result.q[:, 4:]).reshape(-1, 2)
    corners = np.concatenate([outline(pose) for pose in result.reference])
    for x, y in np.concatenate([anchors, corners]):
        assert x0 < x < x1 and y0 < -y < y1
    assert overview["ViewContents:query"] == ["/scene/**"]


def test_follow_view_keeps_the_platform_at_its_centre(recorded, paper_robot):
    result, rec = recorded
    (follow,) = [v for v in views(rec).values() if v["origin"] == "/follow"]
    half = view.FOLLOW_PLATFORM_RADII * paper_robot.platform_radius
    assert follow["VisualBounds2D:range"][0] == {"x_range": [-half, half], "y_range": [-half, half]}
    x, y = result.reference[STEP, :2]
    np.testing.assert_allclose(rec.at("/follow", "Transform3D:translation", STEP), [[x, -y, 0.0]], atol=1e-6)


def test_legend_names_each_estimate_in_its_colour(recorded):
    _, rec = recorded
    legend = rec.static["/scene/legend"]
    assert legend["Points2D:labels"] == ["reference (tracker)", "network", "cascade"]
    packed = [rec.static[f"/scene/{name}/platform"]["LineStrips2D:colors"][0] for name in ("reference", "network", "cascade")]
    assert legend["Points2D:colors"] == packed


def test_reference_is_drawn_widest_and_under_the_estimates(recorded):
    """The reference's outline stays visible around an estimate drawn exactly on it."""
    _, rec = recorded
    width = {n: -rec.static[f"/scene/{n}/platform"]["LineStrips2D:radii"][0] for n in ("reference", "network", "cascade")}
    order = {n: rec.static[f"/scene/{n}/platform"]["LineStrips2D:draw_order"][0] for n in ("reference", "network", "cascade")}
    assert width["reference"] > max(width["network"], width["cascade"]) > 0  # negative radii: screen points
    assert order["reference"] < min(order["network"], order["cascade"])


def test_worst_moments_agree_with_the_parquet(paper_robot, tmp_path):
    result = replay_result(paper_robot)
    rng = np.random.default_rng(16)
    result = dataclasses.replace(
        result,
        network=result.network + rng.normal(0.0, 1e-3, result.network.shape),
        cascade=result.cascade + rng.normal(0.0, 1e-5, result.cascade.shape),
    )
    rec = Recording(view.write_recording(tmp_path / "replay.rrd", paper_robot, result))
    samples = pq.read_table(write_parquet(tmp_path / "samples.parquet", result)).to_pandas()
    (text,) = rec.static["/audit/worst_moments"]["TextDocument:text"]
    rows = [[cell.strip() for cell in line.strip("|").split("|")] for line in text.splitlines() if line.startswith("| ")]
    table = {}
    for what, when, sample, value in rows[1:]:
        table.setdefault(what, []).append((when, sample, value))
    seconds = (samples["time_ns"] - samples["time_ns"][0]) * 1e-9
    for name in ("network", "cascade"):
        error = np.hypot(samples[f"{name}_x"] - samples["reference_x"], samples[f"{name}_y"] - samples["reference_y"])
        worst = error.dropna().sort_values(ascending=False).index[: view.LARGEST]
        assert table[f"largest {name} position error"] == [
            (f"{seconds[k]:.3f}", str(k), f"{error[k] * 1e3:.4g} mm") for k in worst
        ]
    runs = [(f"{seconds[k]:.3f}", str(k), "1 sample") for k in samples.index[samples["verdict"] != "converged"]]
    assert table["no pose: not_converged"] == runs


def test_suspect_cable_is_ringed_at_its_anchor_and_named_in_the_worst_moments(paper_robot, tmp_path):
    result = replay_result(paper_robot)
    suspects = np.zeros(len(result), dtype=np.int8)
    suspects[NOT_CONVERGED_ROWS[0]] = 3
    result = dataclasses.replace(result, suspect_cable=suspects)
    rec = Recording(view.write_recording(tmp_path / "replay.rrd", paper_robot, result))
    k = NOT_CONVERGED_ROWS[0]
    anchor = paper_robot.anchors(result.q[k, 4:])[0, 2]
    np.testing.assert_allclose(rec.at("/scene/suspect_cable", "Points2D:positions", k), [anchor], atol=1e-6)
    assert rec.at("/scene/suspect_cable", "Points2D:labels", k) == ["suspect cable 3"]
    assert rec.at("/scene/suspect_cable", "Points2D:positions", NOT_CONVERGED_ROWS[1]) == []
    (text,) = rec.static["/audit/worst_moments"]["TextDocument:text"]
    assert f"| no pose: not_converged, suspect cable 3 | {result.seconds[k]:.3f} | {k} | 1 sample |" in text


def test_baseline_is_drawn_and_plotted_where_it_converged(paper_robot, tmp_path):
    result = replay_result(paper_robot, with_baseline=True)
    rec = Recording(view.write_recording(tmp_path / "replay.rrd", paper_robot, result))
    (strip,) = rec.at("/scene/baseline/platform", "LineStrips2D:strips", STEP)
    np.testing.assert_allclose(np.array(strip), outline(result.baseline[STEP]), atol=1e-6)
    for k in BASELINE_FAILED_ROWS:
        assert rec.at("/scene/baseline/platform", "LineStrips2D:strips", k) == []
    series = rec.series("/series/position_error_mm/baseline")
    assert sorted(series) == [k for k in range(len(result)) if k not in BASELINE_FAILED_ROWS]
    np.testing.assert_allclose(list(series.values()), np.hypot(*BASELINE_OFFSET[:2]) * 1e3, rtol=1e-6)
    assert "baseline (random-start NR)" in rec.static["/scene/legend"]["Points2D:labels"]
    assert any("baseline" in name for name in views(rec))


def test_without_reference_no_reference_entities_nor_errors_and_a_note(recorded_without_reference):
    _, rec = recorded_without_reference
    assert not [e for e in rec.entities if "reference" in e or e.startswith("/series/error")]
    assert rec.static["/audit/note"]["TextDocument:text"] == [view.NO_REFERENCE_NOTE]
    assert "/scene/cascade/platform" in rec.entities
    cables = rec.temporal["/scene/cables"]
    assert not set(cables) & set(NOT_CONVERGED_ROWS)  # no row: the viewer keeps the last cables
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


def test_serve_listens_on_loopback_and_serves_the_recording_as_a_file(paper_robot, tmp_path):
    path = view.write_recording(tmp_path / "replay.rrd", paper_robot, replay_result(paper_robot))
    try:
        url = view.open_viewer(path, spawn=False, serve=True)
        parts = urlsplit(url)
        (recording,) = parse_qs(parts.query)["url"]
        assert parts.hostname == "127.0.0.1" and recording.startswith("http://127.0.0.1:")
        with socket.create_connection((parts.hostname, parts.port), timeout=5):
            pass
        with urlopen(recording, timeout=5) as response:
            assert response.read() == path.read_bytes()
            assert response.headers["Access-Control-Allow-Origin"] == f"http://127.0.0.1:{parts.port}"
    finally:
        view.stop_serving()
    for port in (parts.port, urlsplit(recording).port):
        with pytest.raises(OSError), socket.create_connection(("127.0.0.1", port), timeout=1):
            pass


def test_neither_spawn_nor_serve_opens_nothing(paper_robot, tmp_path):
    path = view.write_recording(tmp_path / "replay.rrd", paper_robot, replay_result(paper_robot))
    assert view.open_viewer(path, spawn=False, serve=False) is None


@pytest.mark.skipif(shutil.which("chromium") is None, reason="needs Debian's chromium (apt-get install chromium); CI has none")
def test_a_browser_draws_the_scene(paper_robot, tmp_path):
    """scripts/view_check.py in headless Chromium: the web viewer loads the recording and draws the reference."""
    path = view.write_recording(tmp_path / "replay.rrd", paper_robot, replay_result(paper_robot))
    script = Path(__file__).parents[2] / "scripts" / "view_check.py"
    done = subprocess.run(
        [sys.executable, str(script), str(path), "--out", str(tmp_path / "shots"), "--shots", "1"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "shots" / "view-1.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
