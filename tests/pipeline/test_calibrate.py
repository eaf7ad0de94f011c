"""Calibration recovers a perturbed geometry and encoder constants from samples with reference
poses, finds a drawing a metre off, says what the samples cannot determine, and refuses samples
that no geometry fits."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kinematics.robot import Robot
from kinematics.robot_config import load_robot_config
from kinematics.workspace import random_poses
from pipeline import calibrate as calibration
from pipeline.calibrate import (
    NAMES,
    calibrate,
    folded,
    model_jacobian,
    model_lengths,
    parameters,
    residual_noise,
    robot_yaml,
    unfolded,
    with_parameters,
)
from pipeline.recipe import load_recipe
from pipeline.sources import SourceError, field_samples, paper_text_samples, to_paper_text
from pipeline.store import BuildOptions, Store
from recorder.calibration import Calibration as EncoderCalibration
from tests.conftest import PAPER_YAML, random_configs
from tests.pipeline.helpers import record_run, write_recipe

NOISE_M = 1e-5  # the encoders' resolution
LENGTH_NOISE = np.array([NOISE_M] * 4 + [0.0] * 9)  # the inputs' standard deviations: only the lengths are noisy
PIPELINE = Path(sys.executable).parent / "pipeline"


def perturbed_truth(seed: int, base_m: float = 0.02, attachments_m: float = 0.005):
    """The drawing, and the true values of its 22 calibrated constants: every one differs."""
    nominal = load_robot_config(PAPER_YAML)
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0.0, 2.0 * math.pi, 2)
    base = np.ravel([[math.cos(a), math.sin(a)] for a in angle]) * base_m
    delta = np.concatenate(
        [
            base,
            rng.uniform(-attachments_m, attachments_m, 8),
            rng.uniform(-0.005, 0.005, 4),
            rng.uniform(-0.005, 0.005, 4),
            np.radians(rng.uniform(-0.5, 0.5, 2)),
        ]
    )
    return nominal, parameters(nominal) + delta


def recorded(theta, drawing, q, poses, noise_m: float, rng):
    """What the sensors of the robot `theta` report of true configurations and poses, read with the
    drawing's constants: (recorded q, recorded lengths)."""
    true_lengths = Robot(with_parameters(drawing, theta)).inverse(poses, q)
    reading = (true_lengths + theta[12:16]) / theta[16:20] + rng.normal(0.0, noise_m, (len(q), 4))
    q_recorded = q.copy()
    q_recorded[:, 4:6] += theta[20:22]
    return q_recorded, reading - parameters(drawing)[12:16]


def field_like_samples(theta, drawing, n: int, seed: int, noise_m: float = NOISE_M, configurations: int | None = None):
    """What runs with a tracker give: reference poses, configurations (`configurations` distinct ones, or
    one per sample), and the lengths the winch encoders report, read with the drawing's calibration."""
    rng = np.random.default_rng(seed)
    robot = Robot(with_parameters(drawing, theta))
    q = random_configs(robot, configurations or n, rng)
    if configurations:
        q = q[rng.integers(0, configurations, n)]
    poses = random_poses(robot, q, seed=rng, min_tension_factor=0.05, min_cable_m=0.05)
    q_recorded, lengths = recorded(theta, drawing, q, poses, noise_m, rng)
    return q_recorded, lengths, poses


def run_calibrate(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(PIPELINE), "calibrate", *args], capture_output=True, text=True, timeout=300)


def test_the_fit_model_is_the_robot_and_its_jacobian_the_derivative():
    nominal, theta = perturbed_truth(11, base_m=0.5)
    q, lengths, poses = field_like_samples(theta, nominal, 50, 12)
    columns = Robot(nominal).angle_column
    q_model = q.copy()
    q_model[:, 4:6] -= theta[20:22]
    expected = Robot(with_parameters(nominal, theta)).inverse(poses, q_model)
    assert np.max(np.abs(model_lengths(columns, theta, q, poses) - expected)) < 1e-14
    raw = lengths + parameters(nominal)[12:16]

    def misfit(t):
        return model_lengths(columns, t, q, poses) - (raw * t[16:20] - t[12:16])

    jac = model_jacobian(columns, theta, q, poses, raw)
    for k in range(len(NAMES)):
        step = np.zeros(len(NAMES))
        step[k] = 1e-6
        numeric = (misfit(theta + step) - misfit(theta - step)) / 2e-6
        # Central differences err by h^2 times the third derivative (about 1/m^2): 1e-12; rounding eps/h: 1e-10.
        assert np.max(np.abs(jac[:, :, k] - numeric)) < 1e-8, NAMES[k]


EPS = np.finfo(float).eps


def test_a_folded_problem_keeps_the_normal_equations_and_the_cost():
    """Rows folded chunk by chunk into the QR triangle give J~^T J~ = J^T J, J~^T r~ = J^T r and |r~| = |r|:
    what scipy's trust-region steps and costs are made of. Householder QR is backward stable: each holds to a
    few hundred rounding errors of its terms' size."""
    rng = np.random.default_rng(8)
    jac = rng.normal(size=(1000, 6)) * np.logspace(0, 4, 6)  # columns of very different scales, as the parameters'
    res = rng.normal(size=1000)
    triangle = np.column_stack([np.eye(6), np.zeros(6)])
    for first in range(0, 1000, 37):
        triangle = folded(triangle, res[first : first + 37], jac[first : first + 37])
    small, compressed = unfolded(triangle)
    full, rhs = np.vstack([np.eye(6), jac]), np.append(np.zeros(6), res)
    scale = np.abs(full).T @ np.abs(full)
    assert np.all(np.abs(compressed.T @ compressed - full.T @ full) <= 1e3 * EPS * scale)
    assert np.all(np.abs(compressed.T @ small - full.T @ rhs) <= 1e3 * EPS * (np.abs(full).T @ np.abs(rhs)))
    assert small @ small == pytest.approx(rhs @ rhs, rel=1e3 * EPS)


def test_the_fit_does_not_depend_on_its_chunks(monkeypatch):
    nominal, theta = perturbed_truth(1)
    q, lengths, poses = field_like_samples(theta, nominal, 300, 2)
    whole = calibrate(nominal, q, lengths, poses, LENGTH_NOISE)
    monkeypatch.setattr(calibration, "CHUNK", 7)
    chunked = calibrate(nominal, q, lengths, poses, LENGTH_NOISE)
    # Both fits stop within scipy's xtol (1e-15, relative) of their optimum; the rounding of other chunks moves
    # that optimum by about 1e-8 of a standard deviation (measured on the bench's walks against the unfolded fit).
    assert np.all(np.abs(chunked.parameters - whole.parameters) <= 1e-6 * whole.std)
    np.testing.assert_allclose(chunked.std, whole.std, rtol=1e-9)
    assert chunked.statistic == pytest.approx(whole.statistic, rel=1e-12)


def test_recovers_the_perturbation_to_what_the_noise_allows():
    nominal, theta = perturbed_truth(1)
    q, lengths, poses = field_like_samples(theta, nominal, 2000, 2)
    result = calibrate(nominal, q, lengths, poses, LENGTH_NOISE)
    error = result.parameters - theta
    # Each parameter within 4.5 of its own standard deviation (about 1 in 150,000 by chance).
    assert np.all(np.abs(error) <= 4.5 * result.std), dict(zip(NAMES, error / result.std))
    assert np.max(result.std) < 1e-4
    assert np.sqrt(np.mean(result.residual_before**2)) > 100 * NOISE_M
    assert np.sqrt(np.mean(result.residual_after**2)) == pytest.approx(NOISE_M, rel=0.1)
    assert result.poorly_determined == [] and result.at_prior == []
    assert result.accepted


@pytest.mark.parametrize(("samples", "configurations", "seed"), [(15, 3, 21), (200, 4, 22), (2000, 8, 23)])
def test_a_drawing_a_metre_off_is_found(samples, configurations, seed):
    """Base points 0.5-1 m and attachments up to 10 cm from the drawing: the multi-start finds the
    geometry; the residual is at the noise and every determined parameter within 3 standard deviations."""
    nominal, theta = perturbed_truth(seed, base_m=0.5 + 0.5 * np.random.default_rng(seed).random(), attachments_m=0.1)
    q, lengths, poses = field_like_samples(theta, nominal, samples, seed + 100, 1e-6, configurations)
    result = calibrate(nominal, q, lengths, poses, np.array([1e-6] * 4 + [0.0] * 9))
    assert result.accepted
    assert np.sqrt(np.mean(result.residual_after**2)) < 2e-6
    determined = [k for k, name in enumerate(NAMES) if name not in result.poorly_determined]
    error = (result.parameters - theta)[determined] / result.std[determined]
    assert np.all(np.abs(error) <= 3.0), dict(zip(np.array(NAMES)[determined], error))
    assert {"alpha base x", "alpha base y", "beta base x", "beta base y"} <= set(result.moved)


def test_the_multi_start_finds_what_a_fit_from_the_drawing_misses(monkeypatch):
    """15 rows of one configuration, base points a metre off: a local fit from the drawing ends in a
    wrong minimum (3 of 30 such draws); the multi-start over the base points finds the geometry."""
    nominal, theta = perturbed_truth(2, base_m=1.0, attachments_m=0.1)
    q, lengths, poses = field_like_samples(theta, nominal, 15, 102, 1e-6, 1)
    noise = np.array([1e-6] * 4 + [0.0] * 9)
    monkeypatch.setattr(calibration, "STARTS_M", ())
    assert not calibrate(nominal, q, lengths, poses, noise).accepted
    monkeypatch.undo()
    result = calibrate(nominal, q, lengths, poses, noise)
    assert result.accepted
    determined = [k for k, name in enumerate(NAMES) if name not in result.poorly_determined]
    assert np.all(np.abs((result.parameters - theta)[determined]) <= 3.0 * result.std[determined])


def test_a_platform_that_barely_moved_leaves_parameters_poorly_determined():
    """Samples around one pose cannot tell attachment points from length offsets; the fit says
    so instead of claiming precise values, and keeps those at their priors."""
    nominal, theta = perturbed_truth(3)
    rng = np.random.default_rng(4)
    robot = Robot(with_parameters(nominal, theta))
    q = np.tile(robot.nominal_configuration(), (60, 1))
    centre = random_poses(robot, robot.nominal_configuration(), seed=rng, count=1, min_tension_factor=0.2)
    poses = centre + rng.normal(0, [0.002, 0.002, 0.002], (60, 3))
    q, lengths = recorded(theta, nominal, q, poses, NOISE_M, rng)
    result = calibrate(nominal, q, lengths, poses, LENGTH_NOISE)
    assert len(result.poorly_determined) >= 4 and result.at_prior
    assert np.all(np.abs(result.parameters - result.drawing) <= 4 * result.prior_std)
    assert result.accepted
    unexplained = [name for name in result.poorly_determined if not result.partners(name)]
    assert len(unexplained) < len(result.poorly_determined)  # the correlations say what each is confused with
    # A tighter stated tolerance holds the attachments to it: the posterior is never wider than the prior.
    held = calibrate(nominal, q, lengths, poses, LENGTH_NOISE, priors={"attachments": 1e-4})
    assert np.all(held.prior_std[4:12] == 1e-4) and np.all(held.std[4:12] <= 1e-4)


def test_calibrate_command_writes_a_robot_file_that_fits(tmp_path):
    """Exact rows printed to 1e-5 cm: the printed digits are their noise; the fit is accepted and the
    robot file written under its own name, with its provenance, holding the true constants."""
    nominal, theta = perturbed_truth(5)
    q, lengths, poses = field_like_samples(theta, nominal, 800, 6, noise_m=0.0)
    text = tmp_path / "field.txt"
    np.savetxt(text, to_paper_text(q, lengths, poses), fmt="%.5f", header="rows of a lab run, all in cm, degrees")
    out = tmp_path / "calibrated.yaml"
    run = run_calibrate(str(PAPER_YAML), "--paper-txt", str(text), "--out", str(out))
    assert run.returncode == 0, run.stderr
    assert "RMS" in run.stderr and "accepted" in run.stderr and str(out) in run.stdout
    calibrated = load_robot_config(out)
    assert calibrated.name == f"{nominal.name}-calibrated"
    assert "# calibrated by pipeline calibrate" in out.read_text() and str(text) in out.read_text()
    # Geometry and offsets in m, scales as ratios of ticks per metre, inclinometer offsets in degrees.
    assert np.allclose(parameters(calibrated)[:16], theta[:16], atol=1e-5)
    drawn, fitted = nominal.encoders, calibrated.encoders
    assert np.allclose(np.divide(drawn.winch.ticks_per_m, fitted.winch.ticks_per_m), theta[16:20], atol=1e-5)
    shift = np.subtract(fitted.inclinometer_offset_deg, drawn.inclinometer_offset_deg)
    assert np.allclose(shift, np.degrees(theta[20:22]), atol=1e-3)
    assert dataclasses.replace(calibrated, name=nominal.name).content_hash != nominal.content_hash


def test_rows_no_geometry_fits_are_refused_and_nothing_is_written(tmp_path):
    """Lengths shuffled between rows: no geometry within the priors fits them at their printed digits."""
    nominal, theta = perturbed_truth(8)
    q, lengths, poses = field_like_samples(theta, nominal, 100, 9, noise_m=0.0)
    lengths = lengths[np.random.default_rng(10).permutation(len(lengths))]
    text = tmp_path / "shuffled.txt"
    np.savetxt(text, to_paper_text(q, lengths, poses), fmt="%.5f")
    out = tmp_path / "calibrated.yaml"
    run = run_calibrate(str(PAPER_YAML), "--paper-txt", str(text), "--out", str(out))
    assert run.returncode == 1
    assert "REFUSED" in run.stderr and "worst samples" in run.stderr and "nothing written" in run.stderr
    assert "Traceback" not in run.stderr and not out.exists()
    forced = run_calibrate(str(PAPER_YAML), "--paper-txt", str(text), "--out", str(out), "--force", "--fit", "base,offsets")
    assert forced.returncode == 0, forced.stderr
    assert "NOT ACCEPTED" in forced.stdout and "# NOT ACCEPTED" in out.read_text()
    held = load_robot_config(out)
    assert held.attachments_m == nominal.attachments_m  # --fit base,offsets holds the attachments at the drawing
    unknown = run_calibrate(str(PAPER_YAML), "--paper-txt", str(text), "--out", str(tmp_path / "x.yaml"), "--prior", "wheels=1")
    assert unknown.returncode != 0 and "unknown group 'wheels'" in unknown.stderr and "Traceback" not in unknown.stderr


def test_paper_text_with_comments_tabs_and_windows_line_ends_is_read(tmp_path):
    """Header and inline comments with commas, tab separators and CRLF line ends; the printed digits
    of each column are its step."""
    nominal, theta = perturbed_truth(12)
    q, lengths, poses = field_like_samples(theta, nominal, 10, 13, noise_m=0.0)
    rows = to_paper_text(q, lengths, poses)
    body = "".join("\t".join(f"{v:.4f}" for v in row) + "  # lab, bay 3\r\n" for row in rows)
    path = tmp_path / "lab.txt"
    path.write_bytes(("# measured 2026-12-16, B7, north stay\r\n" + body).encode())
    samples = paper_text_samples(path)
    assert np.allclose(samples.lengths, np.round(rows[:, :4], 4) / 100.0)
    assert samples.printed_step is not None
    assert np.allclose(samples.printed_step[:8], 1e-6) and np.allclose(samples.printed_step[8:10], math.radians(1e-4))


def test_calibration_from_recorded_runs_of_a_perturbed_robot(tmp_path):
    """The field journey: the robot on the bridge differs from the drawing; the simulator plays
    the real geometry, the recorder logs with the drawing's calibration, and calibrating on the
    logs gives back the real geometry."""
    nominal, theta = perturbed_truth(7)
    truth = with_parameters(nominal, theta)
    real = tmp_path / "real.yaml"
    real.write_text(robot_yaml(truth))
    logs = [
        record_run(tmp_path / name, name, 6.0, seed=20 + k, simulated_robot=real) for k, name in enumerate(("line", "zigzag"))
    ]
    robot = Robot.from_yaml(PAPER_YAML)
    samples = [field_samples(log, robot, max_gap_s=0.25, strict=True) for log in logs]
    q, lengths, poses = (np.concatenate([getattr(x, k) for x in samples]) for k in ("q", "lengths", "poses"))
    # The runs' noise: one encoder tick on lengths and travels, one micro-degree on the inclinometers, a clean
    # tracker; and what interpolating the streams onto the tracker's times may be off by (the samples' spread).
    wheel, winch = EncoderCalibration(nominal).resolution(1)
    std = np.tile([winch] * 4 + [wheel] * 4 + [math.radians(1e-6)] * 2 + [0.0] * 3, (len(q), 1))
    std[:, :10] = np.hypot(std[:, :10], np.concatenate([x.spread for x in samples]))
    result = calibrate(nominal, q, lengths, poses, std)
    assert result.accepted
    error = result.parameters - theta
    # Two runs at the published configuration pin the geometry to millimetres; the fit's own
    # standard deviations say how well, and the truth lies within them.
    determined = [k for k, name in enumerate(NAMES) if name not in result.poorly_determined]
    assert np.all(np.abs(error[determined]) <= 4.5 * result.std[determined]), dict(zip(NAMES, error / result.std))
    assert np.max(np.abs(error[:16])) < 0.01
    # The residual left is within the samples' own noise (RMS over every cable of every sample).
    noise_rms = np.sqrt(np.mean(residual_noise(nominal, q, lengths, poses, std) ** 2))
    assert np.sqrt(np.mean(result.residual_before**2)) > 20 * noise_rms
    assert np.sqrt(np.mean(result.residual_after**2)) < noise_rms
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
    assert np.sqrt(np.mean(fitted**2)) < noise_rms < np.sqrt(np.mean(drawn**2)) / 20
