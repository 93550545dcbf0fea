"""A simulated ArduCopter: flight modes and arming as one table, and a point-mass airframe.

Pure: no clock, no socket; time is an argument. The state machine is the
table `TRANSITIONS` of (phase, event) -> phase moves, plus which modes allow
which events (`MODE_RULES`); a move not in the table raises `VehicleRefused`
with the MAV_RESULT a real ArduCopter gives, so the MAVLink service turns it
into a COMMAND_ACK. Mode numbers are ArduCopter's (`Mode::Number`).

Frames: local ENU metres around home (x east, y north, z up).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from fleettrack.core.types import Setpoint


class CopterMode(enum.IntEnum):
    """ArduCopter's custom_mode numbers (ArduCopter/mode.h, `Mode::Number`)."""

    STABILIZE = 0
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9


class Phase(enum.Enum):
    """Where the airframe is: MAV_LANDED_STATE is a function of it."""

    DISARMED = "disarmed"  # on the ground, motors off
    GROUND = "ground"  # on the ground, armed, motors spinning
    TAKEOFF = "takeoff"  # climbing to the takeoff altitude
    FLYING = "flying"
    LANDING = "landing"  # descending until touchdown


class Event(enum.Enum):
    ARM = "arm"
    DISARM = "disarm"
    FORCE_DISARM = "force_disarm"
    TAKEOFF = "takeoff"
    CLIMBED = "climbed"  # reached the takeoff altitude
    LAND = "land"  # LAND mode, or RTL arriving over home
    TOUCHDOWN = "touchdown"  # on the ground: ArduCopter then disarms by itself
    AIRBORNE = "airborne"  # a setpoint/mode takes the vehicle off the landing path
    DESTINATION = "destination"  # a GUIDED position target while off the ground
    DESTINATION_ON_GROUND = "destination_on_ground"  # ... before lift-off


class Result(enum.IntEnum):
    """MAV_RESULT values."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class VehicleRefused(Exception):
    """A command the vehicle's state does not allow; `result` is the COMMAND_ACK's."""

    def __init__(self, result: Result, reason: str):
        super().__init__(reason)
        self.result = result
        self.reason = reason


TRANSITIONS: dict[tuple[Phase, Event], Phase] = {
    (Phase.DISARMED, Event.ARM): Phase.GROUND,
    (Phase.DISARMED, Event.DISARM): Phase.DISARMED,
    (Phase.DISARMED, Event.FORCE_DISARM): Phase.DISARMED,
    (Phase.GROUND, Event.ARM): Phase.GROUND,
    (Phase.GROUND, Event.DISARM): Phase.DISARMED,
    (Phase.GROUND, Event.FORCE_DISARM): Phase.DISARMED,
    (Phase.GROUND, Event.TAKEOFF): Phase.TAKEOFF,
    (Phase.GROUND, Event.LAND): Phase.GROUND,
    (Phase.TAKEOFF, Event.ARM): Phase.TAKEOFF,
    (Phase.TAKEOFF, Event.CLIMBED): Phase.FLYING,
    (Phase.TAKEOFF, Event.LAND): Phase.LANDING,
    (Phase.TAKEOFF, Event.FORCE_DISARM): Phase.DISARMED,
    # ArduCopter's ModeGuided::set_destination* leave the TakeOff submode for position
    # control: off the ground the vehicle flies to the target at once (the takeoff
    # altitude forgotten); before lift-off (land_complete) the position controller
    # only runs its ground handling, motors at ground idle: the takeoff is over.
    (Phase.TAKEOFF, Event.DESTINATION): Phase.FLYING,
    (Phase.TAKEOFF, Event.DESTINATION_ON_GROUND): Phase.GROUND,
    (Phase.GROUND, Event.DESTINATION_ON_GROUND): Phase.GROUND,
    (Phase.FLYING, Event.DESTINATION): Phase.FLYING,
    (Phase.FLYING, Event.ARM): Phase.FLYING,
    (Phase.FLYING, Event.LAND): Phase.LANDING,
    (Phase.FLYING, Event.FORCE_DISARM): Phase.DISARMED,
    (Phase.LANDING, Event.ARM): Phase.LANDING,
    (Phase.LANDING, Event.LAND): Phase.LANDING,
    (Phase.LANDING, Event.TOUCHDOWN): Phase.DISARMED,
    (Phase.LANDING, Event.AIRBORNE): Phase.FLYING,
    (Phase.LANDING, Event.FORCE_DISARM): Phase.DISARMED,
}
"""Every legal move; anything else is refused (`VehicleRefused`)."""

REFUSALS: dict[tuple[Phase, Event], tuple[Result, str]] = {
    (Phase.TAKEOFF, Event.DISARM): (Result.DENIED, "Disarm refused: in the air"),
    (Phase.FLYING, Event.DISARM): (Result.DENIED, "Disarm refused: in the air"),
    (Phase.LANDING, Event.DISARM): (Result.DENIED, "Disarm refused: in the air"),
    (Phase.DISARMED, Event.TAKEOFF): (Result.DENIED, "Takeoff refused: not armed"),
    (Phase.TAKEOFF, Event.TAKEOFF): (Result.TEMPORARILY_REJECTED, "Takeoff: already taking off"),
    (Phase.FLYING, Event.TAKEOFF): (Result.FAILED, "Takeoff refused: already flying"),
    (Phase.LANDING, Event.TAKEOFF): (Result.FAILED, "Takeoff refused: landing"),
}
"""Refusals with the reason and result a user should see (the rest: DENIED)."""


@dataclass(frozen=True, slots=True)
class ModeRule:
    arm: bool  # may arm in this mode (ArduCopter: not in RTL or LAND)
    takeoff: bool  # NAV_TAKEOFF accepted (GUIDED only, as ArduCopter)
    setpoints: bool  # SET_POSITION_TARGET_* obeyed (GUIDED only)
    needs_position: bool  # needs a GPS fix to enter or arm in


MODE_RULES: dict[CopterMode, ModeRule] = {
    CopterMode.STABILIZE: ModeRule(arm=True, takeoff=False, setpoints=False, needs_position=False),
    CopterMode.GUIDED: ModeRule(arm=True, takeoff=True, setpoints=True, needs_position=True),
    CopterMode.LOITER: ModeRule(arm=True, takeoff=False, setpoints=False, needs_position=True),
    CopterMode.RTL: ModeRule(arm=False, takeoff=False, setpoints=False, needs_position=True),
    CopterMode.LAND: ModeRule(arm=False, takeoff=False, setpoints=False, needs_position=False),
}

LANDED_STATE = {Phase.DISARMED: 1, Phase.GROUND: 1, Phase.TAKEOFF: 3, Phase.FLYING: 2,
                Phase.LANDING: 4}
"""Phase -> MAV_LANDED_STATE (ON_GROUND 1, IN_AIR 2, TAKEOFF 3, LANDING 4)."""


@dataclass(frozen=True, slots=True)
class AirframeLimits:
    max_speed_mps: float = 20.0
    max_accel_mps2: float = 6.0
    kp: float = 1.2  # 1/s^2 per m (with kd a critically damped response)
    kd: float = 2.2  # 1/s
    climb_mps: float = 2.5  # WPNAV_SPEED_UP
    land_mps: float = 0.5  # LAND_SPEED (below 10 m)
    land_high_mps: float = 1.5  # WPNAV_SPEED_DN, ArduCopter's descent above 10 m
    rtl_alt_m: float = 15.0  # RTL_ALT
    battery_s: float = 1200.0  # full to empty while armed
    battery_idle_s: float = 36000.0  # full to empty while disarmed


@dataclass
class Vehicle:
    """One simulated ArduCopter: the state table's state, and the airframe it flies."""

    position_m: tuple[float, float, float]
    limits: AirframeLimits = field(default_factory=AirframeLimits)
    mode: CopterMode = CopterMode.STABILIZE
    phase: Phase = Phase.DISARMED
    velocity_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    home_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gps_ok: bool = True
    setpoint: Setpoint | None = None
    target_alt_m: float = 0.0
    hold_m: tuple[float, float] | None = None
    battery: float = 1.0  # remaining, 0..1
    yaw_rad: float = 0.0
    messages: list[str] = field(default_factory=list)
    """STATUSTEXTs to send (the shell drains it)."""

    @classmethod
    def flying(cls, position_m: tuple[float, float, float], mode: CopterMode = CopterMode.GUIDED,
               **kw: object) -> Vehicle:
        """A vehicle already in the air, armed (the lockstep fleet starts so)."""
        v = cls(position_m, mode=mode, phase=Phase.FLYING, **kw)  # type: ignore[arg-type]
        v.target_alt_m = position_m[2]
        v.hold_m = position_m[:2]
        return v

    # -- the table -------------------------------------------------------------

    @property
    def armed(self) -> bool:
        return self.phase is not Phase.DISARMED

    @property
    def lifted_off(self) -> bool:
        """Off the ground (ArduCopter's `land_complete` cleared): flying or landing, or
        taking off and above home."""
        return self.phase in (Phase.FLYING, Phase.LANDING) or (
            self.phase is Phase.TAKEOFF and self.position_m[2] > 0.0)

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE; ON_GROUND until lift-off, as ArduCopter reports `land_complete`."""
        if self.phase is Phase.TAKEOFF and not self.lifted_off:
            return LANDED_STATE[Phase.GROUND]
        return LANDED_STATE[self.phase]

    def _move(self, event: Event) -> Phase:
        nxt = TRANSITIONS.get((self.phase, event))
        if nxt is None:
            why = f"{event.value} refused while {self.phase.value}"
            result, reason = REFUSALS.get((self.phase, event), (Result.DENIED, why))
            raise VehicleRefused(result, reason)
        self.phase = nxt
        return nxt

    def arm(self) -> None:
        if not self.armed:
            rule = MODE_RULES[self.mode]
            if not rule.arm:
                raise VehicleRefused(Result.FAILED, f"Arm: Mode not armable ({self.mode.name})")
            if rule.needs_position and not self.gps_ok:
                raise VehicleRefused(Result.FAILED, "PreArm: Need Position Estimate")
            if self.battery < 0.05:
                raise VehicleRefused(Result.FAILED, "PreArm: Battery below minimum")
        was = self.armed
        self._move(Event.ARM)
        if not was:
            self.home_m = (self.position_m[0], self.position_m[1], self.home_m[2])
            self.messages.append("Arming motors")

    def disarm(self, force: bool = False) -> None:
        was = self.armed
        self._move(Event.FORCE_DISARM if force else Event.DISARM)
        if was:
            self.velocity_mps = (0.0, 0.0, 0.0) if self.position_m[2] <= 0 else self.velocity_mps
            self.setpoint = None
            self.messages.append("Disarming motors")

    def set_mode(self, mode: CopterMode) -> None:
        rule = MODE_RULES[mode]
        if rule.needs_position and not self.gps_ok:
            raise VehicleRefused(Result.FAILED, f"Mode change to {mode.name} failed: need position")
        if self.mode is mode:
            return
        self.mode = mode
        self.setpoint = None
        self.hold_m = self.position_m[:2]
        if mode in (CopterMode.LAND,) and self.phase in (Phase.TAKEOFF, Phase.FLYING):
            self._move(Event.LAND)
        elif self.phase is Phase.LANDING and mode in (CopterMode.GUIDED, CopterMode.LOITER):
            self._move(Event.AIRBORNE)
        elif mode is CopterMode.RTL and self.phase is Phase.TAKEOFF:
            self.phase = Phase.FLYING  # RTL climbs on its own to RTL_ALT
        if mode is CopterMode.RTL:
            self.target_alt_m = max(self.position_m[2], self.limits.rtl_alt_m)

    def takeoff(self, alt_m: float) -> None:
        if not MODE_RULES[self.mode].takeoff:
            raise VehicleRefused(Result.FAILED, f"Takeoff refused: mode {self.mode.name}")
        if not alt_m > 0:
            raise VehicleRefused(Result.DENIED, f"Takeoff refused: altitude {alt_m} m")
        self._move(Event.TAKEOFF)
        self.target_alt_m = alt_m
        self.hold_m = self.position_m[:2]

    def command_setpoint(self, sp: Setpoint, alt_m: float | None = None) -> bool:
        """A position target (SET_POSITION_TARGET_*, DO_REPOSITION); True if it is flown.

        Obeyed only when armed and in GUIDED. As ArduCopter's `set_destination`, one that
        arrives during a takeoff ends it: off the ground the vehicle flies to the target
        (its altitude, when given, replaces the takeoff altitude); before lift-off the
        takeoff is dropped and the vehicle stays on the ground, armed (False).
        """
        if not MODE_RULES[self.mode].setpoints or self.phase not in (
                Phase.GROUND, Phase.TAKEOFF, Phase.FLYING):
            return False
        if not self.lifted_off:
            self._move(Event.DESTINATION_ON_GROUND)
            self.setpoint = None
            self.target_alt_m = 0.0
            return False
        self._move(Event.DESTINATION)
        self.setpoint = sp
        if alt_m is not None and alt_m > 0:
            self.target_alt_m = alt_m
        return True

    # -- the airframe ----------------------------------------------------------

    def step(self, dt: float, now_s: float) -> None:
        """Advance by dt seconds at simulation time now_s."""
        lim = self.limits
        px, py, pz = self.position_m
        vx, vy, vz = self.velocity_mps
        self.battery = max(0.0, self.battery - dt / (lim.battery_s if self.armed
                                                     else lim.battery_idle_s))
        if self.phase in (Phase.DISARMED, Phase.GROUND):
            self.velocity_mps = (0.0, 0.0, 0.0) if pz <= 0 else (0.0, 0.0, -lim.land_mps * 4)
            if pz > 0 and self.phase is Phase.DISARMED:  # force-disarmed in the air: falls
                self.position_m = (px, py, max(0.0, pz - lim.land_mps * 4 * dt))
            return
        target: tuple[float, float] | None
        tvel = (0.0, 0.0)
        climb = 0.0
        if self.mode is CopterMode.GUIDED and self.setpoint is not None \
                and self.phase is Phase.FLYING:
            sp = self.setpoint
            lead = max(0.0, now_s - sp.t_s)
            target = (sp.position_m[0] + sp.velocity_mps[0] * lead,
                      sp.position_m[1] + sp.velocity_mps[1] * lead)
            tvel = sp.velocity_mps
        elif self.mode is CopterMode.RTL and self.phase is Phase.FLYING:
            target = self.home_m[:2] if pz >= self.target_alt_m - 0.5 else self.hold_m
            if math.hypot(px - self.home_m[0], py - self.home_m[1]) < 1.0 \
                    and abs(vx) + abs(vy) < 0.5 and pz >= self.target_alt_m - 0.5:
                self._move(Event.LAND)
                self.hold_m = self.home_m[:2]
                self.messages.append("RTL: landing")
        else:
            target = self.hold_m
        if self.phase is Phase.LANDING:
            climb = -lim.land_high_mps if pz > 10.0 else -lim.land_mps
        else:
            err = self.target_alt_m - pz
            climb = max(-lim.climb_mps, min(lim.climb_mps, 1.0 * err))
        if target is None:
            ax, ay = -lim.kd * vx, -lim.kd * vy
        else:
            ax = lim.kp * (target[0] - px) + lim.kd * (tvel[0] - vx)
            ay = lim.kp * (target[1] - py) + lim.kd * (tvel[1] - vy)
        if self.phase is Phase.TAKEOFF:
            ax, ay = -lim.kd * vx, -lim.kd * vy
        a = math.hypot(ax, ay)
        if a > lim.max_accel_mps2:
            ax, ay = ax * lim.max_accel_mps2 / a, ay * lim.max_accel_mps2 / a
        vx, vy = vx + ax * dt, vy + ay * dt
        v = math.hypot(vx, vy)
        if v > lim.max_speed_mps:
            vx, vy = vx * lim.max_speed_mps / v, vy * lim.max_speed_mps / v
        vz = climb
        pz = max(0.0, pz + vz * dt)
        self.position_m = (px + vx * dt, py + vy * dt, pz)
        self.velocity_mps = (vx, vy, vz)
        if v > 0.5:
            self.yaw_rad = math.atan2(vx, vy)  # heading from north, clockwise
        if self.phase is Phase.TAKEOFF and pz >= self.target_alt_m - 0.1:
            self._move(Event.CLIMBED)
            self.messages.append(f"Takeoff complete at {pz:.1f} m")
        elif self.phase is Phase.LANDING and pz <= 0.0:
            self.velocity_mps = (0.0, 0.0, 0.0)
            self._move(Event.TOUCHDOWN)
            self.setpoint = None
            self.messages.append("Land complete: disarming")
