"""Calibration recovers a perturbed geometry from samples with reference poses."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kinematics.robot import Robot
from kinematics.robot_config import load_robot_config
from kinematics.workspace import random_poses
from pipeline.calibrate import NAMES, calibrate, parameters, robot_yaml, with_parameters
from pipeline.recipe import load_recipe
from pipeline.sources import SourceError, field_samples, to_paper_text
from pipeline.store import BuildOptions, Store
from tests.conftest import PAPER_YAML, random_configs
from tests.pipeline.helpers import record_run, write_recipe

NOISE_M = 1e-5  # the encoders' resolution


def perturbed_truth(seed: int):
    nominal = load_robot_config(PAPER_YAML)
    rng = np.random.default_rng(seed)
    delta = np.concatenate([rng.uniform(-0.02, 0.02, 4), rng.uniform(-0.005, 0.005, 8), rng.uniform(-0.005, 0.005, 4)])
    return nominal, with_parameters(nominal, parameters(nominal) + delta)


def field_like_samples(truth, recorded_with, n: int, seed: int):
    """What a run with a tracker gives: reference poses, configurations, and the lengths the
    winch encoders report (true geometry and offsets, quantised noise), read with the drawing's
    calibration."""
    rng = np.random.default_rng(seed)
    robot = Robot(truth)
    q = random_configs(robot, n, rng)
    poses = random_poses(robot, q, seed=rng, min_tension_factor=0.05, min_cable_m=0.05)
    raw = robot.inverse(poses, q) + parameters(truth)[12:16] + rng.normal(0.0, NOISE_M, (n, 4))
    return q, raw - parameters(recorded_with)[12:16], poses


def test_recovers_the_perturbation_to_what_the_noise_allows():
    nominal, truth = perturbed_truth(1)
    q, lengths, poses = field_like_samples(truth, nominal, 2000, 2)
    result = calibrate(nominal, q, lengths, poses)
    error = result.parameters - parameters(truth)
    # Each parameter within 4.5 of its own standard deviation (about 1 in 150,000 by chance).
    assert np.all(np.abs(error) <= 4.5 * result.std), dict(zip(NAMES, error / result.std))
    assert np.max(result.std) < 1e-4
    assert np.sqrt(np.mean(result.residual_before**2)) > 100 * NOISE_M
    assert np.sqrt(np.mean(result.residual_after**2)) == pytest.approx(NOISE_M, rel=0.1)
    assert result.poorly_determined == []


def test_a_platform_that_barely_moved_leaves_parameters_poorly_determined():
    """Samples around one pose cannot tell attachment points from length offsets; the fit says
    so instead of claiming precise values."""
    nominal, truth = perturbed_truth(3)
    rng = np.random.default_rng(4)
    robot = Robot(truth)
    q = np.tile(robot.nominal_configuration(), (60, 1))
    centre = random_poses(robot, robot.nominal_configuration(), seed=rng, count=1, min_tension_factor=0.2)
    poses = centre + rng.normal(0, [0.002, 0.002, 0.002], (60, 3))
    lengths = robot.inverse(poses, q) + parameters(truth)[12:16] + rng.normal(0, NOISE_M, (60, 4))
    result = calibrate(nominal, q, lengths, poses)
    assert len(result.poorly_determined) >= 4


def test_calibrate_command_writes_a_robot_file_that_fits(tmp_path):
    nominal, truth = perturbed_truth(5)
    q, lengths, poses = field_like_samples(truth, nominal, 800, 6)
    text = tmp_path / "field.txt"
    np.savetxt(text, to_paper_text(q, lengths, poses), fmt="%.12g")
    out = tmp_path / "calibrated.yaml"
    run = subprocess.run(
        [
            str(Path(sys.executable).parent / "pipeline"),
            "calibrate",
            str(PAPER_YAML),
            "--paper-txt",
            str(text),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    assert "RMS" in run.stderr and str(out) in run.stdout
    calibrated = load_robot_config(out)
    assert np.allclose(parameters(calibrated), parameters(truth), atol=3e-4)
    assert dataclasses.replace(calibrated, name=nominal.name).content_hash != nominal.content_hash


def test_calibration_from_recorded_runs_of_a_perturbed_robot(tmp_path):
    """The field journey: the robot on the bridge differs from the drawing; the simulator plays
    the real geometry, the recorder logs with the drawing's calibration, and calibrating on the
    logs gives back the real geometry."""
    _nominal, truth = perturbed_truth(7)
    real = tmp_path / "real.yaml"
    real.write_text(robot_yaml(truth))
    logs = [
        record_run(tmp_path / name, name, 6.0, seed=20 + k, simulated_robot=real) for k, name in enumerate(("line", "zigzag"))
    ]
    robot = Robot.from_yaml(PAPER_YAML)
    samples = [field_samples(log, robot, max_gap_s=0.25, strict=True) for log in logs]
    q, lengths, poses = (np.concatenate([getattr(x, k) for x in samples]) for k in ("q", "lengths", "poses"))
    result = calibrate(robot.config, q, lengths, poses)
    error = result.parameters - parameters(truth)
    # Two runs at the published configuration pin the geometry to millimetres; the fit's own
    # standard deviations say how well, and the truth lies within them.
    assert np.all(np.abs(error) <= 4.5 * result.std), dict(zip(NAMES, error / result.std))
    assert np.max(np.abs(error)) < 0.01
    assert np.sqrt(np.mean(result.residual_before**2)) > 1e-3
    assert np.sqrt(np.mean(result.residual_after**2)) < 3 * NOISE_M
    # The calibrated robot becomes the recipe's: the same logs are converted to its calibration.
    calibrated = tmp_path / "calibrated.yaml"
    calibrated.write_text(robot_yaml(result.robot))
    recipe = load_recipe(write_recipe(tmp_path, "on-calibrated-robot", robot=str(calibrated)))
    with pytest.raises(SourceError, match="--recalibrate converts"):
        Store(tmp_path / "store").build(recipe, BuildOptions(logs=tuple(logs), synthetic=False))
    manifest, _ = Store(tmp_path / "store").build(recipe, BuildOptions(logs=tuple(logs), synthetic=False, recalibrate=True))
    table = Store(tmp_path / "store").table(manifest["id"])
    columns = {name: table.column(name).to_numpy() for name in table.column_names}
    q = np.column_stack([columns[c] for c in ("u1", "u2", "u3", "u4", "alpha", "beta")])
    lengths = np.column_stack([columns[c] for c in ("l1", "l2", "l3", "l4")])
    poses = np.column_stack([columns[c] for c in ("x", "y", "phi")])
    fitted = Robot(result.robot).inverse(poses, q) - lengths
    drawn = robot.inverse(poses, q) - lengths
    assert np.sqrt(np.mean(fitted**2)) < 3 * NOISE_M < np.sqrt(np.mean(drawn**2)) / 30
