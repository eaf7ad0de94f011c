"""Encoder ticks to SI values with a robot's encoder calibration (configs/robot/*.yaml)."""

from __future__ import annotations

import math

from kinematics.robot_config import RobotConfig


class Calibration:
    """Converts raw encoder readings: (ticks - offset) / ticks_per_m, micro-degrees - offset."""

    def __init__(self, config: RobotConfig) -> None:
        enc = config.encoders
        self.winch = list(zip(enc.winch.ticks_per_m, enc.winch.offset_ticks))
        self.wheel = list(zip(enc.wheel.ticks_per_m, enc.wheel.offset_ticks))
        self.inclinometer_offset_deg = enc.inclinometer_offset_deg

    def anchor(self, anchor: int, wheel_ticks: int, winch_ticks: int) -> tuple[float, float]:
        """(u, l) in metres for anchor 1..4."""
        scale_u, zero_u = self.wheel[anchor - 1]
        scale_l, zero_l = self.winch[anchor - 1]
        return (wheel_ticks - zero_u) / scale_u, (winch_ticks - zero_l) / scale_l

    def inclination(self, which: int, microdegrees: int) -> float:
        """alpha (which = 0) or beta (1) in radians."""
        return math.radians(microdegrees * 1e-6 - self.inclinometer_offset_deg[which])

    def anchor_ticks(self, anchor: int, u: float, l: float) -> tuple[int, int]:
        """The inverse of `anchor`, rounded to whole ticks (what an ideal encoder reads)."""
        scale_u, zero_u = self.wheel[anchor - 1]
        scale_l, zero_l = self.winch[anchor - 1]
        return round(u * scale_u + zero_u), round(l * scale_l + zero_l)

    def inclination_counts(self, which: int, angle_rad: float) -> int:
        """The inverse of `inclination`, rounded to whole micro-degrees."""
        return round((math.degrees(angle_rad) + self.inclinometer_offset_deg[which]) * 1e6)

    def resolution(self, anchor: int) -> tuple[float, float]:
        """Metres per tick of the wheel and winch encoders of an anchor."""
        return 1.0 / abs(self.wheel[anchor - 1][0]), 1.0 / abs(self.winch[anchor - 1][0])
