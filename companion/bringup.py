"""The companion's vehicle bring-up: a pure state machine, one table. Sans-IO.

A companion computer brings its vehicle up the way MAVSDK apps and DroneKit
scripts do: wait for the autopilot's HEARTBEAT, ask for the streams it needs
(SET_MESSAGE_INTERVAL), wait until GPS and the estimator are healthy, switch to
the guided mode, arm, take off, and fly the formation slot (in the guidance's fly mode:
GUIDED, or FOLLOW for `--guidance follow`, asked for once off the ground; parameters the
guidance needs are set first, each PARAM_SET checked by its PARAM_VALUE echo, in
SET_PARAMS before the guided switch). It lands on a
`land` request (a ground command, or shutdown) and disarms once down.

The health messages are among the requested streams, so the streams are asked
for before the health wait (an autopilot is free to stream nothing by default).

`TRANSITIONS` lists every (phase, event) -> phase move; the autopilot type picks the
order of the guided switch (PX4 enters offboard only at altitude, with setpoints already
streaming; ArduCopter flies the slot, FLY, as soon as it is off the ground, since a
position target ends its GUIDED takeoff). Events are level-triggered: after every input
`poll(now)` checks what the current phase waits for against the latest vehicle view
(`VehicleView`), fires the event and moves on, so a vehicle that is already armed or
airborne (a companion restarted in flight) passes through the phases at once. A phase
waiting on a command re-sends it every `RETRY_S` with the COMMAND_LONG confirmation
counter incremented. Nothing here reads a clock or a socket: time is an argument,
commands come out as values.

Leaving the vehicle safe: whether it may be flying is judged from what the autopilot said
last (armed, not on the ground), not from the phase alone, so a land request during a
restart of the bring-up (the link lost: back to WAIT_HEARTBEAT, the view kept) lands a
vehicle left flying; LAND keeps asking for the land mode while the link is silent. A
pilot who switches the vehicle out of the guided mode while it flies its slot (a
HEARTBEAT's custom_mode) gets it: PILOT sends nothing, and FLY resumes once the vehicle
is back in the guided mode; a companion that exits then leaves the vehicle to the pilot.
A station that flies the vehicle in the guided mode itself (MAVSDK's offboard,
`goto_location`) is told apart by the target the autopilot reports
(POSITION_TARGET_LOCAL_NED, `companion.targets`), once the autopilot has reported one of
ours since FLY began: a target of another kind makes it the pilot's too. The slot is
taken back when the vehicle comes back into the guided mode from another mode with no
one's target in it (the guided mode's own zero velocity); a station's target that comes
with the mode (DO_REPOSITION switching to GUIDED) keeps it the pilot's.
Each such change comes out as a `PilotChange` for the shell to report. Arming from the
ground waits for the fleet's agreement (`on_fleet_agreed`: the simulator's scenario is
ours) when the configuration asks for it.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field
from typing import Any

from companion.autopilots import ARDUCOPTER, AutopilotType
from companion.targets import TargetWatch
from fleettrack.mavlink import codec as mc

log = logging.getLogger(__name__)
dialect = mc.dialect

RETRY_S = 1.0
"""A command not yet confirmed is sent again after this many seconds."""
STREAM_ATTEMPTS = 3
"""SET_MESSAGE_INTERVAL requests go out this many times at most; then the bring-up goes on."""
HEALTH_GRACE_HEARTBEATS = 2
"""A health message (SYS_STATUS, GPS_RAW_INT) not seen in this many autopilot heartbeats
of the health wait is not waited for: the autopilot does not send it (nor when it refused
every stream request). (Counted in the
autopilot's heartbeats, not in wall seconds, so a simulated vehicle at 10x waits as long.)"""
HEARTBEAT_LOST_S = 3.0
"""No autopilot HEARTBEAT for this long: the link is lost, the bring-up starts over."""
CLIMB_FRACTION = 0.9
"""Take-off is complete at this fraction of the commanded altitude (ArduPilot's own rule
is 'within a metre or so'; this works for any altitude)."""
LANDED_ALT_M = 0.5
NAV_ALT_M = 2.0
"""ArduPilot: the slot is flown (FLY) from this height above home, once the autopilot no
longer says ON_GROUND. A position target ends ArduCopter's GUIDED takeoff
(`ModeGuided::set_destination`) and the vehicle finishes the climb on its way to the
slot (the setpoints carry the flight altitude), instead of climbing in place while the
slot moves away with the target. Not before lift-off: while ArduCopter's `land_complete`
is set, a position target ends the takeoff with the vehicle still on the ground."""

TARGET_REPORT_HZ = 4.0
"""How often the autopilot is asked to report its guided target (whose it is)."""

GPS_FIX_3D = 3
HEALTH_BITS = dialect.MAV_SYS_STATUS_SENSOR_GPS | dialect.MAV_SYS_STATUS_AHRS
ARMED_FLAG = dialect.MAV_MODE_FLAG_SAFETY_ARMED


class Phase(enum.Enum):
    WAIT_HEARTBEAT = "wait_heartbeat"
    REQUEST_STREAMS = "request_streams"
    WAIT_HEALTH = "wait_health"
    SET_PARAMS = "set_params"  # PARAM_SET what the guidance needs, until PARAM_VALUE says so
    SET_GUIDED = "set_guided"
    ARM = "arm"
    TAKEOFF = "takeoff"
    CLIMB = "climb"
    FLY = "fly"
    LAND = "land"
    DISARM = "disarm"
    PILOT = "pilot"  # a pilot's mode: the vehicle is theirs until it is guided again
    DONE = "done"


class Event(enum.Enum):
    HEARTBEAT = "heartbeat"
    STREAMS_SET = "streams_set"
    HEALTHY = "healthy"
    PARAMS_SET = "params_set"  # every parameter echoed with its value
    GUIDED = "guided"
    ARMED = "armed"
    TAKEOFF_ACCEPTED = "takeoff_accepted"
    LIFTED_OFF = "lifted_off"  # off the ground, NAV_ALT_M up
    AT_ALTITUDE = "at_altitude"
    LAND = "land"  # a land request, the vehicle may be flying
    STAND_DOWN = "stand_down"  # a land request, the vehicle on the ground
    HAND_OVER = "hand_over"  # the companion leaves: a pilot's vehicle stays theirs
    PILOT_MODE = "pilot_mode"  # the HEARTBEAT says a mode other than guided
    PILOT_TARGET = "pilot_target"  # the autopilot reports a target that is not ours
    LANDED = "landed"
    DISARMED = "disarmed"
    LINK_LOST = "link_lost"


P, E = Phase, Event
_COMMON = {
    (P.WAIT_HEARTBEAT, E.HEARTBEAT): P.REQUEST_STREAMS,
    (P.REQUEST_STREAMS, E.STREAMS_SET): P.WAIT_HEALTH,
    (P.TAKEOFF, E.TAKEOFF_ACCEPTED): P.CLIMB,
    (P.LAND, E.LANDED): P.DISARM,
    (P.LAND, E.DISARMED): P.DONE,
    (P.DISARM, E.DISARMED): P.DONE,
    (P.FLY, E.PILOT_MODE): P.PILOT,  # the pilot took it: hands off
    (P.FLY, E.PILOT_TARGET): P.PILOT,  # a station flies it in guided: hands off
    (P.SET_GUIDED, E.PILOT_MODE): P.PILOT,  # still the pilot's after a restart
    (P.PILOT, E.GUIDED): P.FLY,  # guided again: the slot is flown again
    (P.PILOT, E.HAND_OVER): P.DONE,
}
_ARDUPILOT_ORDER = {  # GUIDED first: ArduCopter takes off only in GUIDED, once armed
    (P.WAIT_HEALTH, E.HEALTHY): P.SET_GUIDED,
    (P.SET_GUIDED, E.GUIDED): P.ARM,
    (P.ARM, E.ARMED): P.TAKEOFF,
    (P.CLIMB, E.LIFTED_OFF): P.FLY,  # a position target ends the takeoff: climbs on the way
}
_GUIDED_LAST_ORDER = {  # PX4: arm, take off (AUTO.TAKEOFF), then offboard at altitude
    (P.WAIT_HEALTH, E.HEALTHY): P.ARM,
    (P.ARM, E.ARMED): P.TAKEOFF,
    (P.CLIMB, E.AT_ALTITUDE): P.SET_GUIDED,
    (P.SET_GUIDED, E.GUIDED): P.FLY,
}
_ON_THE_GROUND = (P.WAIT_HEARTBEAT, P.REQUEST_STREAMS, P.WAIT_HEALTH, P.SET_PARAMS)


def transitions(guided_after_takeoff: bool, set_params: bool = False
                ) -> dict[tuple[Phase, Event], Phase]:
    """The whole table for one order of the guided switch (with the parameters set
    once healthy, before anything else, when the guidance has some)."""
    table = dict(_COMMON)
    table.update(_GUIDED_LAST_ORDER if guided_after_takeoff else _ARDUPILOT_ORDER)
    if set_params:
        table[(P.SET_PARAMS, E.PARAMS_SET)] = table[(P.WAIT_HEALTH, E.HEALTHY)]
        table[(P.WAIT_HEALTH, E.HEALTHY)] = P.SET_PARAMS
    for phase in Phase:  # a land request: land what may fly, finish what cannot
        if phase not in (P.LAND, P.DISARM, P.DONE):
            table[(phase, E.LAND)] = P.LAND
            table[(phase, E.STAND_DOWN)] = P.DONE if phase in _ON_THE_GROUND else P.LAND
        # a lost link: start over; but a landing goes on asking (the vehicle may hear)
        if phase not in (P.WAIT_HEARTBEAT, P.LAND, P.DISARM, P.DONE):
            table[(phase, E.LINK_LOST)] = P.WAIT_HEARTBEAT
    return table


@dataclass(frozen=True, slots=True)
class Command:
    """A COMMAND_LONG for the autopilot: command id, params 1..7, confirmation."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    confirmation: int = 0


@dataclass(frozen=True, slots=True)
class ParamSet:
    """A PARAM_SET for the autopilot: name and value (REAL32 on the wire, as ArduPilot)."""

    name: str
    value: float


PARAM_TOLERANCE = 1e-4
"""An echoed PARAM_VALUE matches what was set within this (relative; float32 on the wire)."""


@dataclass(slots=True)
class VehicleView:
    """What the autopilot's messages said last (None: not heard)."""

    heartbeat_s: float | None = None
    heartbeats: int = 0
    armed: bool = False
    mode: str | None = None
    heartbeat_mode: str | None = None
    """The mode the last HEARTBEAT said (None: not in the autopilot type's table)."""
    custom_mode: int | None = None
    guided_heartbeats: int = 0
    gps_fix: int | None = None
    sensors_ok: bool | None = None
    relative_alt_m: float | None = None
    home_amsl_m: float | None = None
    on_ground: bool | None = None
    takeoff_accepted: bool = False
    interval_acks: int = 0
    interval_accepted: int = 0
    params: dict[str, float] = field(default_factory=dict)
    """PARAM_VALUE echoes heard: name -> value."""


@dataclass(frozen=True, slots=True)
class PilotChange:
    """The vehicle left the guided mode while flying its slot (`away`), or came back."""

    t_s: float
    mode: str
    away: bool


@dataclass(frozen=True, slots=True)
class BringupConfig:
    autopilot: AutopilotType = ARDUCOPTER
    altitude_m: float = 20.0
    streams_hz: tuple[tuple[int, float], ...] = ()
    """(message id, rate Hz) to ask for with SET_MESSAGE_INTERVAL."""
    await_fleet: bool = False
    """Arm a vehicle on the ground only once `on_fleet_agreed` has been called."""
    params: tuple[tuple[str, float], ...] = ()
    """Parameters to set once healthy (PARAM_SET, each checked by its PARAM_VALUE)."""
    fly_mode: str = "guided"
    """The mode the slot is flown in once off the ground (the guidance's: `follow` for
    the autopilot's own follow mode); the take-off is always in the guided mode."""
    starts_airborne: bool = False
    """The vehicle is flying before anything is heard from it (the lockstep simulator's
    fleet starts in the air): a land request before its first HEARTBEAT lands it."""

    def __post_init__(self) -> None:
        if not self.altitude_m > 0:
            raise ValueError(f"take-off altitude must be > 0 m, got {self.altitude_m}")
        for msg_id, hz in self.streams_hz:
            if not hz > 0:
                raise ValueError(f"stream rate of message {msg_id} must be > 0 Hz, got {hz}")


def standard_streams(position_hz: float) -> tuple[tuple[int, float], ...]:
    """What the bring-up reads (health at 2 Hz, the guided target at 4 Hz) and the
    position at the step rate."""
    return ((dialect.MAVLINK_MSG_ID_SYS_STATUS, 2.0), (dialect.MAVLINK_MSG_ID_GPS_RAW_INT, 2.0),
            (dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, position_hz),
            (dialect.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2.0),
            (dialect.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, TARGET_REPORT_HZ))


class Bringup:
    def __init__(self, config: BringupConfig):
        self.config = config
        self.table = transitions(config.autopilot.guided_after_takeoff, bool(config.params))
        self._fly_mode_seen = False
        self.phase = Phase.WAIT_HEARTBEAT
        self.view = self._unheard_view()
        self.entered_s = 0.0
        self.history: list[tuple[float, Phase]] = []
        self._sent_s = -math.inf
        self._attempts = 0
        self._heartbeats_at_entry = 0
        self._guided_at_entry = 0
        self.fleet_agreed = False
        self.pilot_has_it = False
        self.changes: list[PilotChange] = []
        self.targets = self._new_watch()

    # -- inputs: what the autopilot said ---------------------------------------

    def on_heartbeat(self, now_s: float, base_mode: int, custom_mode: int) -> None:
        v = self.view
        v.heartbeat_s = now_s
        v.heartbeats += 1
        v.armed = bool(base_mode & ARMED_FLAG)
        v.mode = v.heartbeat_mode = self.config.autopilot.mode_name(custom_mode)
        v.custom_mode = custom_mode
        v.guided_heartbeats += v.mode == "guided"

    def on_fleet_agreed(self) -> None:
        """The fleet this companion joins flies its scenario: it may arm its vehicle."""
        self.fleet_agreed = True

    def on_sys_status(self, present: int, enabled: int, health: int) -> None:
        wanted = present & enabled & HEALTH_BITS
        self.view.sensors_ok = (health & wanted) == wanted

    def on_gps_raw(self, fix_type: int) -> None:
        self.view.gps_fix = fix_type

    def on_global_position(self, alt_amsl_m: float, relative_alt_m: float) -> None:
        self.view.relative_alt_m = relative_alt_m
        self.view.home_amsl_m = alt_amsl_m - relative_alt_m

    def on_position_target(self, type_mask: int, vn: float, ve: float, vd: float) -> None:
        self.targets.report(type_mask, (vn, ve, vd))

    def _new_watch(self) -> TargetWatch:
        """Whose target is flown, judged when the slot is flown in the guided mode by an
        autopilot that reports its target."""
        cfg = self.config
        return TargetWatch(cfg.autopilot.reports_guided_target and cfg.fly_mode == "guided",
                           HEALTH_GRACE_HEARTBEATS)

    def on_extended_sys_state(self, landed_state: int) -> None:
        self.view.on_ground = landed_state == dialect.MAV_LANDED_STATE_ON_GROUND

    def on_command_ack(self, now_s: float, command: int, result: int) -> None:
        accepted = result in (dialect.MAV_RESULT_ACCEPTED, dialect.MAV_RESULT_IN_PROGRESS)
        v = self.view
        if command == dialect.MAV_CMD_SET_MESSAGE_INTERVAL:
            # answered, whatever the answer: a refused stream is not worth waiting for
            v.interval_acks += 1
            v.interval_accepted += accepted
        elif command == dialect.MAV_CMD_NAV_TAKEOFF and accepted:
            v.takeoff_accepted = True
        elif command == dialect.MAV_CMD_DO_SET_MODE and accepted and self.phase in (
                P.SET_GUIDED, P.LAND):
            v.mode = "guided" if self.phase is P.SET_GUIDED else "land"  # HEARTBEAT confirms
        elif command == dialect.MAV_CMD_COMPONENT_ARM_DISARM and accepted:
            v.armed = self.phase is not P.DISARM
        if not accepted and command != dialect.MAV_CMD_SET_MESSAGE_INTERVAL:
            log.warning("autopilot refused command %d (result %d) in %s; retrying",
                        command, result, self.phase.value)

    def on_message(self, now_s: float, name: str, msg: Any) -> bool:
        """One decoded message from the autopilot's link; False if not one the bring-up reads."""
        if name == "HEARTBEAT":
            self.on_heartbeat(now_s, msg.base_mode, msg.custom_mode)
        elif name == "GLOBAL_POSITION_INT":
            self.on_global_position(msg.alt / 1000.0, msg.relative_alt / 1000.0)
        elif name == "SYS_STATUS":
            self.on_sys_status(msg.onboard_control_sensors_present,
                               msg.onboard_control_sensors_enabled,
                               msg.onboard_control_sensors_health)
        elif name == "GPS_RAW_INT":
            self.on_gps_raw(msg.fix_type)
        elif name == "EXTENDED_SYS_STATE":
            self.on_extended_sys_state(msg.landed_state)
        elif name == "POSITION_TARGET_LOCAL_NED":
            self.on_position_target(msg.type_mask, msg.vx, msg.vy, msg.vz)
        elif name == "COMMAND_ACK":
            self.on_command_ack(now_s, msg.command, msg.result)
        elif name == "PARAM_VALUE":
            pid = msg.param_id
            pid = pid.decode("ascii", "replace") if isinstance(pid, bytes) else str(pid)
            self.view.params[pid.rstrip("\x00")] = float(msg.param_value)
        else:
            return False
        return True

    def request_land(self, now_s: float) -> None:
        self._fire(now_s, E.LAND if self.may_be_flying else E.STAND_DOWN)

    def request_exit(self, now_s: float) -> None:
        """The companion is leaving: land what it flies; a pilot's vehicle stays theirs."""
        if not self._fire(now_s, E.HAND_OVER):
            self.request_land(now_s)

    def drain_changes(self) -> list[PilotChange]:
        out, self.changes = self.changes, []
        return out

    def _unheard_view(self) -> VehicleView:
        """What is known before the autopilot has said anything."""
        if self.config.starts_airborne:
            return VehicleView(armed=True)
        return VehicleView()

    def restart(self, now_s: float) -> None:
        """The autopilot restarted (its clock went back): bring it up again from scratch;
        but a landing goes on (a vehicle that did reboot is down, and DISARMED ends it)."""
        self.view = VehicleView()
        self.targets = self._new_watch()
        self.pilot_has_it = False
        self._enter(now_s, P.LAND if self.phase in (P.LAND, P.DISARM) else P.WAIT_HEARTBEAT)

    # -- outputs ---------------------------------------------------------------

    @property
    def flying(self) -> bool:
        return self.phase is P.FLY

    @property
    def wants_setpoints(self) -> bool:
        """FLY; and before offboard on PX4, which takes it only while setpoints stream."""
        return self.phase is P.FLY or (
            self.phase is P.SET_GUIDED and self.config.autopilot.guided_after_takeoff)

    @property
    def airborne(self) -> bool:
        return self.phase in (P.TAKEOFF, P.CLIMB, P.FLY, P.LAND, P.PILOT) or (
            self.phase is P.SET_GUIDED and self.config.autopilot.guided_after_takeoff)

    @property
    def may_be_flying(self) -> bool:
        """Airborne by the phase, or armed and not known to be down by the last word
        heard (a restart of the bring-up keeps it: the vehicle did not land by itself)."""
        v = self.view
        if self.airborne:
            return True
        if not v.armed:
            return False
        if v.on_ground is not None:
            return not v.on_ground
        return v.relative_alt_m is None or v.relative_alt_m >= LANDED_ALT_M

    def poll(self, now_s: float) -> list[Command | ParamSet]:
        """Move on as far as the vehicle view allows; the commands to send now."""
        for _ in range(len(Phase)):
            event = self._completed(now_s)
            if event is None or not self._fire(now_s, event):
                break
        return self._commands(now_s)

    # -- internals -------------------------------------------------------------

    def _fire(self, now_s: float, event: Event) -> bool:
        nxt = self.table.get((self.phase, event))
        if nxt is None:
            return False  # the network may say anything at any time: not a move here
        self._enter(now_s, nxt)
        return True

    def _enter(self, now_s: float, phase: Phase) -> None:
        log.info("bring-up: %s -> %s at %.1f s", self.phase.value, phase.value, now_s)
        v = self.view
        if phase is P.PILOT:
            self.pilot_has_it = True
            in_guided = v.heartbeat_mode in ("guided", self.config.fly_mode)
            self.targets.pilot(in_guided)
            mode = v.heartbeat_mode or f"mode {v.custom_mode}"
            self.changes.append(PilotChange(now_s, f"{mode} (station)" if in_guided else mode,
                                            True))
        elif phase is P.FLY:
            if self.pilot_has_it:
                self.changes.append(PilotChange(now_s, "guided", False))
            self.pilot_has_it = False
        self._guided_at_entry = v.guided_heartbeats
        self._fly_mode_seen = False
        if phase is P.FLY:
            self.targets.flying()
        self.phase = phase
        self.entered_s = now_s
        self.history.append((now_s, phase))
        self._heartbeats_at_entry = self.view.heartbeats
        self._sent_s = -math.inf
        self._attempts = 0
        if phase is P.REQUEST_STREAMS:
            self.view.interval_acks = self.view.interval_accepted = 0
        if phase is P.TAKEOFF:
            self.view.takeoff_accepted = False

    def _completed(self, now_s: float) -> Event | None:
        """The event the current phase waits for, if the vehicle view shows it."""
        v, ph = self.view, self.phase
        if ph is not P.WAIT_HEARTBEAT and ph is not P.DONE and (
                v.heartbeat_s is None or now_s - v.heartbeat_s > HEARTBEAT_LOST_S):
            return E.LINK_LOST
        alt = v.relative_alt_m
        if ph is P.WAIT_HEARTBEAT:
            return E.HEARTBEAT if v.heartbeat_s is not None and (
                now_s - v.heartbeat_s <= HEARTBEAT_LOST_S) else None
        if ph is P.REQUEST_STREAMS:
            done = (v.interval_acks >= len(self.config.streams_hz)
                    or (self._attempts >= STREAM_ATTEMPTS and now_s - self._sent_s >= RETRY_S))
            return E.STREAMS_SET if done else None
        if ph is P.WAIT_HEALTH:
            agreed = self.fleet_agreed or v.armed or not self.config.await_fleet
            return E.HEALTHY if agreed and self._healthy(now_s) else None
        if ph is P.SET_PARAMS:
            return E.PARAMS_SET if not self._unset_params() else None
        if ph is P.SET_GUIDED:
            theirs = self.targets.theirs
            if self.pilot_has_it and v.armed and (v.heartbeat_mode != "guided" or theirs):
                return E.PILOT_MODE
            return E.GUIDED if v.mode == "guided" else None
        if ph is P.FLY:
            # away from guided, by a HEARTBEAT that is no stale one from before the switch:
            # guided heard since, or two heartbeats heard since
            fresh = (v.guided_heartbeats > self._guided_at_entry
                     or v.heartbeats - self._heartbeats_at_entry >= 2)
            fly = self.config.fly_mode
            self._fly_mode_seen |= v.heartbeat_mode == fly
            # guided is ours too until the fly mode is heard (the switch to it under way)
            ours = {fly} if self._fly_mode_seen else {"guided", fly}
            if fresh and v.heartbeat_mode not in ours:
                return E.PILOT_MODE
            return E.PILOT_TARGET if self.targets.foreign() else None
        if ph is P.PILOT:
            in_guided = v.heartbeat_mode in ("guided", self.config.fly_mode)
            return E.GUIDED if self.targets.handed_back(in_guided, v.heartbeats) else None
        if ph is P.ARM:
            return E.ARMED if v.armed else None
        if ph is P.TAKEOFF:
            at_alt = alt is not None and alt >= CLIMB_FRACTION * self.config.altitude_m
            return E.TAKEOFF_ACCEPTED if v.takeoff_accepted or (v.armed and at_alt) else None
        if ph is P.CLIMB:  # the table says which one this autopilot type waits for
            at_alt = alt is not None and alt >= CLIMB_FRACTION * self.config.altitude_m
            lifted = alt is not None and alt >= NAV_ALT_M and v.on_ground is not True
            for event, seen in ((E.AT_ALTITUDE, at_alt), (E.LIFTED_OFF, lifted)):
                if seen and (ph, event) in self.table:
                    return event
            return None
        if ph is P.LAND:
            if not v.armed:
                return E.DISARMED
            down = v.on_ground if v.on_ground is not None else (
                alt is not None and alt < LANDED_ALT_M)
            # down in the land mode: a vehicle that seems down but was lifting off (its
            # last ON_GROUND stale) refuses the disarm and would climb on in GUIDED
            return E.LANDED if down and v.mode == "land" else None
        if ph is P.DISARM:
            return E.DISARMED if not v.armed else None
        return None

    def _healthy(self, now_s: float) -> bool:
        v = self.view
        if v.relative_alt_m is None:
            return False  # no position estimate yet
        # an autopilot that refused every stream request sends what it sends: no wait
        refused = v.interval_acks > 0 and v.interval_accepted == 0
        waited = refused or v.heartbeats - self._heartbeats_at_entry >= HEALTH_GRACE_HEARTBEATS
        gps_ok = v.gps_fix >= GPS_FIX_3D if v.gps_fix is not None else waited
        sensors_ok = v.sensors_ok if v.sensors_ok is not None else waited
        return gps_ok and sensors_ok

    def _unset_params(self) -> list[ParamSet]:
        """The parameters not yet echoed with the value asked for."""
        heard = self.view.params
        return [ParamSet(name, value) for name, value in self.config.params
                if name not in heard
                or abs(heard[name] - value) > PARAM_TOLERANCE * max(1.0, abs(value))]

    def _commands(self, now_s: float) -> list[Command | ParamSet]:
        ph = self.phase
        if now_s - self._sent_s < RETRY_S:
            return []
        cmds: list[Command | ParamSet] = [*self._phase_commands(ph)]
        if ph is P.SET_PARAMS:
            cmds = [*self._unset_params()]
        if not cmds:
            return []
        if ph is P.REQUEST_STREAMS and self._attempts >= STREAM_ATTEMPTS:
            return []
        self._sent_s = now_s
        conf = min(self._attempts, 255)
        self._attempts += 1
        return [Command(c.command, c.params, conf) if isinstance(c, Command) else c
                for c in cmds]

    def _phase_commands(self, ph: Phase) -> list[Command]:
        cfg = self.config
        ap = cfg.autopilot
        if ph is P.REQUEST_STREAMS:
            return [Command(dialect.MAV_CMD_SET_MESSAGE_INTERVAL,
                            (float(msg_id), 1e6 / hz, 0, 0, 0, 0, 0))
                    for msg_id, hz in cfg.streams_hz]
        if ph is P.LAND and self.view.mode == "land":
            return []  # landing: nothing to repeat
        if ph is P.FLY:
            if cfg.fly_mode == "guided" or self._fly_mode_seen:
                return []
            m = ap.mode_request(cfg.fly_mode)  # off the ground: into the fly mode
            return [Command(dialect.MAV_CMD_DO_SET_MODE,
                            (m.base_mode, m.custom_mode, m.custom_submode, 0, 0, 0, 0))]
        if ph is P.SET_GUIDED or ph is P.LAND:
            m = ap.mode_request("guided" if ph is P.SET_GUIDED else "land")
            return [Command(dialect.MAV_CMD_DO_SET_MODE,
                            (m.base_mode, m.custom_mode, m.custom_submode, 0, 0, 0, 0))]
        if ph is P.ARM or ph is P.DISARM:
            return [Command(dialect.MAV_CMD_COMPONENT_ARM_DISARM,
                            (1.0 if ph is P.ARM else 0.0, 0, 0, 0, 0, 0, 0))]
        if ph is P.TAKEOFF:
            if ap.guided_after_takeoff:  # PX4: param7 is AMSL; lat/lon NaN: here
                home = self.view.home_amsl_m or 0.0
                return [Command(dialect.MAV_CMD_NAV_TAKEOFF,
                                (-1, 0, 0, math.nan, math.nan, math.nan,
                                 home + cfg.altitude_m))]
            # ArduCopter in GUIDED: param7 is the altitude above home
            return [Command(dialect.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, cfg.altitude_m))]
        return []
