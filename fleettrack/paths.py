"""Manoeuvring target paths: legs of speed and turn rate, full stops, reversals.

A `ManoeuvrePath` is the `[target] path = "manoeuvre"` kind of a scenario: the
target flies its legs in order (over and over with `repeat`), changing speed
at a bounded acceleration and turning at a bounded lateral acceleration (a
coordinated turn: speed times turn rate). The path is deterministic; the runs
of a Monte Carlo differ in their sensor noise, not in the path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MAX_SPEED_MPS = 10.0
MAX_ACCEL_MPS2 = 3.0
_SUBSTEPS = 10
"""Integration sub-steps per scenario step (the path is exact to well below a millimetre)."""


@dataclass(frozen=True, slots=True)
class Leg:
    """One leg of a manoeuvring path (`[[target.legs]]`).

    The target changes speed towards `speed_mps` at the path's acceleration and holds it
    for the rest of `duration_s`, turning at `turn_deg_s` (a coordinated turn: positive is
    to the right, clockwise seen from above). With `course_deg` (0 north, 90 east) the leg
    first stops, turns on the spot to that course and sets off again: a full stop and,
    with the course reversed, a reversal.
    """

    duration_s: float
    speed_mps: float = 0.0
    turn_deg_s: float = 0.0
    course_deg: float | None = None

    def __post_init__(self) -> None:
        if not self.duration_s > 0:
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")
        if not 0.0 <= self.speed_mps <= MAX_SPEED_MPS:
            raise ValueError(f"speed_mps must be in 0..{MAX_SPEED_MPS:g}, got {self.speed_mps}")


@dataclass(frozen=True, slots=True)
class ManoeuvrePath:
    """A stop-and-go, turning path: legs flown in order (again and again with `repeat`)."""

    legs: tuple[Leg, ...]
    accel_mps2: float = 2.0
    course_deg: float = 0.0
    repeat: bool = True

    def __post_init__(self) -> None:
        if not self.legs:
            raise ValueError("a manoeuvring path needs at least one leg")
        if not 0.0 < self.accel_mps2 <= MAX_ACCEL_MPS2:
            raise ValueError(f"accel_mps2 must be in (0, {MAX_ACCEL_MPS2:g}], got "
                             f"{self.accel_mps2}")
        for i, leg in enumerate(self.legs):
            # the turn's centripetal acceleration v w at the highest speed of the leg
            lateral = max(leg.speed_mps, self._entry_speed(i)) * math.radians(abs(leg.turn_deg_s))
            if lateral > MAX_ACCEL_MPS2 + 1e-9:
                raise ValueError(
                    f"legs[{i}]: a {leg.turn_deg_s:g} deg/s turn at {leg.speed_mps:g} m/s needs "
                    f"{lateral:.2f} m/s^2 of lateral acceleration (at most {MAX_ACCEL_MPS2:g}): "
                    "turn slower or fly slower")

    def _entry_speed(self, i: int) -> float:
        if i == 0:
            return self.legs[-1].speed_mps if self.repeat else 0.0
        return self.legs[i - 1].speed_mps

    def truth(self, origin_m: tuple[float, float], dt_s: float, steps: int,
              order: int) -> np.ndarray:
        """(steps, 2 * order) truth at t_k = k dt, k = 1..steps: [x, y(, vx, vy)]."""
        h = dt_s / _SUBSTEPS
        x, y = float(origin_m[0]), float(origin_m[1])
        speed = 0.0
        course = math.radians(self.course_deg)
        out = np.empty((steps, 2 * order))
        schedule = self._schedule(steps * dt_s)
        leg_i = 0
        leg, leg_end = schedule[0]
        stopped_for_course = False
        t = 0.0
        for k in range(steps):
            for _ in range(_SUBSTEPS):
                while t >= leg_end - 1e-9 and leg_i + 1 < len(schedule):
                    leg_i += 1
                    leg, leg_end = schedule[leg_i]
                    stopped_for_course = False
                target_speed = leg.speed_mps
                if leg.course_deg is not None and not stopped_for_course:
                    if speed > 1e-9:
                        target_speed = 0.0
                    else:
                        course = math.radians(leg.course_deg)
                        stopped_for_course = True
                dv = float(np.clip(target_speed - speed, -self.accel_mps2 * h,
                                   self.accel_mps2 * h))
                turning = stopped_for_course or leg.course_deg is None
                w = math.radians(leg.turn_deg_s) if turning else 0.0
                # midpoint rule on speed and course: second-order accurate per sub-step
                v_mid = speed + 0.5 * dv
                c_mid = course + 0.5 * w * h
                x += v_mid * math.sin(c_mid) * h
                y += v_mid * math.cos(c_mid) * h
                speed += dv
                course += w * h
                t += h
            out[k, 0], out[k, 1] = x, y
            if order == 2:
                out[k, 2], out[k, 3] = speed * math.sin(course), speed * math.cos(course)
        return out

    def _schedule(self, total_s: float) -> list[tuple[Leg, float]]:
        """(leg, end time) in flying order, long enough for `total_s` (the last leg holds)."""
        out: list[tuple[Leg, float]] = []
        t = 0.0
        while t < total_s:
            for leg in self.legs:
                t += leg.duration_s
                out.append((leg, t))
            if not self.repeat:
                break
        last_leg = out[-1][0]
        out.append((Leg(duration_s=1.0, speed_mps=0.0) if not self.repeat else last_leg,
                    math.inf))
        return out
