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


class TargetWatch:
    """Whose target the vehicle flies, judged report by report (`enabled`: the slot is
    flown in the guided mode by an autopilot that reports its target; else it never
    judges, and a return to the guided mode is a hand-back at once).

    Flying the slot: once one of ours has been reported since `flying()` (those before
    may be the takeoff's or the guided mode's own), a report of another kind is a
    station's (`foreign()`). A pilot's: `pilot(in_guided)`; the vehicle is handed back
    (`handed_back`) when it comes back into the guided mode from another one and the
    first report after the return is no one's (IDLE, or ours), or none comes in
    `wait_heartbeats` heartbeats; a station's target that came with the mode keeps it
    the pilot's until it leaves the guided mode again."""

    def __init__(self, enabled: bool, wait_heartbeats: int = 2) -> None:
        self.enabled = enabled
        self.wait_heartbeats = wait_heartbeats
        self.kind: TargetKind | None = None
        self.reports = 0
        self._judged = 0
        self._ours_seen = False
        self._left = False
        self._at_return: tuple[int, int] | None = None  # (reports, heartbeats) then

    def report(self, type_mask: int, velocity_ned_mps: tuple[float, float, float]) -> None:
        """One POSITION_TARGET_LOCAL_NED heard."""
        self.kind = target_kind(type_mask, velocity_ned_mps)
        self.reports += 1

    @property
    def theirs(self) -> bool:
        """The last report is a station's target."""
        return self.enabled and self.kind is TargetKind.OTHER

    def flying(self) -> None:
        """The slot is flown from now on."""
        self._ours_seen, self._judged = False, self.reports

    def pilot(self, in_guided: bool) -> None:
        """The pilot has it from now on (`in_guided`: taken in the guided mode)."""
        self._left, self._at_return = not in_guided, None

    def foreign(self) -> bool:
        """Flying the slot: a new report says someone else's target is flown."""
        if not self.enabled or self.reports == self._judged:
            return False
        self._judged = self.reports
        if self.kind is TargetKind.OURS:
            self._ours_seen = True
            return False
        return self._ours_seen

    def handed_back(self, in_guided: bool, heartbeats: int) -> bool:
        """The pilot's: the vehicle is ours again (see the class)."""
        if not in_guided:
            self._left, self._at_return = True, None
            return False
        if not self._left:
            return False
        if not self.enabled:
            return True
        if self._at_return is None:  # judge the first report after the return
            self._at_return = (self.reports, heartbeats)
            return False
        reports, beats = self._at_return
        if self.reports == reports:  # none yet: an autopilot that reports none?
            return heartbeats - beats >= self.wait_heartbeats
        if self.kind is TargetKind.OTHER:  # a station's target came with the mode
            self._left = False
            return False
        return True
