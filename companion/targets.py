"""Whose GUIDED target the autopilot flies: the kind its target report says. Pure.

ArduCopter streams, in GUIDED, the target it flies (POSITION_TARGET_LOCAL_NED, from
`send_position_target_local_ned`), its type mask saying the sub-mode. The companion
always sends a position with a velocity, so a report of that kind is (taken as) its
own; GUIDED entered without any target (a plain mode change) flies a zero velocity;
anything else (a velocity alone, a position alone, an acceleration) is someone
else's: MAVSDK's offboard velocity or position, `goto_location` (DO_REPOSITION), a
ground station's "fly to here".
"""

from __future__ import annotations

import enum
import math

POS_IGNORE = 0b111
VEL_IGNORE = 0b111 << 3
IDLE_SPEED_MPS = 0.05
"""A velocity-only target below this speed is GUIDED's own hold (no one's target)."""


class TargetKind(enum.Enum):
    OURS = "ours"  # a position and a velocity: the companion's kind
    IDLE = "idle"  # a zero velocity: GUIDED entered without a target
    OTHER = "other"  # a station's (a velocity or a position alone, an acceleration)


def target_kind(type_mask: int, velocity_ned_mps: tuple[float, float, float]) -> TargetKind:
    """The kind of target a POSITION_TARGET_LOCAL_NED reports."""
    has_pos, has_vel = not type_mask & POS_IGNORE, not type_mask & VEL_IGNORE
    if has_pos and has_vel:
        return TargetKind.OURS
    if has_vel and not has_pos and math.hypot(*velocity_ned_mps) < IDLE_SPEED_MPS:
        return TargetKind.IDLE
    return TargetKind.OTHER
