"""The pose region of a recipe (`poses.region`): the wrench-closure workspace, every pose whose cables are within
their length limits, or a mix by shares; built for real into a store and read back."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from kinematics.robot import Robot
from kinematics.workspace import grid_poses
from pipeline.recipe import ConfigError, load_recipe
from pipeline.store import BuildOptions, Store
from pipeline.synthetic import EmptyWorkspace
from tests.conftest import PAPER_YAML
from tests.pipeline.helpers import write_recipe
from tests.pipeline.test_build import columns

BIN = Path(sys.executable).parent
ROBOT = Robot.from_yaml(PAPER_YAML)
NOMINAL = {"kind": "nominal"}
SAMPLE_SPLIT = {"fractions": [0.8, 0.1, 0.1], "group": "sample"}
COARSE_GRID = {"kind": "grid", "step_m": 0.04, "step_deg": 10.0, "min_tension_factor": 0.0, "min_cable_m": 0.0}
SIGMAS = 4.5  # a count this many binomial standard deviations off its expectation fails (1 in 150,000 by chance)


def built(tmp_path: Path, name: str, **changes) -> tuple[np.ndarray, np.ndarray]:
    """The poses (N, 3) and configurations (N, 6) of a recipe built for real."""
    store = Store(tmp_path / "store")
    manifest, _ = store.build(load_recipe(write_recipe(tmp_path, name, **changes)), BuildOptions(workers=1))
    table = store.table(manifest["id"])
    return columns(table, ("x", "y", "phi")), columns(table, ("u1", "u2", "u3", "u4", "alpha", "beta"))


def outside_wcw(poses: np.ndarray, configs: np.ndarray) -> np.ndarray:
    """Outside the wrench-closure workspace, by the tension factor (<= 0, or NaN where W is singular)."""
    return ~(ROBOT.tension_factor(poses, configs) > 0)


def within_limits(poses: np.ndarray, configs: np.ndarray, min_cable_m: float) -> np.ndarray:
    """Every cable within the robot file's length limits and the pose within its bounds."""
    lengths = ROBOT.inverse(poses, configs)
    lo, hi = ROBOT.pose_bounds(configs)
    low, high = max(ROBOT.length_limits[0], min_cable_m), ROBOT.length_limits[1]
    return np.all((lengths >= low) & (lengths <= high), axis=1) & np.all((poses >= lo) & (poses <= hi), axis=1)


def binomial_bound(n: float, p: float) -> float:
    return SIGMAS * np.sqrt(n * p * (1 - p))


def coarse_lattice() -> np.ndarray:
    """Every pose of COARSE_GRID's lattice in the pose bounds of the nominal configuration: multiples of the steps."""
    lo, hi = ROBOT.pose_bounds(ROBOT.nominal_configuration())
    steps = (0.04, 0.04, np.radians(10.0))
    axes = [step * np.arange(np.ceil(a / step - 1e-9), np.floor(b / step + 1e-9) + 1) for a, b, step in zip(lo[0], hi[0], steps)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def test_without_region_and_with_region_wrench_closure_a_recipe_is_the_same(tmp_path):
    absent = load_recipe(write_recipe(tmp_path, "a"))
    named = load_recipe(write_recipe(tmp_path, "a", poses__region="wrench-closure"))
    mapped = load_recipe(write_recipe(tmp_path, "a", poses__region={"wrench-closure": 1.0, "cable-limits": 0.0}))
    assert absent.content_hash == named.content_hash == mapped.content_hash
    assert "region" not in absent.content()["poses"]  # so the ids of recipes written before regions stay
    other = load_recipe(write_recipe(tmp_path, "a", poses__region="cable-limits"))
    assert other.content_hash != absent.content_hash and other.content()["poses"]["region"] == (("cable-limits", 1.0),)


def test_the_wrench_closure_grid_is_the_kinematics_grid(tmp_path):
    poses, _ = built(tmp_path, "wcw", configurations=NOMINAL, poses=COARSE_GRID, split=SAMPLE_SPLIT)
    expected = grid_poses(ROBOT, ROBOT.nominal_configuration(), 0.04, 10.0)
    assert np.array_equal(poses, expected)


@pytest.mark.parametrize("kind", ["random", "grid"])
def test_cable_limits_poses_are_within_the_limits_and_many_lie_outside_the_wcw(tmp_path, kind):
    poses_spec = (
        COARSE_GRID | {"region": "cable-limits", "min_cable_m": 0.05}
        if kind == "grid"
        else {
            "kind": "random",
            "per_configuration": 25,
            "min_tension_factor": 0.05,
            "min_cable_m": 0.05,
            "region": "cable-limits",
        }
    )
    changes = {"configurations": NOMINAL, "split": SAMPLE_SPLIT} if kind == "grid" else {}
    poses, configs = built(tmp_path, kind, poses=poses_spec, **changes)
    assert len(poses) >= 1000 and np.all(within_limits(poses, configs, 0.05))
    # The WCW of the published configuration is 2% of the pose box: most of these poses lie outside it.
    assert outside_wcw(poses, configs).mean() > 0.5
    if kind == "grid":  # every lattice pose within the limits, none left out
        assert within_limits(coarse_lattice(), configs[0], 0.05).sum() == len(poses)


def test_a_random_mix_holds_each_region_by_its_share(tmp_path):
    """Each pose draws its region: the poses outside the WCW are binomial with p = share x (the share of the
    cable-limits region outside the WCW), that share measured here by uniform draws of our own."""
    share, n = 0.3, 4000
    region = {"wrench-closure": 1 - share, "cable-limits": share}
    poses, configs = built(
        tmp_path,
        "mix",
        configurations=NOMINAL,
        poses={"kind": "random", "per_configuration": n, "min_tension_factor": 0.0, "min_cable_m": 0.0, "region": region},
        split=SAMPLE_SPLIT,
    )
    rng = np.random.default_rng(1)
    lo, hi = ROBOT.pose_bounds(configs[:1])
    box = lo + rng.random((200_000, 3)) * (hi - lo)
    box = box[within_limits(box, configs[0], 0.0)]
    p_out = outside_wcw(box, configs[0]).mean()  # 0.98: its own error (3e-4) is far below the spread below
    assert len(poses) == n and np.all(within_limits(poses, configs, 0.0))
    outside = outside_wcw(poses, configs).sum()
    assert abs(outside - n * share * p_out) < binomial_bound(n, share * p_out)


def test_a_grid_mix_draws_limit_poses_by_the_shares_each_pose_once(tmp_path):
    """A multinomial count per region, wrench-closure first; the cable-limits draw takes lattice poses not drawn
    already, so of its count a share (WCW poses left) / (region poses left) lands inside the WCW."""
    share, limit = 0.5, 600  # 300 of the 488 WCW poses of this lattice, 300 of the 21,000 others
    spec = COARSE_GRID | {"limit": limit, "region": {"wrench-closure": 1 - share, "cable-limits": share}}
    poses, configs = built(tmp_path, "gridmix", configurations=NOMINAL, poses=spec, split=SAMPLE_SPLIT)
    assert len(poses) == limit == len(np.unique(poses, axis=0))
    q = ROBOT.nominal_configuration()
    wcw = len(grid_poses(ROBOT, q, 0.04, 10.0))
    region = within_limits(coarse_lattice(), configs[0], 0.0).sum()
    first = limit * (1 - share)  # expected wrench-closure draws
    p_in = (wcw - first) / (region - first)
    expected_in = first + limit * share * p_in
    assert np.all(within_limits(poses, configs, 0.0))
    inside = (~outside_wcw(poses, configs)).sum()
    spread = np.hypot(binomial_bound(limit, 1 - share), binomial_bound(limit * share, p_in))
    assert abs(inside - expected_in) < spread


def test_a_grid_mix_asking_more_of_a_region_than_its_lattice_holds_is_refused(tmp_path):
    spec = COARSE_GRID | {"limit": 2000, "region": {"wrench-closure": 0.9, "cable-limits": 0.1}}  # 1,800 of 488
    recipe = load_recipe(write_recipe(tmp_path, "greedy", configurations=NOMINAL, poses=spec, split=SAMPLE_SPLIT))
    with pytest.raises(
        EmptyWorkspace, match=r"region wrench-closure's share of limit 2,000 is 1,\d{3} poses, the grid holds 488"
    ):
        Store(tmp_path / "store").build(recipe, BuildOptions(workers=1))
    assert not Store(tmp_path / "store").versions()


BAD_REGIONS = {
    "unknown name": ("everywhere", "poses.region: expected one of wrench-closure, cable-limits, got 'everywhere'"),
    "unknown region in a mix": ({"wcw": 1.0}, "poses.region.wcw: unknown key (allowed here: cable-limits, wrench-closure)"),
    "shares not summing to 1": ({"wrench-closure": 0.7, "cable-limits": 0.2}, "poses.region: expected shares summing to 1"),
    "negative share": ({"wrench-closure": 1.5, "cable-limits": -0.5}, "poses.region.wrench-closure: expected a share in [0, 1]"),
    "share not a number": ({"wrench-closure": "most"}, "poses.region.wrench-closure: expected a finite number"),
    "a list": (["wrench-closure"], "poses.region: expected a region (wrench-closure, cable-limits) or a mapping"),
    "empty mapping": ({}, "poses.region: expected a region (wrench-closure, cable-limits) or a mapping of regions to shares"),
}


@pytest.mark.parametrize("value, words", BAD_REGIONS.values(), ids=BAD_REGIONS)
def test_bad_regions_are_refused_naming_the_key(tmp_path, value, words):
    with pytest.raises(ConfigError) as refused:
        load_recipe(write_recipe(tmp_path, poses__region=value))
    assert words in str(refused.value)


def test_a_grid_mix_without_limit_is_refused_by_the_cli_in_one_line(tmp_path):
    spec = COARSE_GRID | {"region": {"wrench-closure": 0.5, "cable-limits": 0.5}}
    recipe = write_recipe(tmp_path, "nolimit", configurations=NOMINAL, poses=spec, split=SAMPLE_SPLIT)
    done = subprocess.run(
        [str(BIN / "pipeline"), "build-dataset", str(recipe), "--store", str(tmp_path / "store")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode != 0 and "Traceback" not in done.stderr
    assert f"{recipe}: poses.limit: a grid that mixes regions draws `limit` poses by their shares" in done.stderr
    assert not (tmp_path / "store").exists() or not any((tmp_path / "store").glob("[0-9a-f]*"))


def test_the_nightly_trains_on_the_widened_recipe_and_benchmarks_on_the_published_one():
    root = Path(__file__).resolve().parents[2] / "configs"
    nightly = yaml.safe_load((root / "retrain" / "nightly.yaml").read_text())
    wide = load_recipe(root / "retrain" / nightly["recipe"])
    paper = load_recipe(root / "retrain" / nightly["benchmark"]["recipe"])
    assert paper.name == "paper" and paper.poses.region == (("wrench-closure", 1.0),)
    assert dict(wide.poses.region) == {"wrench-closure": 0.7, "cable-limits": 0.3}
    # The same published grid otherwise: only the region differs.
    assert {k: v for k, v in wide.content()["poses"].items() if k != "region"} == paper.content()["poses"]
