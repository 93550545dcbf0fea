"""Light-frame decoders of the fleettrack dialect. DO NOT EDIT: generated.

Written by `python -m fleettrack.mavlink.regenerate` (or `make dialect`) from the tables
of the generated `fleettrack.py`, for the messages of `regenerate.LIGHT_MESSAGES`.
Each `decode_<name>(frame, signed)` gives the `LightFrame` of one whole MAVLink 2 frame
(FrameError if its length or CRC is wrong), with the values pymavlink's message has:
fields in the order the message's constructor takes them, arrays as tuples.
"""

from __future__ import annotations

from typing import Any

from fleettrack.mavlink.frames import LightFrame
from fleettrack.mavlink.framing import LAYOUTS
from fleettrack.mavlink.generated import fleettrack as dialect

_new = object.__new__


class FollowTargetFrame(LightFrame):
    __slots__ = ("timestamp", "est_capabilities", "lat", "lon", "alt", "vel", "acc", "attitude_q", "rates", "position_cov", "custom_state",)
    msgname = "FOLLOW_TARGET"
    msgid = dialect.MAVLINK_MSG_ID_FOLLOW_TARGET


_unpack_follow_target = LAYOUTS[dialect.MAVLINK_MSG_ID_FOLLOW_TARGET].unpack


def decode_follow_target(frame: bytes, signed: bool) -> Any:
    items = _unpack_follow_target(frame, signed)
    m = _new(FollowTargetFrame)
    m.timestamp = items[0]
    m.est_capabilities = items[21]
    m.lat = items[2]
    m.lon = items[3]
    m.alt = items[4]
    m.vel = items[5:8]
    m.acc = items[8:11]
    m.attitude_q = items[11:15]
    m.rates = items[15:18]
    m.position_cov = items[18:21]
    m.custom_state = items[1]
    m._frame = frame
    m._signed = False
    m._link_id = None
    return m


class LocalPositionNedFrame(LightFrame):
    __slots__ = ("time_boot_ms", "x", "y", "z", "vx", "vy", "vz",)
    msgname = "LOCAL_POSITION_NED"
    msgid = dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED


_unpack_local_position_ned = LAYOUTS[dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED].unpack


def decode_local_position_ned(frame: bytes, signed: bool) -> Any:
    items = _unpack_local_position_ned(frame, signed)
    m = _new(LocalPositionNedFrame)
    m.time_boot_ms = items[0]
    m.x = items[1]
    m.y = items[2]
    m.z = items[3]
    m.vx = items[4]
    m.vy = items[5]
    m.vz = items[6]
    m._frame = frame
    m._signed = False
    m._link_id = None
    return m


DECODERS: dict[int, Any] = {
    dialect.MAVLINK_MSG_ID_FOLLOW_TARGET: decode_follow_target,
    dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED: decode_local_position_ned,
}
