"""MAVLink messages the companion builds for its autopilot."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from companion.bringup import Command, ParamSet
from fleettrack.core.types import Setpoint
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.mavlink.geo import Home

if TYPE_CHECKING:
    from companion.node import CompanionNode

d = mc.dialect
TYPE_MASK_POS_VEL = 64 | 128 | 256 | 1024 | 2048  # ignore accel, yaw, yaw rate
TYPE_MASK_POS_VEL_YAW = TYPE_MASK_POS_VEL & ~1024  # the same, with a yaw
HEARTBEAT = d.MAVLink_heartbeat_message(d.MAV_TYPE_ONBOARD_CONTROLLER, d.MAV_AUTOPILOT_INVALID,
                                        0, 0, d.MAV_STATE_ACTIVE, 3)


def command_msg(uav: int, c: Command) -> Any:
    return d.MAVLink_command_long_message(uav, ids.AUTOPILOT_COMPONENT, c.command,
                                          c.confirmation, *c.params)


def bringup_msg(uav: int, c: Command | ParamSet) -> Any:
    """A bring-up output as its message: COMMAND_LONG, or PARAM_SET (REAL32, as ArduPilot
    takes every parameter)."""
    if isinstance(c, Command):
        return command_msg(uav, c)
    return d.MAVLink_param_set_message(uav, ids.AUTOPILOT_COMPONENT, c.name.encode("ascii"),
                                       c.value, d.MAV_PARAM_TYPE_REAL32)


def counters_msg(node: CompanionNode) -> Any:
    """FLEET_COUNTERS: the codec's and the companion's counts, once a second to the hub."""
    c, n = node.codec.counters, node.counters
    return mc.counters_msg(node.follower.t_s, node.uav, received=c.received,
                           dropped=c.dropped + n["late"], rejected=c.rejected + n["foreign"],
                           bad_crc=c.bad_crc, unknown=c.unknown_msgid, published=n["published"])


def setpoint_msg(sp: Setpoint, uav: int, altitude_m: float, home: Home | None,
                 yaw_rad: float | None = None) -> mc.Packed:
    """The formation slot as a position + velocity setpoint (sent every step: `mc.Packed`,
    its arguments, which the codec packs to the frame the message object would give).

    With `home`: SET_POSITION_TARGET_GLOBAL_INT (relative altitude), what a real
    autopilot needs, since its local frame's origin is its own EKF origin. Without:
    SET_POSITION_TARGET_LOCAL_NED in the run's frame (the simulated autopilots').
    With `yaw_rad` (from north, clockwise), the vehicle turns to it: a detector along
    the body axis then looks where the follower believes the target is.
    """
    (e, n), (ve, vn) = sp.position_m, sp.velocity_mps
    mask = TYPE_MASK_POS_VEL if yaw_rad is None else TYPE_MASK_POS_VEL_YAW
    yaw = 0.0 if yaw_rad is None else yaw_rad
    ms = int(round(sp.t_s * 1000))
    if home is not None:
        lat, lon, _ = home.from_enu(e, n, 0.0)
        return mc.Packed(
            d.MAVLink_set_position_target_global_int_message, ms, uav, ids.AUTOPILOT_COMPONENT,
            d.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask, round(lat * 1e7),
            round(lon * 1e7), altitude_m, vn, ve, 0.0, 0.0, 0.0, 0.0, yaw, 0.0)
    return mc.Packed(
        d.MAVLink_set_position_target_local_ned_message, ms, uav, ids.AUTOPILOT_COMPONENT,
        d.MAV_FRAME_LOCAL_NED, mask, n, e, -altitude_m, vn, ve, 0.0, 0.0, 0.0,
        0.0, yaw, 0.0)
