"""The published trajectory experiment (design brief, section 2)."""

from __future__ import annotations

import numpy as np

from cablesquad.paths import packaged_config

PAPER_ROBOT = packaged_config("robot", "paper-table3")


def published_trajectory(points: int = 50) -> np.ndarray:
    """x = 2 - t, y = 0.8693 t + 23.7107 (cm), phi = 49 deg, t from 0 to 50; poses (points, 3) in SI."""
    t = np.linspace(0.0, 50.0, points)
    return np.stack([(2.0 - t) / 100.0, (0.8693 * t + 23.7107) / 100.0, np.full(points, np.radians(49.0))], axis=1)


def perturbed_guesses(poses: np.ndarray, rng: np.random.Generator, max_m: float = 0.02, max_deg: float = 5.0) -> np.ndarray:
    """Initial guesses uniformly within max_m of each position and max_deg of each angle."""
    n = len(poses)
    offset = np.concatenate([rng.uniform(-max_m, max_m, (n, 2)), np.radians(rng.uniform(-max_deg, max_deg, (n, 1)))], axis=1)
    return poses + offset
