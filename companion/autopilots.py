"""Autopilot types: how a flight stack names and encodes its modes. One registry.

A companion asks for modes by name ("guided", "land"); the autopilot type
turns the name into the DO_SET_MODE parameters and reads the HEARTBEAT's
`custom_mode` back into a name. Adding an autopilot is one more entry in
`AUTOPILOT_TYPES`.

- ArduPilot Copter: `custom_mode` is the mode number itself (ArduCopter's
  `Mode::Number`: STABILIZE 0, ALT_HOLD 2, AUTO 3, GUIDED 4, LOITER 5, RTL 6, LAND 9,
  POSHOLD 16, BRAKE 17). DO_SET_MODE
  takes param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = the number.
- PX4: `custom_mode` packs a main mode in bits 16..23 and a sub mode in bits
  24..31 (`px4_custom_mode.h`: MANUAL 1, ALTCTL 2, POSCTL 3, AUTO 4, ACRO 5,
  OFFBOARD 6; AUTO's sub modes READY 1, TAKEOFF 2, LOITER 3, MISSION 4, RTL 5,
  LAND 6). DO_SET_MODE takes param2 = main mode, param3 = sub mode. A companion
  that flies setpoints wants OFFBOARD, which PX4 enters only while setpoints
  stream, and PX4 takes off in AUTO.TAKEOFF: so it arms and takes off first and
  switches to offboard at altitude (`guided_after_takeoff`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1


@dataclass(frozen=True, slots=True)
class ModeRequest:
    """DO_SET_MODE's parameters 1..3 for one mode."""

    base_mode: float
    custom_mode: float
    custom_submode: float = 0.0


@dataclass(frozen=True, slots=True)
class AutopilotType:
    name: str
    mav_autopilot: int
    """HEARTBEAT.autopilot of this flight stack."""
    modes: Mapping[str, int]
    """Mode name -> HEARTBEAT custom_mode."""
    guided_after_takeoff: bool = False
    """True: arm, take off, then switch to the guided mode (PX4's offboard)."""
    px4_encoding: bool = False
    reports_guided_target: bool = False
    """True: in the guided mode it streams the target it flies (POSITION_TARGET_LOCAL_NED,
    the type mask its sub-mode), as ArduCopter does: whose target it is can be told."""

    def custom_mode(self, name: str) -> int:
        try:
            return self.modes[name]
        except KeyError:
            raise ValueError(f"{self.name} has no mode {name!r} (known: "
                             f"{', '.join(sorted(self.modes))})") from None

    def mode_request(self, name: str) -> ModeRequest:
        mode = self.custom_mode(name)
        if self.px4_encoding:
            main, sub = (mode >> 16) & 0xFF, (mode >> 24) & 0xFF
            return ModeRequest(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)
        return ModeRequest(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)

    def mode_name(self, custom_mode: int) -> str | None:
        """The name of a HEARTBEAT custom_mode, None if not in the table."""
        if self.px4_encoding:
            custom_mode &= 0xFFFF0000  # the low 16 bits are reserved
        for name, mode in self.modes.items():
            if mode == custom_mode:
                return name
        return None


def _px4(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


ARDUCOPTER = AutopilotType(
    "ardupilot", MAV_AUTOPILOT_ARDUPILOTMEGA,
    {"stabilize": 0, "acro": 1, "alt_hold": 2, "auto": 3, "guided": 4, "loiter": 5,
     "rtl": 6, "circle": 7, "land": 9, "poshold": 16, "brake": 17, "smart_rtl": 21,
     "follow": 23}, reports_guided_target=True)

PX4 = AutopilotType(
    "px4", MAV_AUTOPILOT_PX4,
    {"manual": _px4(1), "altctl": _px4(2), "posctl": _px4(3), "guided": _px4(6),
     "takeoff": _px4(4, 2), "loiter": _px4(4, 3), "mission": _px4(4, 4), "rtl": _px4(4, 5),
     "land": _px4(4, 6)},
    guided_after_takeoff=True, px4_encoding=True)

AUTOPILOT_TYPES: dict[str, AutopilotType] = {t.name: t for t in (ARDUCOPTER, PX4)}
"""Every autopilot type the companion can fly, by its --autopilot-type name."""


def autopilot_type(name: str) -> AutopilotType:
    try:
        return AUTOPILOT_TYPES[name]
    except KeyError:
        raise ValueError(f"unknown autopilot type {name!r}: use one of "
                         f"{', '.join(AUTOPILOT_TYPES)}") from None


def type_of_heartbeat(autopilot: int) -> AutopilotType | None:
    """The registered type a HEARTBEAT's `autopilot` field names, if any."""
    for t in AUTOPILOT_TYPES.values():
        if t.mav_autopilot == autopilot:
            return t
    return None
