"""Geometric calibration: the stay cables' base points, the platform attachment points and the
winch encoders' length offsets, fitted to samples with reference poses by least squares."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import yaml
from scipy.optimize import least_squares

from cablesquad.errors import UserError
from kinematics.robot import Robot
from kinematics.robot_config import EncoderScale, RobotConfig

NAMES = (
    "alpha base x",
    "alpha base y",
    "beta base x",
    "beta base y",
    *(f"B{i} {c}" for i in range(1, 5) for c in "xy"),
    *(f"l{i} offset" for i in range(1, 5)),
)
POORLY_DETERMINED_M = 1e-3  # a parameter whose standard deviation exceeds this is reported
SEARCH_M = 0.1  # drawings are wrong by millimetres to centimetres: search within this of them


@dataclass(frozen=True)
class Calibration:
    """The fitted robot, each parameter's value and standard deviation (m), and the residuals."""

    robot: RobotConfig
    parameters: np.ndarray
    std: np.ndarray
    residual_before: np.ndarray  # (N,) RMS over the four cables, per sample
    residual_after: np.ndarray

    @property
    def poorly_determined(self) -> list[str]:
        return [name for name, s in zip(NAMES, self.std) if not s <= POORLY_DETERMINED_M]


def parameters(config: RobotConfig) -> np.ndarray:
    """The 16 calibrated values of a config: base points, attachments, length offsets (m)."""
    offsets = [o / t for o, t in zip(config.encoders.winch.offset_ticks, config.encoders.winch.ticks_per_m)]
    return np.array(
        [*config.stay_cables["alpha"].base_m, *config.stay_cables["beta"].base_m, *np.ravel(config.attachments_m), *offsets]
    )


def with_parameters(config: RobotConfig, theta: np.ndarray) -> RobotConfig:
    """`config` with the 16 values of `theta` in place."""
    cables = {
        name: dataclasses.replace(config.stay_cables[name], base_m=tuple(map(float, theta[2 * k : 2 * k + 2])))
        for k, name in enumerate(("alpha", "beta"))
    }
    winch = config.encoders.winch
    winch = EncoderScale(winch.ticks_per_m, tuple(float(d * t) for d, t in zip(theta[12:16], winch.ticks_per_m)))
    return dataclasses.replace(
        config,
        stay_cables=cables,
        attachments_m=tuple(tuple(map(float, p)) for p in theta[4:12].reshape(4, 2)),
        encoders=dataclasses.replace(config.encoders, winch=winch),
    )


def residuals(config: RobotConfig, theta: np.ndarray, q, lengths, poses) -> np.ndarray:
    """Model minus measurement per sample and cable (N, 4). Measured lengths are the recorded
    ones (calibrated with `config`'s offsets); the model applies the offsets in `theta`."""
    recorded_offsets = parameters(config)[12:16]
    raw = lengths + recorded_offsets  # back to what the encoder read, in metres
    return Robot(with_parameters(config, theta)).inverse(poses, q) - (raw - theta[12:16])


def calibrate(config: RobotConfig, q: np.ndarray, lengths: np.ndarray, poses: np.ndarray) -> Calibration:
    """Fit the 16 parameters from samples (q (N, 6), recorded lengths (N, 4), reference poses
    (N, 3)), starting at `config`'s values and staying within SEARCH_M of them; a parameter
    the samples do not pin down ends at that limit with an infinite standard deviation."""
    if len(poses) < 8:
        raise UserError(f"calibration needs at least 8 samples with reference poses, got {len(poses)}")
    start = parameters(config)
    fit = least_squares(
        lambda theta: residuals(config, theta, q, lengths, poses).ravel(),
        start,
        method="trf",
        bounds=(start - SEARCH_M, start + SEARCH_M),
        x_scale=0.01,
        xtol=1e-12,
        ftol=1e-12,
    )
    dof = max(fit.fun.size - start.size, 1)
    sigma2 = float(fit.fun @ fit.fun) / dof
    _, singular, vt = np.linalg.svd(fit.jac, full_matrices=False)
    with np.errstate(divide="ignore"):
        covariance = (vt.T / singular**2) @ vt * sigma2
    std = np.sqrt(np.clip(np.diag(covariance), 0.0, None))
    before = np.sqrt(np.mean(residuals(config, start, q, lengths, poses) ** 2, axis=1))
    after = np.sqrt(np.mean(fit.fun.reshape(-1, 4) ** 2, axis=1))
    at_limit = np.abs(fit.x - start) >= SEARCH_M * (1 - 1e-6)
    std[at_limit] = np.inf  # pinned at the search limit: the data did not determine it
    return Calibration(with_parameters(config, fit.x), fit.x, std, before, after)


def robot_yaml(config: RobotConfig) -> str:
    """A robot file for `config` (the same keys as configs/robot/*.yaml)."""
    data = {
        "name": config.name,
        "stay_cables": {name: {"base_m": list(c.base_m), "anchors": list(c.anchors)} for name, c in config.stay_cables.items()},
        "attachments_m": [list(p) for p in config.attachments_m],
        "cable_length_m": list(config.cable_length_m),
        "configuration_limits": {"u_m": list(config.u_m), "alpha_deg": list(config.alpha_deg), "beta_deg": list(config.beta_deg)},
        "pose_limits": {"phi_deg": list(config.phi_deg)},
        "platform_mass_kg": config.platform_mass_kg,
        "encoders": {
            "winch": {
                "ticks_per_m": list(config.encoders.winch.ticks_per_m),
                "offset_ticks": list(config.encoders.winch.offset_ticks),
            },
            "wheel": {
                "ticks_per_m": list(config.encoders.wheel.ticks_per_m),
                "offset_ticks": list(config.encoders.wheel.offset_ticks),
            },
            "inclinometer_offset_deg": list(config.encoders.inclinometer_offset_deg),
        },
    }
    if config.nominal is not None:
        data["nominal"] = {
            "u_m": list(config.nominal.u_m),
            "alpha_deg": config.nominal.alpha_deg,
            "beta_deg": config.nominal.beta_deg,
        }
    return yaml.safe_dump(data, sort_keys=False)


__all__ = ["NAMES", "Calibration", "calibrate", "robot_yaml"]
