"""A simulated ArduCopter: flight modes and arming as one table, and a point-mass airframe.

Pure: no clock, no socket; time is an argument. The state machine is the
table `TRANSITIONS` of (phase, event) -> phase moves, plus which modes allow
which events and how each flies (`MODE_RULES`, with its `Flight` law); a move
not in the table raises `VehicleRefused` with the MAV_RESULT a real ArduCopter
gives, so the MAVLink service turns it into a COMMAND_ACK. Mode numbers are
ArduCopter's (`Mode::Number`). GUIDED flies a `GuidedTarget` (its sub-mode),
AUTO the legs of an `AutoMission`, FOLLOW AP_Follow's lead estimate (`FollowEstimate`).

Frames: local ENU metres around home (x east, y north, z up).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from fleettrack.core.types import Setpoint
from fleettrack.sim.follow import FollowEstimate
from fleettrack.sim.mission import AutoMission, Leg, LegKind


class CopterMode(enum.IntEnum):
    """ArduCopter's custom_mode numbers (ArduCopter/mode.h, `Mode::Number`)."""

    STABILIZE = 0
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9
    POSHOLD = 16
    BRAKE = 17
    FOLLOW = 23


class Flight(enum.Enum):
    """How a mode flies the airframe horizontally once in the air (no RC input: sticks
    centred, as a ground station without a joystick leaves them)."""

    HOLD = "hold"  # hold the position where the mode was entered (LOITER, POSHOLD)
    GUIDED = "guided"  # the GUIDED target (`GuidedTarget`), else hold
    RTL = "rtl"  # climb to RTL_ALT, fly home, land
    BRAKE = "brake"  # decelerate at once, hold where stopped (ArduCopter's ModeBrake)
    DRIFT = "drift"  # no position control: level attitude, air drag slows it (ALT_HOLD)
    AUTO = "auto"  # the stored mission (`fleettrack.sim.mission.AutoMission`)
    FOLLOW = "follow"  # the lead's estimate plus FOLL_OFS_* (`fleettrack.sim.follow`), else hold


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
    arm: bool  # may arm in this mode (ArduCopter: not in RTL, LAND or BRAKE)
    takeoff: bool  # NAV_TAKEOFF accepted (GUIDED only, as ArduCopter)
    setpoints: bool  # SET_POSITION_TARGET_* obeyed (GUIDED only)
    needs_position: bool  # needs a GPS fix to enter or arm in
    flight: Flight = Flight.HOLD
    ends_landing: bool = False  # entered while landing: the descent stops, it hovers


MODE_RULES: dict[CopterMode, ModeRule] = {
    CopterMode.STABILIZE: ModeRule(arm=True, takeoff=False, setpoints=False, needs_position=False),
    CopterMode.ALT_HOLD: ModeRule(arm=True, takeoff=False, setpoints=False, needs_position=False,
                                  flight=Flight.DRIFT, ends_landing=True),
    CopterMode.AUTO: ModeRule(arm=False, takeoff=False, setpoints=False, needs_position=True,
                              flight=Flight.AUTO, ends_landing=True),
    CopterMode.GUIDED: ModeRule(arm=True, takeoff=True, setpoints=True, needs_position=True,
                                flight=Flight.GUIDED, ends_landing=True),
    CopterMode.LOITER: ModeRule(arm=True, takeoff=False, setpoints=False, needs_position=True,
                                ends_landing=True),
    CopterMode.RTL: ModeRule(arm=False, takeoff=False, setpoints=False, needs_position=True,
                             flight=Flight.RTL),
    CopterMode.LAND: ModeRule(arm=False, takeoff=False, setpoints=False, needs_position=False),
    CopterMode.POSHOLD: ModeRule(arm=True, takeoff=False, setpoints=False, needs_position=True,
                                 ends_landing=True),
    CopterMode.BRAKE: ModeRule(arm=False, takeoff=False, setpoints=False, needs_position=True,
                               flight=Flight.BRAKE, ends_landing=True),
    CopterMode.FOLLOW: ModeRule(arm=False, takeoff=False, setpoints=False, needs_position=True,
                                flight=Flight.FOLLOW, ends_landing=True),
}
"""Each mode's rules; a new mode is one row here (and its number in `CopterMode`)."""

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
    guided_timeout_s: float = 3.0  # GUID_TIMEOUT: a velocity/acceleration target expires
    yaw_rate_max_rps: float = math.pi / 2  # how fast a commanded heading is turned to
    drag_per_s: float = 0.3  # ALT_HOLD with the sticks centred: only drag slows it


@dataclass(frozen=True, slots=True)
class GuidedTarget:
    """A GUIDED target as ArduCopter's ModeGuided keeps it: local ENU, m, m/s, m/s^2.

    Which fields are set is the sub-mode (`ModeGuided::SubMode`): a position alone
    (`set_destination`), a position and velocity, with an acceleration or not
    (`set_destination_posvelaccel`), a velocity with or without an acceleration
    (`set_velaccel`), an acceleration alone (`set_accel`). A velocity carries the
    position target on from `t_s`, when it arrived; velocity and acceleration expire
    after GUID_TIMEOUT without an update (the position stays). `yaw_rad` is the heading
    to turn to (from north, clockwise); `yaw_rate_rps` a turn rate.
    """

    t_s: float
    position_m: tuple[float, float, float] | None = None
    velocity_mps: tuple[float, float, float] | None = None
    accel_mps2: tuple[float, float, float] | None = None
    yaw_rad: float | None = None
    yaw_rate_rps: float | None = None

    def __post_init__(self) -> None:
        if self.position_m is None and self.velocity_mps is None and self.accel_mps2 is None:
            raise ValueError("a GUIDED target needs a position, a velocity or an acceleration")
        for name in ("position_m", "velocity_mps", "accel_mps2"):
            v = getattr(self, name)
            if v is not None and not all(math.isfinite(c) for c in v):
                raise ValueError(f"GuidedTarget.{name} must be finite, got {v!r}")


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
    setpoint: GuidedTarget | None = None
    target_alt_m: float = 0.0
    hold_m: tuple[float, float] | None = None
    battery: float = 1.0  # remaining, 0..1
    yaw_rad: float = 0.0
    messages: list[str] = field(default_factory=list)
    """STATUSTEXTs to send (the shell drains it)."""
    auto: AutoMission | None = None
    """The mission AUTO flies (the service sets it from the stored mission)."""
    follow: FollowEstimate | None = None
    """The lead's estimate FOLLOW flies (the service feeds it FOLLOW_TARGET)."""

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
        if rule.flight is Flight.FOLLOW and (self.follow is None
                                             or not self.follow.params.enable):
            raise VehicleRefused(Result.FAILED, "Mode change to FOLLOW failed: FOLL_ENABLE = 0")
        if rule.flight is Flight.AUTO and self.armed and not self.lifted_off and not (
                self.auto is not None and self.auto.starts_with_takeoff()):
            raise VehicleRefused(Result.FAILED, "Auto: Missing Takeoff Cmd")
        self.mode = mode
        self.setpoint = None
        # BRAKE holds where it comes to a stop, the others where they were entered
        self.hold_m = None if rule.flight is Flight.BRAKE else self.position_m[:2]
        if mode in (CopterMode.LAND,) and self.phase in (Phase.TAKEOFF, Phase.FLYING):
            self._move(Event.LAND)
        elif self.phase is Phase.LANDING and rule.ends_landing:
            self._move(Event.AIRBORNE)
            self.target_alt_m = self.position_m[2]
        elif mode is CopterMode.RTL and self.phase is Phase.TAKEOFF:
            self.phase = Phase.FLYING  # RTL climbs on its own to RTL_ALT
        if mode is CopterMode.RTL:
            self.target_alt_m = max(self.position_m[2], self.limits.rtl_alt_m)
        if rule.flight is Flight.AUTO:
            self.target_alt_m = self.position_m[2]
            if self.auto is not None:
                self.auto.start(self.position_m)
                leg = self.auto.leg(0.0, self.position_m, False, self.limits.rtl_alt_m)
                if leg.kind is LegKind.TAKEOFF and self.phase is Phase.GROUND:
                    self._move(Event.TAKEOFF)
                    self.target_alt_m = leg.point_m[2]

    def takeoff(self, alt_m: float) -> None:
        if not MODE_RULES[self.mode].takeoff:
            raise VehicleRefused(Result.FAILED, f"Takeoff refused: mode {self.mode.name}")
        if not alt_m > 0:
            raise VehicleRefused(Result.DENIED, f"Takeoff refused: altitude {alt_m} m")
        self._move(Event.TAKEOFF)
        self.target_alt_m = alt_m
        self.hold_m = self.position_m[:2]

    def command_setpoint(self, sp: Setpoint, alt_m: float | None = None) -> bool:
        """A position and velocity target at `alt_m` (None or <= 0: the altitude it is
        flying to); see `command_target`."""
        e, n = sp.position_m
        up = alt_m if alt_m is not None and alt_m > 0 else self.target_alt_m
        return self.command_target(GuidedTarget(sp.t_s, (e, n, up), (*sp.velocity_mps, 0.0)))

    def command_target(self, target: GuidedTarget) -> bool:
        """A GUIDED target (SET_POSITION_TARGET_*, DO_REPOSITION); True if it is flown.

        Obeyed only when armed and in GUIDED. As ArduCopter's `set_destination*` and
        `set_velaccel`, one that arrives during a takeoff ends it: off the ground the
        vehicle flies the target (a position's altitude replaces the takeoff altitude);
        before lift-off the takeoff is dropped and the vehicle stays on the ground,
        armed (False).
        """
        if not MODE_RULES[self.mode].setpoints or self.phase not in (
                Phase.GROUND, Phase.TAKEOFF, Phase.FLYING):
            return False
        if not self.lifted_off:
            self._move(Event.DESTINATION_ON_GROUND)
            self.setpoint = None
            self.target_alt_m = 0.0
            return False
        was_climbing = self.phase is Phase.TAKEOFF
        self._move(Event.DESTINATION)
        previous, self.setpoint = self.setpoint, target
        if target.position_m is not None:
            self.target_alt_m = max(0.0, target.position_m[2])
        elif was_climbing or previous is None or previous.position_m is not None:
            self.target_alt_m = self.position_m[2]  # a velocity holds the height it starts at
        return True

    def guided_stop(self, now_s: float) -> None:
        """ArduCopter's `ModeGuided::init(true)` on a target it cannot fly: stop where it
        is and hold (in GUIDED only; elsewhere nothing happens)."""
        if MODE_RULES[self.mode].setpoints:
            self.command_target(GuidedTarget(now_s, self.position_m))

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
        tvel: tuple[float, float] | None = (0.0, 0.0)  # None: no velocity loop
        accel = (0.0, 0.0)
        climb_ff = 0.0
        law = MODE_RULES[self.mode].flight
        if law is Flight.GUIDED and self.setpoint is not None and self.phase is Phase.FLYING:
            target, tvel, accel, climb_ff = self._guided(dt, now_s)
        elif law is Flight.BRAKE:
            if self.hold_m is None and math.hypot(vx, vy) < 0.2:
                self.hold_m = (px, py)  # stopped: hold here
            target = self.hold_m
        elif law is Flight.DRIFT:
            target, tvel = None, None
            accel = (-lim.drag_per_s * vx, -lim.drag_per_s * vy)
        elif law is Flight.RTL and self.phase is Phase.FLYING:
            target = self._rtl(px, py, pz, vx, vy)
        elif law is Flight.FOLLOW and self.follow is not None and self.phase is Phase.FLYING:
            target, tvel, accel, climb_ff = self._follow(dt, now_s)
        elif law is Flight.AUTO and self.auto is not None and self.phase is not Phase.LANDING:
            leg = self.auto.leg(now_s, self.position_m, False, lim.rtl_alt_m)
            target, tvel = self._fly_leg(leg, px, py, pz, vx, vy)
        else:
            target = self.hold_m
        if self.phase is Phase.LANDING:
            climb = -lim.land_high_mps if pz > 10.0 else -lim.land_mps
        else:
            err = self.target_alt_m - pz
            climb = max(-lim.climb_mps, min(lim.climb_mps, climb_ff + 1.0 * err))
        ax, ay = accel
        if target is not None:
            ax += lim.kp * (target[0] - px)
            ay += lim.kp * (target[1] - py)
        if tvel is not None:
            ax += lim.kd * (tvel[0] - vx)
            ay += lim.kd * (tvel[1] - vy)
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
        self._turn(dt, vx, vy, now_s)
        if self.phase is Phase.TAKEOFF and pz >= self.target_alt_m - 0.1:
            self._move(Event.CLIMBED)
            self.messages.append(f"Takeoff complete at {pz:.1f} m")
        elif self.phase is Phase.LANDING and pz <= 0.0:
            self.velocity_mps = (0.0, 0.0, 0.0)
            self._move(Event.TOUCHDOWN)
            self.setpoint = None
            self.messages.append("Land complete: disarming")
            if self.mode is CopterMode.AUTO and self.auto is not None:
                self.auto.leg(now_s, self.position_m, True, lim.rtl_alt_m)  # landed: done

    def _guided(self, dt: float, now_s: float) -> tuple[
            tuple[float, float] | None, tuple[float, float] | None, tuple[float, float], float]:
        """The GUIDED target now: (position to hold or None, velocity to follow or None,
        acceleration feed-forward, climb-rate feed-forward); moves `target_alt_m`."""
        g = self.setpoint
        assert g is not None
        expires_s = g.t_s + self.limits.guided_timeout_s
        fresh = now_s <= expires_s
        zero = (0.0, 0.0, 0.0)
        vel = g.velocity_mps if g.velocity_mps is not None and fresh else None
        acc = g.accel_mps2 if g.accel_mps2 is not None and fresh else zero
        if g.position_m is not None:  # position, or position and velocity (and accel)
            # the velocity carries the position target on (until it expires)
            lead = max(0.0, min(now_s, expires_s) - g.t_s)
            gv = g.velocity_mps or zero
            target = (g.position_m[0] + gv[0] * lead, g.position_m[1] + gv[1] * lead)
            self.target_alt_m = max(0.0, g.position_m[2] + gv[2] * lead)
            v = vel or zero
            return target, (v[0], v[1]), (acc[0], acc[1]), v[2]
        if g.velocity_mps is not None or not fresh:  # velocity (and accel); expired: stop
            v = vel or zero
            self.target_alt_m = max(0.0, self.target_alt_m + v[2] * dt)
            return None, (v[0], v[1]), (acc[0], acc[1]), v[2]
        return None, None, (acc[0], acc[1]), 0.0  # acceleration alone, height held

    def _follow(self, dt: float, now_s: float) -> tuple[
            tuple[float, float] | None, tuple[float, float] | None, tuple[float, float], float]:
        """FOLLOW: the lead's shaped estimate plus the offset (position, velocity and
        acceleration fed forward); without one (lost, too far) it holds where it is, as
        ModeFollow stops when AP_Follow has no target."""
        assert self.follow is not None
        goal = self.follow.goal(dt, now_s, self.position_m)
        if goal is None:
            if self.hold_m is None:
                self.hold_m = self.position_m[:2]
            return self.hold_m, (0.0, 0.0), (0.0, 0.0), 0.0
        self.hold_m = None
        (e, n, up), vel, acc = goal
        self.target_alt_m = max(0.0, up)
        return (e, n), (vel[0], vel[1]), (acc[0], acc[1]), vel[2]

    def _turn(self, dt: float, vx: float, vy: float, now_s: float) -> None:
        """The heading: a GUIDED target's yaw or yaw rate (held once it expires, as
        ArduCopter's auto_yaw falls back to HOLD), else the direction of travel."""
        g = self.setpoint if MODE_RULES[self.mode].flight is Flight.GUIDED else None
        if g is not None and g.yaw_rad is not None:
            err = math.atan2(math.sin(g.yaw_rad - self.yaw_rad),
                             math.cos(g.yaw_rad - self.yaw_rad))
            step = self.limits.yaw_rate_max_rps * dt
            self.yaw_rad = (self.yaw_rad + max(-step, min(step, err))) % (2 * math.pi)
        elif g is not None and g.yaw_rate_rps is not None:
            if now_s > g.t_s + self.limits.guided_timeout_s:
                return
            rate = max(-self.limits.yaw_rate_max_rps,
                       min(self.limits.yaw_rate_max_rps, g.yaw_rate_rps))
            self.yaw_rad = (self.yaw_rad + rate * dt) % (2 * math.pi)
        elif math.hypot(vx, vy) > 0.5:
            self.yaw_rad = math.atan2(vx, vy)  # heading from north, clockwise

    def _rtl(self, px: float, py: float, pz: float, vx: float, vy: float
             ) -> tuple[float, float] | None:
        """RTL: climb where it is to target_alt_m, fly home, then land there."""
        target = self.home_m[:2] if pz >= self.target_alt_m - 0.5 else self.hold_m
        if math.hypot(px - self.home_m[0], py - self.home_m[1]) < 1.0 \
                and abs(vx) + abs(vy) < 0.5 and pz >= self.target_alt_m - 0.5:
            self._move(Event.LAND)
            self.hold_m = self.home_m[:2]
            self.messages.append("RTL: landing")
        return target

    def _fly_leg(self, leg: Leg, px: float, py: float, pz: float, vx: float, vy: float
                 ) -> tuple[tuple[float, float] | None, tuple[float, float] | None]:
        """AUTO: one mission leg -> (position to hold, velocity to follow)."""
        e, n, u = leg.point_m
        if leg.kind is LegKind.GOTO:  # at the leg's speed, slowing down near the point
            self.target_alt_m = max(0.0, u)
            dist = math.hypot(e - px, n - py)
            if dist < 1e-6:
                return (e, n), (0.0, 0.0)
            speed = min(leg.speed_mps, self.limits.max_speed_mps, 1.0 * dist)
            return None, ((e - px) / dist * speed, (n - py) / dist * speed)
        if leg.kind is LegKind.LAND:
            self.hold_m = (e, n)
            if self.phase is Phase.FLYING:
                self._move(Event.LAND)
            return (e, n), (0.0, 0.0)
        if leg.kind is LegKind.RTL:  # climbs where the item started (e, n), then home
            self.target_alt_m, self.hold_m = u, (e, n)
            return self._rtl(px, py, pz, vx, vy), (0.0, 0.0)
        if leg.kind is LegKind.TAKEOFF:
            self.target_alt_m = u
            return self.hold_m, (0.0, 0.0)
        self.target_alt_m = max(0.0, u)  # HOLD
        return (e, n), (0.0, 0.0)
