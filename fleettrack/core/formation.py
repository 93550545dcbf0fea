"""Formation: slot i of N on a circle of radius r around the target estimate."""

from __future__ import annotations

import math
from dataclasses import dataclass

from fleettrack.core.types import Setpoint


@dataclass(frozen=True, slots=True)
class Formation:
    n: int
    radius_m: float
    phase_rad: float = 0.0

    def __post_init__(self) -> None:
        if self.n < 1:
            raise ValueError(f"formation needs n >= 1, got {self.n}")
        if not self.radius_m >= 0:
            raise ValueError(f"radius must be >= 0, got {self.radius_m}")

    def slot_offset(self, uav: int) -> tuple[float, float]:
        """East/north offset of UAV `uav` (1-based) from the target."""
        if not 1 <= uav <= self.n:
            raise ValueError(f"uav must be 1..{self.n}, got {uav}")
        angle = self.phase_rad + 2.0 * math.pi * (uav - 1) / self.n
        return self.radius_m * math.cos(angle), self.radius_m * math.sin(angle)

    def setpoint(
        self,
        uav: int,
        t_s: float,
        target_m: tuple[float, float],
        target_velocity_mps: tuple[float, float] = (0.0, 0.0),
    ) -> Setpoint:
        """The slot moves with the target: position = target + offset, velocity = target's."""
        dx, dy = self.slot_offset(uav)
        return Setpoint(
            t_s=t_s,
            position_m=(target_m[0] + dx, target_m[1] + dy),
            velocity_mps=target_velocity_mps,
        )
