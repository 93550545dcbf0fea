"""A simulated GUIDED-mode multicopter: a point mass that flies position setpoints.

The controller is a PD law on position with velocity feed-forward, limited in
acceleration and speed, like a multicopter's position controller; the state
advances with `step(dt)`. Frames are local ENU metres around home.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from fleettrack.core.types import Setpoint


@dataclass(frozen=True, slots=True)
class AutopilotLimits:
    max_speed_mps: float = 20.0
    max_accel_mps2: float = 6.0
    kp: float = 1.2  # 1/s^2 per m (with kd gives a critically damped response)
    kd: float = 2.2  # 1/s
    altitude_m: float = 20.0


@dataclass
class SimulatedAutopilot:
    uav: int
    position_m: tuple[float, float]
    limits: AutopilotLimits = field(default_factory=AutopilotLimits)
    velocity_mps: tuple[float, float] = (0.0, 0.0)
    armed: bool = False
    guided: bool = False
    setpoint: Setpoint | None = None
    setpoint_received_s: float = -math.inf

    def command_setpoint(self, sp: Setpoint, now_s: float) -> None:
        self.setpoint = sp
        self.setpoint_received_s = now_s

    def step(self, dt: float, now_s: float) -> None:
        """Advance by dt: accelerate toward the setpoint (which moves with its velocity)."""
        px, py = self.position_m
        vx, vy = self.velocity_mps
        sp = self.setpoint
        if sp is None:
            ax, ay = -self.limits.kd * vx, -self.limits.kd * vy  # hold: brake to a stop
        else:
            lead = max(0.0, now_s - sp.t_s)
            tx = sp.position_m[0] + sp.velocity_mps[0] * lead
            ty = sp.position_m[1] + sp.velocity_mps[1] * lead
            lim = self.limits
            ax = lim.kp * (tx - px) + lim.kd * (sp.velocity_mps[0] - vx)
            ay = lim.kp * (ty - py) + lim.kd * (sp.velocity_mps[1] - vy)
        a = math.hypot(ax, ay)
        if a > self.limits.max_accel_mps2:
            ax, ay = ax * self.limits.max_accel_mps2 / a, ay * self.limits.max_accel_mps2 / a
        vx, vy = vx + ax * dt, vy + ay * dt
        v = math.hypot(vx, vy)
        if v > self.limits.max_speed_mps:
            vx, vy = vx * self.limits.max_speed_mps / v, vy * self.limits.max_speed_mps / v
        self.position_m = (px + vx * dt, py + vy * dt)
        self.velocity_mps = (vx, vy)
