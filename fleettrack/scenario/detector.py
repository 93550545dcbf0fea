"""The detector a bearing sensor emulates (`[sensor] kind = "bearing"`). Pure.

A follower carries a forward-looking detector pointed along its heading. Given where the
vehicle is, where it heads and where the target truly is, `detect` gives the detection
it reports (`core.types.Detection`), or None when the target lies outside the field of
view or beyond the maximum range. The noise is the caller's standard normal draws, so a
World's seeded arrays decide it.
"""

from __future__ import annotations

import math

from fleettrack.core.bearing import line_of_sight, wrap
from fleettrack.core.types import Detection
from fleettrack.scenario.spec import SensorSpec


def detect(sensor: SensorSpec, t_s: float, vehicle_m: tuple[float, float, float],
           heading_rad: float, target_m: tuple[float, float, float],
           noise: tuple[float, float]) -> Detection | None:
    """The detection of `target_m` from `vehicle_m` (local ENU) by a detector along
    `heading_rad` (clockwise from north); `noise` holds two standard normal draws (the
    bearing's, the range's)."""
    az, _el, rng = line_of_sight(vehicle_m, target_m)
    if rng > sensor.max_range_m or abs(wrap(az - heading_rad)) > math.radians(sensor.fov_deg) / 2:
        return None
    sb = math.radians(sensor.bearing_sigma_deg)
    measured_range = None
    range_var = 0.0
    if sensor.range_sigma_m is not None:
        measured_range = max(0.0, rng + sensor.range_sigma_m * noise[1])
        range_var = sensor.range_sigma_m**2
    return Detection(t_s, vehicle_m, wrap(az + sb * noise[0]), sb * sb,
                     range_m=measured_range, range_var_m2=range_var)


def heading_to(vehicle_m: tuple[float, float], aim_m: tuple[float, float]) -> float:
    """The heading (clockwise from north) from the vehicle to where it aims."""
    return math.atan2(aim_m[0] - vehicle_m[0], aim_m[1] - vehicle_m[1])
