"""Per-cable attribution: which cable's reading a failed sample's residual comes from.

Four lengths fix three pose coordinates with one reading to spare, so a failed acceptance test
says that some reading is inconsistent, not which: leaving out any one cable leaves three
equations in three unknowns that always fit. A prior breaks the tie: the previous accepted pose
of the same stream, its covariance grown by the motion the platform can make in the time since.
Cable k is named only when the pose of the other three cables agrees with that prior (chi-square
with 3 degrees of freedom at the noise model's false-alarm rate) and the pose without each other
cable does not; otherwise nobody is named. The sample's pose stays withheld: a diagnosis, not a rescue.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from kinematics.noise import NoiseModel
from kinematics.robot import Robot, length_jacobian

PLATFORM_MOTION = (0.5, math.radians(50.0))  # m/s, rad/s: the motion per second since a prior, as one standard deviation
PRIOR_MAX_AGE_S = 0.5  # an accepted pose older than this is no prior (its grown uncertainty could not tell cables apart)
FIT_STEPS = 10  # Gauss-Newton steps of each three-cable fit from the prior (most settle in 2 to 5)
SETTLED = 1e-3  # a fit has settled when its last step is this short in standard deviations of the grown prior
ROWS = np.array([[i for i in range(4) if i != k] for k in range(4)])  # row k: the cables of the system without cable k


@dataclass(frozen=True, slots=True)
class Prior:
    """A pose (3,) accepted `age_s` seconds before the sample, with its covariance (3, 3)."""

    pose: np.ndarray
    covariance: np.ndarray
    age_s: float


@functools.cache
def chi2_3_quantile(false_alarm: float) -> float:
    """The chi-square(3) quantile at 1 - `false_alarm` (21.1 at 1e-4), by bisection on its closed-form tail."""

    def tail(x: float) -> float:
        return math.erfc(math.sqrt(x / 2.0)) + math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0)

    lo, hi = 0.0, 1.0
    while tail(hi) > false_alarm:
        lo, hi = hi, hi * 2.0
    for _ in range(100):
        mid = (lo + hi) / 2.0
        lo, hi = (mid, hi) if tail(mid) > false_alarm else (lo, mid)
    return (lo + hi) / 2.0


def suspect_cable(
    robot: Robot,
    noise: NoiseModel,
    lengths: np.ndarray,
    config: np.ndarray,
    prior: Prior,
    spread: np.ndarray | None = None,
    motion: tuple[float, float] = PLATFORM_MOTION,
) -> int | None:
    """The cable (1-4) whose reading alone explains a failed sample given `prior`, or None where
    the evidence does not single one out (or the prior is too old, or a fit did not settle)."""
    priors = Priors(prior.pose[None], prior.covariance[None], np.array([prior.age_s]))
    named = suspect_cables(robot, noise, lengths[None], config[None], priors, None if spread is None else spread[None], motion)
    return int(named[0]) or None


@dataclass(frozen=True, slots=True)
class Priors:
    """K priors: poses (K, 3), covariances (K, 3, 3), ages (K,) in seconds."""

    poses: np.ndarray
    covariances: np.ndarray
    ages_s: np.ndarray


def suspect_cables(
    robot: Robot,
    noise: NoiseModel,
    lengths: np.ndarray,
    configs: np.ndarray,
    priors: Priors,
    spread: np.ndarray | None = None,
    motion: tuple[float, float] = PLATFORM_MOTION,
) -> np.ndarray:
    """`suspect_cable` of K failed samples at once, lengths (K, 4), configs (K, 6), spread (K, 10) or None:
    per sample the cable 1-4, or 0 where none is named."""
    ages = np.asarray(priors.ages_s, dtype=float)
    usable = (ages >= 0.0) & (ages <= PRIOR_MAX_AGE_S) & np.all(np.isfinite(priors.covariances), axis=(1, 2))
    out = np.zeros(len(ages), dtype=np.int8)
    if not usable.any():
        return out
    grown = priors.covariances[usable].copy()
    grown[:, [0, 1, 2], [0, 1, 2]] += np.square([motion[0], motion[0], motion[1]]) * ages[usable, None] ** 2
    extra = None if spread is None else spread[usable]
    d2, final = leave_one_out(robot, noise, lengths[usable], configs[usable], priors.poses[usable], grown, extra)
    threshold = chi2_3_quantile(noise.false_alarm)
    consistent, inconsistent = final & (d2 <= threshold), final & (d2 > threshold)
    named = consistent & (inconsistent.sum(axis=1, keepdims=True) - inconsistent == 3)  # all the others inconsistent
    out[usable] = np.where(named.any(axis=1), np.argmax(named, axis=1) + 1, 0)
    return out


def leave_one_out(
    robot: Robot,
    noise: NoiseModel,
    lengths: np.ndarray,
    configs: np.ndarray,
    poses: np.ndarray,
    covariances: np.ndarray,
    spread: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """For each of K samples (lengths (K, 4), configs (K, 6)) and each k, the three readings other than
    cable k's fitted together with the sample's prior (`poses` (K, 3), `covariances` (K, 3, 3); Gauss-Newton
    from the prior pose, all 4K systems at once, a sample's four left alone once all four have settled): the
    fit's chi-square with 3 degrees of freedom (K, 4), and whether it is final (K, 4). Three equations in three
    unknowns fit exactly on their own; with the prior the statistic says whether that exact pose is one the
    prior allows. A fit that has not settled is final only where its statistic is already below the
    threshold: no pose fits better than the minimum, so that one is consistent whatever the remaining steps do."""
    k = len(lengths)
    rows = np.tile(ROWS, (k, 1))  # system 4 i + c: sample i without cable c
    anchors = robot.anchor_xy(np.repeat(np.asarray(configs, dtype=float), 4, axis=0))
    measured = np.asarray(lengths, dtype=float)[:, ROWS].reshape(-1, 3)
    full = _length_covariance(robot, noise, poses, configs, spread)
    s = full[:, ROWS[:, :, None], ROWS[:, None, :]].reshape(-1, 3, 3)
    p = np.repeat(covariances, 4, axis=0)
    prior = np.repeat(np.asarray(poses, dtype=float), 4, axis=0)
    fitted = prior.copy()
    threshold = chi2_3_quantile(noise.false_alarm)
    settled = np.zeros(4 * k, dtype=bool)
    going = np.arange(4 * k)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for _ in range(FIT_STEPS):
            mine = (anchors[0][:, going], anchors[1][:, going])
            model, j = _subsystems(robot, mine, fitted[going], rows[going])
            jp = j @ p[going]
            innovation = measured[going] - model - _apply(j, prior[going] - fitted[going])
            gain = np.swapaxes(np.linalg.solve(jp @ np.swapaxes(j, 1, 2) + s[going], jp), 1, 2)  # P J^T (J P J^T + S)^-1
            target = prior[going] + _apply(gain, innovation)
            settled[going] = _quadratic(target - fitted[going], p[going]) <= SETTLED**2
            fitted[going] = target
            done = np.repeat(settled.reshape(k, 4).all(axis=1), 4)
            going = np.flatnonzero(~done)
            if not going.size:
                break
        misfit = measured - _subsystems(robot, anchors, fitted, rows)[0]
        d2 = (_quadratic(misfit, s) + _quadratic(fitted - prior, p)).reshape(k, 4)
    return d2, np.isfinite(d2) & (settled.reshape(k, 4) | (d2 <= threshold))


def _subsystems(
    robot: Robot, anchors: tuple[np.ndarray, np.ndarray], poses: np.ndarray, rows: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """System n's lengths (3,) and Jacobian (3, 3) of its cables `rows[n]` (3,) at its pose `poses[n]` (N, 3)."""
    lengths, jx, jy, jp = length_jacobian(*robot.cable_vectors(poses.T, anchors))  # cable-major (4, N)
    picked = np.arange(len(poses))[:, None]
    return lengths.T[picked, rows], np.stack([jx.T, jy.T, jp.T], axis=-1)[picked, rows]


def _length_covariance(
    robot: Robot, noise: NoiseModel, poses: np.ndarray, configs: np.ndarray, spread: np.ndarray | None
) -> np.ndarray:
    """The readings' covariance S (K, 4, 4) carried into length space at `poses` (K, 3), as in `kinematics.noise`:
    each cable's own noise and its anchor's, plus each stay cable's inclination shared by its two anchors."""
    sensitivity = robot.configuration_sensitivity(np.asarray(poses, dtype=float), configs)  # d l_i / d (u_i, alpha, beta)
    extra = np.zeros((len(sensitivity), 10)) if spread is None else np.square(np.asarray(spread, dtype=float))
    angle_var = noise.inclination_rad**2 + extra[:, 8:10]
    diagonal = noise.length_m**2 + extra[:, :4] + sensitivity[:, :, 0] ** 2 * (noise.anchor_m**2 + extra[:, 4:8])
    stays = sensitivity[:, :, 1:3]
    out = (stays * angle_var[:, None, :]) @ np.swapaxes(stays, 1, 2)
    out[:, [0, 1, 2, 3], [0, 1, 2, 3]] += diagonal
    return out


def _apply(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """m v for stacks (K, 3, 3) and (K, 3) (or one (3,))."""
    return np.einsum("kij,kj->ki", m, np.broadcast_to(v, (len(m), 3)))


def _quadratic(v: np.ndarray, m: np.ndarray) -> np.ndarray:
    """v^T m^-1 v for stacks (K, 3) and (K, 3, 3) of positive definite m."""
    return np.einsum("ki,ki->k", v, np.linalg.solve(m, v[:, :, None])[:, :, 0])
