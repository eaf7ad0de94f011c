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
    if not 0.0 <= prior.age_s <= PRIOR_MAX_AGE_S or not np.all(np.isfinite(prior.covariance)):
        return None
    grown = prior.covariance + np.diag(np.square([motion[0], motion[0], motion[1]]) * prior.age_s**2)
    d2, final = leave_one_out(robot, noise, lengths, config, Prior(prior.pose, grown, prior.age_s), spread)
    threshold = chi2_3_quantile(noise.false_alarm)
    consistent, inconsistent = final & (d2 <= threshold), final & (d2 > threshold)
    named = [k for k in range(4) if consistent[k] and all(inconsistent[i] for i in range(4) if i != k)]
    return named[0] + 1 if named else None


def leave_one_out(
    robot: Robot, noise: NoiseModel, lengths: np.ndarray, config: np.ndarray, prior: Prior, spread: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """For each k, the three readings other than cable k's fitted together with `prior` (Gauss-Newton
    from the prior pose, all four systems at once): the fit's chi-square with 3 degrees of freedom
    (4,), and whether it is final (4,). Three equations in three unknowns fit exactly on their own;
    with the prior the statistic says whether that exact pose is one the prior allows. A fit that
    has not settled is final only where its statistic is already below the threshold: no pose
    fits better than the minimum, so that one is consistent whatever the remaining steps do."""
    anchors = robot.anchor_xy(np.asarray(config, dtype=float)[None].repeat(4, axis=0))
    measured = np.asarray(lengths, dtype=float)[ROWS]  # (4, 3)
    full = _length_covariance(robot, noise, prior.pose, config, spread)
    s = full[ROWS[:, :, None], ROWS[:, None, :]]  # (4, 3, 3)
    p = np.broadcast_to(prior.covariance, (4, 3, 3))
    poses = np.tile(np.asarray(prior.pose, dtype=float), (4, 1))
    threshold = chi2_3_quantile(noise.false_alarm)
    settled = np.zeros(4, dtype=bool)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for _ in range(FIT_STEPS):
            model, j = _subsystems(robot, anchors, poses)
            innovation = measured - model - _apply(j, prior.pose - poses)
            gain = np.swapaxes(np.linalg.solve(j @ p @ np.swapaxes(j, 1, 2) + s, j @ p), 1, 2)  # P J^T (J P J^T + S)^-1
            target = prior.pose + _apply(gain, innovation)
            settled = _quadratic(target - poses, p) <= SETTLED**2
            poses = target
            if np.all(settled):
                break
        misfit = measured - _subsystems(robot, anchors, poses)[0]
        d2 = _quadratic(misfit, s) + _quadratic(poses - prior.pose, p)
    return d2, np.isfinite(d2) & (settled | (d2 <= threshold))


def _subsystems(robot: Robot, anchors: tuple[np.ndarray, np.ndarray], poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row k: the lengths (3,) and Jacobian (3, 3) of the cables other than k at pose k of `poses` (4, 3)."""
    lengths, jx, jy, jp = length_jacobian(*robot.cable_vectors(poses.T, anchors))  # cable-major (4, 4)
    picked = np.arange(4)[:, None]
    return lengths.T[picked, ROWS], np.stack([jx.T, jy.T, jp.T], axis=-1)[picked, ROWS]


def _length_covariance(
    robot: Robot, noise: NoiseModel, pose: np.ndarray, config: np.ndarray, spread: np.ndarray | None
) -> np.ndarray:
    """The readings' covariance S (4, 4) carried into length space at `pose`, as in `kinematics.noise`:
    each cable's own noise and its anchor's, plus each stay cable's inclination shared by its two anchors."""
    sensitivity = robot.configuration_sensitivity(np.asarray(pose, dtype=float)[None], config)[0]  # d l_i / d (u_i, alpha, beta)
    extra = np.zeros(10) if spread is None else np.square(np.asarray(spread, dtype=float))
    angle_var = noise.inclination_rad**2 + extra[8:10]
    diagonal = noise.length_m**2 + extra[:4] + sensitivity[:, 0] ** 2 * (noise.anchor_m**2 + extra[4:8])
    stays = sensitivity[:, 1:3]
    return np.diag(diagonal) + (stays * angle_var) @ stays.T


def _apply(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """m v for stacks (K, 3, 3) and (K, 3) (or one (3,))."""
    return np.einsum("kij,kj->ki", m, np.broadcast_to(v, (len(m), 3)))


def _quadratic(v: np.ndarray, m: np.ndarray) -> np.ndarray:
    """v^T m^-1 v for stacks (K, 3) and (K, 3, 3) of positive definite m."""
    return np.einsum("ki,ki->k", v, np.linalg.solve(m, v[:, :, None])[:, :, 0])
