"""GUIDED targets as ArduCopter reads them: type masks, frames, DO_REPOSITION. Pure.

SET_POSITION_TARGET_LOCAL_NED and SET_POSITION_TARGET_GLOBAL_INT are read as
`GCS_MAVLINK_Copter::handle_message` does (ArduCopter/GCS_Mavlink.cpp), and
DO_REPOSITION as `handle_command_int_do_reposition`:

- A mask bit set ignores its field; a group counts as ignored if any of its bits
  is set (`type_mask & POS_IGNORE`). The accepted combinations are position alone,
  velocity (with or without an acceleration), position and velocity (with or
  without an acceleration) and acceleration alone; anything else (position and
  acceleration, nothing at all) makes ArduCopter stop and hold (`init(true)`):
  `Stop`. A force setpoint (bit 10 with an acceleration) is ignored: `None`.
- LOCAL_NED positions are from the local frame's origin (here: the run's home); LOCAL_OFFSET_NED,
  BODY_NED and BODY_OFFSET_NED add the vehicle's position to a position; the BODY
  frames turn a position, velocity and acceleration from the vehicle's heading
  to north-east and make a yaw relative. Other frames: `Stop`.
- Global frames: GLOBAL(_INT) altitudes are above mean sea level, GLOBAL_RELATIVE_ALT
  (_INT) above home, GLOBAL_TERRAIN_ALT(_INT) above the terrain, which here is flat at
  home's height. ArduCopter's position-and-velocity controller takes no terrain
  altitude (`Stop`) and no acceleration (`set_destination_posvel`). Global velocities
  are north-east-down, never turned.

Everything comes out in the vehicle's local ENU frame (`fleettrack.sim.vehicle`).

The target flown is reported back as ArduCopter's `send_position_target_local_ned`
does, in GUIDED only (`target_report`): POSITION_TARGET_LOCAL_NED in the local frame,
the type mask saying the sub-mode (position, position and velocity (and acceleration),
velocity (and acceleration), acceleration); GUIDED entered without a target flies a
zero velocity (`ModeGuided::init` starts the velocity controller), a GUIDED takeoff
reports its position. Yaw is never reported (both yaw bits set).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from fleettrack.mavlink import codec as mc
from fleettrack.mavlink.geo import Home
from fleettrack.sim.vehicle import MODE_RULES, Flight, GuidedTarget, Phase, Result, Vehicle

d = mc.dialect

POS_IGNORE = 0b111
VEL_IGNORE = 0b111 << 3
ACC_IGNORE = 0b111 << 6
FORCE_SET = 1 << 9
YAW_IGNORE = 1 << 10
YAW_RATE_IGNORE = 1 << 11
"""POSITION_TARGET_TYPEMASK bits (ArduPilot's MAVLINK_SET_POS_TYPE_MASK_*)."""

LOCATION_ALT_MAX_M = 83000.0
"""ArduPilot's largest altitude a Location holds (DO_REPOSITION beyond it: DENIED)."""

LOCAL_FRAMES: dict[int, tuple[bool, bool]] = {
    d.MAV_FRAME_LOCAL_NED: (False, False),
    d.MAV_FRAME_LOCAL_OFFSET_NED: (True, False),
    d.MAV_FRAME_BODY_NED: (True, True),
    d.MAV_FRAME_BODY_OFFSET_NED: (True, True),
}
"""Local frame -> (position offset from the vehicle, turned by its heading)."""


class Alt:
    AMSL = "amsl"
    HOME = "home"
    TERRAIN = "terrain"


ALT_FRAMES: dict[int, str] = {
    d.MAV_FRAME_GLOBAL: Alt.AMSL, d.MAV_FRAME_GLOBAL_INT: Alt.AMSL,
    d.MAV_FRAME_GLOBAL_RELATIVE_ALT: Alt.HOME, d.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: Alt.HOME,
    d.MAV_FRAME_GLOBAL_TERRAIN_ALT: Alt.TERRAIN, d.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: Alt.TERRAIN,
}
"""ArduPilot's `mavlink_coordinate_frame_to_location_alt_frame`; other frames: refused."""


@dataclass(frozen=True, slots=True)
class Stop:
    """A target ArduCopter cannot fly: it stops and holds where it is (`init(true)`)."""

    reason: str


Decoded = GuidedTarget | Stop | None


def _body_to_ne(x: float, y: float, yaw_rad: float) -> tuple[float, float]:
    """Forward/right -> north/east (ArduCopter's `rotate_body_frame_to_NE`)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return x * c - y * s, x * s + y * c


def _ned_to_enu(v: tuple[float, float, float]) -> tuple[float, float, float]:
    return v[1], v[0], -v[2]


def _combine(now_s: float, mask: int, position: tuple[float, float, float] | None,
             velocity: tuple[float, float, float], accel: tuple[float, float, float],
             yaw_rad: float, yaw_rate_rps: float) -> GuidedTarget | Stop:
    """The sub-mode the mask's fields make, as ArduCopter's if/else chain picks it."""
    vel = None if mask & VEL_IGNORE else velocity
    acc = None if mask & ACC_IGNORE else accel
    yaw = None if mask & YAW_IGNORE else yaw_rad
    rate = None if mask & YAW_RATE_IGNORE else yaw_rate_rps
    for name, value in (("position", position), ("velocity", vel), ("acceleration", acc)):
        if value is not None and not all(math.isfinite(c) for c in value):
            return Stop(f"{name} not finite")
    if position is not None and vel is not None:
        return GuidedTarget(now_s, position, vel, acc, yaw, rate)
    if vel is not None:
        return GuidedTarget(now_s, None, vel, acc, yaw, rate)
    if acc is not None and position is None:
        return GuidedTarget(now_s, None, None, acc, yaw, rate)
    if position is not None and acc is None:
        return GuidedTarget(now_s, position, None, None, yaw, rate)
    return Stop(f"type_mask {mask:#06x}: no combination ArduCopter flies")


def local_target(msg: Any, vehicle: Vehicle, now_s: float) -> Decoded:
    """SET_POSITION_TARGET_LOCAL_NED (fields by name) for `vehicle`, in its ENU frame."""
    mask = int(msg.type_mask)
    if mask & FORCE_SET and not mask & ACC_IGNORE:
        return None  # force setpoints: not supported, ignored
    frame = LOCAL_FRAMES.get(int(msg.coordinate_frame))
    if frame is None:
        return Stop(f"frame {msg.coordinate_frame} not a local frame")
    offset, body = frame
    yaw0 = vehicle.yaw_rad

    def ne(x: float, y: float) -> tuple[float, float]:
        return _body_to_ne(x, y, yaw0) if body else (x, y)

    position = None
    if not mask & POS_IGNORE:
        n, e = ne(msg.x, msg.y)
        up = -float(msg.z)
        if offset:
            e, n, up = (e + vehicle.position_m[0], n + vehicle.position_m[1],
                        up + vehicle.position_m[2])
        position = (e, n, up)
    vn, ve = ne(msg.vx, msg.vy)
    an, ae = ne(msg.afx, msg.afy)
    yaw = float(msg.yaw) + (yaw0 if body else 0.0)
    return _combine(now_s, mask, position, (ve, vn, -float(msg.vz)),
                    (ae, an, -float(msg.afz)), yaw % (2 * math.pi),
                    float(msg.yaw_rate))


def _lat_lon_ok(lat_int: int, lon_int: int) -> bool:
    return abs(lat_int) <= 900_000_000 and abs(lon_int) <= 1_800_000_000


def global_point(home: Home, vehicle: Vehicle, lat_int: int, lon_int: int, alt_m: float,
                 alt_frame: str) -> tuple[float, float, float]:
    """A global point -> the vehicle's ENU frame. AMSL altitudes against the run's home's
    height (`home.alt_m`); relative and terrain ones above the vehicle's own home."""
    lat, lon = lat_int / 1e7, lon_int / 1e7
    if alt_frame == Alt.AMSL:
        return home.to_enu(lat, lon, alt_m)
    e, n, _ = home.to_enu(lat, lon, home.alt_m)
    return e, n, vehicle.home_m[2] + alt_m


def global_target(msg: Any, vehicle: Vehicle, home: Home, now_s: float) -> Decoded:
    """SET_POSITION_TARGET_GLOBAL_INT (fields by name) for `vehicle`, in its ENU frame."""
    mask = int(msg.type_mask)
    if mask & FORCE_SET and not mask & ACC_IGNORE:
        return None
    position = None
    if not mask & POS_IGNORE:
        if not _lat_lon_ok(msg.lat_int, msg.lon_int):
            return Stop("latitude/longitude out of range")
        alt_frame = ALT_FRAMES.get(int(msg.coordinate_frame))
        if alt_frame is None:
            return Stop(f"frame {msg.coordinate_frame} not a global frame")
        if alt_frame == Alt.TERRAIN and not mask & VEL_IGNORE:
            return Stop("position and velocity above terrain: not supported")
        if not math.isfinite(msg.alt):
            return Stop("altitude not finite")
        position = global_point(home, vehicle, msg.lat_int, msg.lon_int,
                                float(msg.alt), alt_frame)
    vel = _ned_to_enu((float(msg.vx), float(msg.vy), float(msg.vz)))
    acc = _ned_to_enu((float(msg.afx), float(msg.afy), float(msg.afz)))
    if position is not None and not mask & VEL_IGNORE:
        mask |= ACC_IGNORE  # set_destination_posvel: a global target's accel is not used
    return _combine(now_s, mask, position, vel, acc, float(msg.yaw) % (2 * math.pi),
                    float(msg.yaw_rate))


@dataclass(frozen=True, slots=True)
class Reposition:
    """DO_REPOSITION read: the result when refused, else where to and whether to switch
    to GUIDED first (MAV_DO_REPOSITION_FLAGS_CHANGE_MODE)."""

    result: Result
    target: GuidedTarget | None = None
    change_mode: bool = False


def reposition(frame: int, flags: float, x: int, y: int, z: float, vehicle: Vehicle,
               home: Home, in_guided: bool, now_s: float) -> Reposition:
    """DO_REPOSITION (frame, param2 flags, x/y degE7, z m) as ArduCopter's
    `handle_command_int_do_reposition`."""
    change = math.isfinite(flags) and int(flags) & d.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE != 0
    if not in_guided and not change:
        return Reposition(Result.DENIED)
    if not _lat_lon_ok(x, y) or not math.isfinite(z) or abs(z) > LOCATION_ALT_MAX_M:
        return Reposition(Result.DENIED)
    alt_frame = ALT_FRAMES.get(int(frame))
    if alt_frame is None:
        return Reposition(Result.DENIED)
    # Location::sanitize: lat/lon 0 or a relative altitude 0 mean "here"; ArduCopter
    # refuses a location it had to sanitize
    if (x == 0 and y == 0) or (z == 0 and alt_frame != Alt.AMSL):
        return Reposition(Result.DENIED)
    point = global_point(home, vehicle, x, y, z, alt_frame)
    return Reposition(Result.ACCEPTED, GuidedTarget(now_s, point), change)


def target_report(vehicle: Vehicle, boot_ms: int) -> Any:
    """POSITION_TARGET_LOCAL_NED of the GUIDED target flown now; None outside GUIDED
    (ArduCopter sends none there)."""
    if MODE_RULES[vehicle.mode].flight is not Flight.GUIDED:
        return None
    g = vehicle.setpoint
    zero = (0.0, 0.0, 0.0)
    pos: tuple[float, float, float] | None
    vel: tuple[float, float, float] | None
    acc: tuple[float, float, float] | None
    if g is not None:
        pos, vel, acc = g.position_m, g.velocity_mps, g.accel_mps2
    elif vehicle.phase is Phase.TAKEOFF and vehicle.hold_m is not None:
        pos, vel, acc = (*vehicle.hold_m, vehicle.target_alt_m), None, None
    else:  # entered without a target: a zero velocity
        pos, vel, acc = None, zero, zero
    mask = YAW_IGNORE | YAW_RATE_IGNORE
    mask |= POS_IGNORE if pos is None else 0
    mask |= VEL_IGNORE if vel is None else 0
    mask |= ACC_IGNORE if acc is None else 0
    (pe, pn, pu), (ve, vn, vu), (ae, an, au) = pos or zero, vel or zero, acc or zero
    return d.MAVLink_position_target_local_ned_message(
        boot_ms, d.MAV_FRAME_LOCAL_NED, mask, pn, pe, -pu, vn, ve, -vu, an, ae, -au, 0.0, 0.0)
