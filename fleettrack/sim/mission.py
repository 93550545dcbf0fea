"""AUTO: the stored mission flown as ArduCopter's ModeAuto flies it. Pure: no clock.

`AutoMission` holds the mission's items (already in the vehicle's local ENU frame)
and, given where the vehicle is and the time, says which `Leg` to fly now. It moves
through the items as `ModeAuto::verify_command` does: a NAV command completes (and
MISSION_ITEM_REACHED is sent for it) when its condition holds, then the next starts
(MISSION_CURRENT); DO commands take effect as they are reached. Item 0 is home, as in
ArduPilot's mission (never flown). The mission ended and still flying, the vehicle
holds where it is in AUTO (`exit_mission`'s loiter); landed, it stays disarmed.

Flown: NAV_WAYPOINT (param1 hold s), NAV_LOITER_TIME (param1 s), NAV_TAKEOFF,
NAV_LAND, NAV_RETURN_TO_LAUNCH, DO_CHANGE_SPEED (param2 m/s); another command is
skipped with a STATUSTEXT, as a command ArduCopter cannot start.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_LOITER_TIME = 19
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_CHANGE_SPEED = 178

NAV_COMMANDS = {MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_TIME, MAV_CMD_NAV_RETURN_TO_LAUNCH,
                MAV_CMD_NAV_LAND, MAV_CMD_NAV_TAKEOFF}


@dataclass(frozen=True, slots=True)
class Item:
    """One mission item: `position_m` in ENU (None, or NaN parts: where the vehicle is
    when the item starts, as ArduCopter reads a latitude/longitude or altitude of 0)."""

    seq: int
    command: int
    position_m: tuple[float, float, float] | None = None
    param1: float = 0.0
    param2: float = 0.0


class LegKind(enum.Enum):
    GOTO = "goto"  # fly to `point_m` at `speed_mps`
    HOLD = "hold"  # hold `point_m`
    TAKEOFF = "takeoff"  # climb to `point_m`'s altitude where it is
    LAND = "land"  # descend at `point_m` (its horizontal part), touch down, disarm
    RTL = "rtl"  # climb to `point_m`'s altitude, fly home, land


@dataclass(frozen=True, slots=True)
class Leg:
    kind: LegKind
    point_m: tuple[float, float, float]
    speed_mps: float = 0.0


@dataclass
class AutoMission:
    items: list[Item]
    speed_mps: float = 10.0  # WPNAV_SPEED; DO_CHANGE_SPEED changes it
    radius_m: float = 2.0  # WPNAV_RADIUS: a waypoint is reached within it
    current: int = 0
    events: list[tuple[str, int]] = field(default_factory=list)
    """("current", seq) and ("reached", seq), for MISSION_CURRENT / MISSION_ITEM_REACHED."""
    texts: list[str] = field(default_factory=list)
    _start_m: tuple[float, float, float] | None = None  # where the current item started
    _arrived_s: float | None = None  # when its location was reached (a hold or loiter)
    _landing: bool = False
    _hold_m: tuple[float, float, float] | None = None  # the last place flown to

    @property
    def finished(self) -> bool:
        return self.current >= len(self.items)

    def starts_with_takeoff(self) -> bool:
        first = next((it for it in self.items[1:] if it.command in NAV_COMMANDS), None)
        return first is not None and first.command == MAV_CMD_NAV_TAKEOFF

    def has_nav(self) -> bool:
        return any(it.command in NAV_COMMANDS for it in self.items[1:])

    def start(self, position_m: tuple[float, float, float]) -> None:
        """AUTO entered: resume at the current item, the first after home if none yet."""
        self._set_current(max(1, self.current), position_m)

    def jump(self, seq: int, position_m: tuple[float, float, float]) -> bool:
        """MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT: fly item `seq` next (False: no
        such item; 0, home, means the first)."""
        if not 0 <= seq < len(self.items):
            return False
        self._set_current(max(1, seq), position_m)
        return True

    def _set_current(self, seq: int, position_m: tuple[float, float, float]) -> None:
        self.current, self._start_m, self._arrived_s, self._landing = seq, position_m, None, False
        if seq < len(self.items) and self.items[seq].command in NAV_COMMANDS:
            self.events.append(("current", seq))  # ArduPilot reports the current NAV item

    def _complete(self, position_m: tuple[float, float, float]) -> None:
        self.events.append(("reached", self.current))
        self.texts.append(f"Reached command #{self.current}")
        self._set_current(self.current + 1, position_m)
        if self.finished:
            self.texts.append("Mission complete")

    def _point(self, it: Item, here: tuple[float, float, float]) -> tuple[float, float, float]:
        if it.position_m is None:
            return here
        e, n, u = it.position_m
        if math.isnan(e) or math.isnan(n):
            e, n = here[0], here[1]
        return e, n, (here[2] if math.isnan(u) else u)

    def leg(self, now_s: float, position_m: tuple[float, float, float], landed: bool,
            rtl_alt_m: float) -> Leg:
        """What to fly now; moves on through the items whose condition holds."""
        for _ in range(len(self.items) + 1):  # DO items and met conditions, at once
            if self.finished:  # exit_mission: hold there (landed: stays disarmed)
                return Leg(LegKind.HOLD, self._hold_m or position_m)
            it = self.items[self.current]
            start = self._start_m or position_m
            if it.command == MAV_CMD_DO_CHANGE_SPEED:
                if it.param2 > 0:
                    self.speed_mps = it.param2
                self._set_current(self.current + 1, position_m)
                continue
            if it.command not in NAV_COMMANDS:
                self.texts.append(f"Skipped command #{self.current} ({it.command})")
                self._set_current(self.current + 1, position_m)
                continue
            leg = self._nav(it, now_s, start, position_m, landed, rtl_alt_m)
            if leg is not None:
                return leg
            self._complete(position_m)
        return Leg(LegKind.HOLD, self._hold_m or position_m)

    def _nav(self, it: Item, now_s: float, start: tuple[float, float, float],
             here: tuple[float, float, float], landed: bool, rtl_alt_m: float) -> Leg | None:
        """The current NAV item's leg, None once it is complete."""
        if it.command == MAV_CMD_NAV_TAKEOFF:
            alt = it.position_m[2] if it.position_m is not None else math.nan
            if math.isnan(alt):  # no altitude (0): a metre above where it starts
                alt = start[2] + 1.0
            if here[2] >= alt - 0.1:
                return None
            return Leg(LegKind.TAKEOFF, (start[0], start[1], alt))
        if it.command == MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return None if landed else Leg(LegKind.RTL, (start[0], start[1],
                                                        max(start[2], rtl_alt_m)))
        point = self._point(it, start)
        if it.command == MAV_CMD_NAV_LAND:
            if landed:
                return None
            if not self._landing and math.dist(point[:2], here[:2]) > 1.0:
                return Leg(LegKind.GOTO, (point[0], point[1], start[2]), self.speed_mps)
            self._landing = True
            return Leg(LegKind.LAND, point)
        # NAV_WAYPOINT (hold param1 s), NAV_LOITER_TIME (param1 s)
        if self._arrived_s is None:
            if math.dist(point, here) > self.radius_m:
                return Leg(LegKind.GOTO, point, self.speed_mps)
            self._arrived_s, self._hold_m = now_s, point
        if now_s - self._arrived_s < max(0.0, it.param1):
            return Leg(LegKind.HOLD, point)
        return None
