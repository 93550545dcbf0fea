"""The simulated ArduCopter's MAVLink services, sans-IO: messages and time in, messages out.

`CopterService` wraps one `Vehicle` and answers what ground stations and
companions ask of ArduCopter SITL: HEARTBEAT and the telemetry streams, the
parameter protocol, the mission protocol (flown in AUTO: `fleettrack.sim.mission`),
COMMAND_LONG / COMMAND_INT for component 0 or 1 (every one acknowledged,
UNSUPPORTED for what it does not do), SET_MODE, TIMESYNC, position setpoints
(read as ArduCopter reads them: `fleettrack.sim.guided`), FOLLOW_TARGET for FOLLOW
(AP_Follow's reading: `fleettrack.sim.follow`), SYSTEM_TIME. Each link (peer) has
its own stream schedule (`fleettrack.sim.streams.LinkStreams`, changed by
SET_MESSAGE_INTERVAL, up to 50 Hz), and every message sent is built there
(`streams.BUILDERS`); the shell gives each link its own codec, so each has its own
sequence counter. Commands are dispatched through one table (`CopterService._commands`),
so a new command is one entry.

Time: `now_s` is the run's time. The vehicle's GPS time (SYSTEM_TIME's
`time_unix_usec`) is `RUN_EPOCH_UNIX_S` + the run's time, as a GPS receiver gives
it; its boot clock (every `time_boot_ms`, TIMESYNC's `tc1`) is `AutopilotClock`'s:
the run's time itself unless the simulator gives it an offset and a drift (a
crystal of its own).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from fleettrack.mavlink import codec as mc
from fleettrack.mavlink.geo import Home
from fleettrack.sim import guided
from fleettrack.sim import mission as auto
from fleettrack.sim.follow import FollowEstimate, FollowParams, read_fix
from fleettrack.sim.params import ParamError, ParamTable, copter_params
from fleettrack.sim.streams import (
    BUILDERS,
    DATA_STREAMS,
    DEFAULT_INTERVALS_S,
    AutopilotClock,
    LinkStreams,
    mission_current,
)
from fleettrack.sim.vehicle import MODE_RULES, CopterMode, Result, Vehicle, VehicleRefused

dialect = mc.dialect
Message = Any

FORCE_DISARM_MAGIC = 21196
"""ArduPilot's param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in the air."""

MAX_MISSION_ITEMS = 700

OWN_COMPONENTS = (0, dialect.MAV_COMP_ID_AUTOPILOT1)
"""A command's target_component this autopilot acts on: broadcast, or itself."""

SETPOINT_LEAD_MAX_S = 0.5
"""A setpoint stamped (time_boot_ms) at most this long before now is taken as meant
then (a lockstep companion's, a step late); any other stamp (a station's own boot
clock) as now, which is when ArduCopter starts flying a target."""



@dataclass
class _Upload:
    count: int
    mission_type: int
    items: list[Any]


class CopterService:
    def __init__(self, sysid: int, vehicle: Vehicle, home: Home,
                 params: ParamTable | None = None, clock: AutopilotClock | None = None):
        self.sysid = sysid
        self.clock = clock if clock is not None else AutopilotClock()
        self.vehicle = vehicle
        self.home = home
        self.params = params if params is not None else ParamTable(copter_params(sysid))
        self.mission: list[Any] = []
        self._upload: dict[Any, _Upload] = {}
        self.links: dict[Any, LinkStreams] = {}
        self.counters: dict[str, int] = {}
        # command -> handler(param1..param7, now_s) -> (result, messages to send after the ack)
        self._commands: dict[int, Callable[..., tuple[Result, list[Message]]]] = {
            dialect.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            dialect.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            dialect.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            dialect.MAV_CMD_NAV_LAND: lambda *a: self._to_mode(CopterMode.LAND),
            dialect.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda *a: self._to_mode(CopterMode.RTL),
            dialect.MAV_CMD_MISSION_START: lambda *a: self._to_mode(CopterMode.AUTO),
            dialect.MAV_CMD_DO_SET_MISSION_CURRENT: self._cmd_mission_current,
            dialect.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_interval,
            dialect.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_interval,
            dialect.MAV_CMD_REQUEST_MESSAGE: self._cmd_request,
            dialect.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                lambda *a: (Result.ACCEPTED, [self.build("AUTOPILOT_VERSION", a[-1])]),
            dialect.MAV_CMD_GET_HOME_POSITION:
                lambda *a: (Result.ACCEPTED, [self.build("HOME_POSITION", a[-1])]),
            dialect.MAV_CMD_DO_CHANGE_SPEED: self._cmd_speed,
            dialect.MAV_CMD_REQUEST_PROTOCOL_VERSION:
                lambda *a: (Result.ACCEPTED, [self.build("PROTOCOL_VERSION", a[-1])]),
        }
        self._link_now: Any = None
        if vehicle.follow is None:
            vehicle.follow = FollowEstimate(sysid)
        vehicle.follow.set_params(FollowParams.from_table(self.params.get))

    def _count(self, what: str) -> None:
        self.counters[what] = self.counters.get(what, 0) + 1

    # -- streams ---------------------------------------------------------------

    def link(self, key: Any) -> LinkStreams:
        """The link to peer `key`, opened on first use (SITL streams to whoever talks)."""
        s = self.links.get(key)
        if s is None:
            s = self.links[key] = LinkStreams()
        return s

    def due(self, key: Any, now_s: float, clock_s: float | None = None) -> list[Message]:
        """The stream messages due on link `key`, stamped at simulation time `now_s`.

        `clock_s` paces the schedule when it is not simulation time (a lockstep run at
        50x still streams to a ground station at wall rates); default `now_s`.
        """
        names = self.link(key).due(now_s if clock_s is None else clock_s)
        msgs = [self.build(name, now_s) for name in names]
        return [m for m in msgs if m is not None]  # None: not sent in this mode

    def statustexts(self) -> list[Message]:
        """The vehicle's news since last asked, as STATUSTEXT (sent on every link), and
        AUTO's progress: MISSION_CURRENT when the item changes, MISSION_ITEM_REACHED."""
        v = self.vehicle
        msgs, v.messages = v.messages, []
        events: list[tuple[str, int]] = []
        if v.auto is not None:
            msgs += v.auto.texts
            events, v.auto.texts, v.auto.events = v.auto.events, [], []
        out: list[Message] = [
            dialect.MAVLink_statustext_message(dialect.MAV_SEVERITY_INFO,
                                               text.encode("ascii", "replace")[:50])
            for text in msgs]
        for kind, seq in events:
            out.append(mission_current(self, 0.0) if kind == "current"
                       else dialect.MAVLink_mission_item_reached_message(seq))
        return out

    def build(self, name: str, now_s: float) -> Message:
        """Message `name` as this autopilot would send it now (None: not in this mode, as
        POSITION_TARGET_LOCAL_NED outside GUIDED); KeyError if not one it sends."""
        return BUILDERS[name](self, now_s)

    # -- receiving ---------------------------------------------------------------

    def handle(self, msg: Message, now_s: float, key: Any = None) -> list[Message]:
        """Act on one message from link `key`; the replies to send back on that link."""
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.sysid):
            return []
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            return []
        self._link_now = key
        return handler(self, msg, now_s)

    def _for_another_component(self, msg: Message) -> bool:
        if msg.target_component in OWN_COMPONENTS:
            return False
        self._count("command_other_component")
        return True

    def _on_command_long(self, msg: Message, now_s: float) -> list[Message]:
        if self._for_another_component(msg):
            return []
        if msg.command == dialect.MAV_CMD_DO_REPOSITION:
            # ArduPilot's convert_COMMAND_LONG_to_COMMAND_INT: lat/lon x 1e7, frame GLOBAL
            ok = math.isfinite(msg.param5) and math.isfinite(msg.param6)
            x, y = (round(msg.param5 * 1e7), round(msg.param6 * 1e7)) if ok else (2**31, 0)
            return self._reposition(msg, now_s, dialect.MAV_FRAME_GLOBAL, x, y, msg.param7)
        return self._command(msg, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                                msg.param5, msg.param6, msg.param7), now_s)

    def _on_command_int(self, msg: Message, now_s: float) -> list[Message]:
        if self._for_another_component(msg):
            return []
        if msg.command == dialect.MAV_CMD_DO_REPOSITION:
            return self._reposition(msg, now_s, msg.frame, msg.x, msg.y, msg.z)
        return self._command(msg, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                                float(msg.x), float(msg.y), msg.z), now_s)

    def _command(self, msg: Message, command: int, p: tuple[float, ...],
                 now_s: float) -> list[Message]:
        fn = self._commands.get(command)
        extra: list[Message] = []
        if fn is None:
            result = Result.UNSUPPORTED
        else:
            try:
                result, extra = fn(*p, now_s)
            except VehicleRefused as exc:
                result = exc.result
                self.vehicle.messages.append(exc.reason)
            except (ValueError, OverflowError):
                # NaN or infinity where the command reads a whole number (a mode, a
                # message id, the force-disarm magic): refused, as ArduPilot's
                # is_equal/int conversions refuse it
                result = Result.DENIED
                self._count("command_non_integer")
        self._count(f"command_{result.name.lower()}")
        ack = dialect.MAVLink_command_ack_message(command, int(result), 0, 0,
                                                  msg.get_srcSystem(), msg.get_srcComponent())
        return [ack, *extra, *self.statustexts()]

    def _reposition(self, msg: Message, now_s: float, frame: int, x: int, y: int,
                    z: float) -> list[Message]:
        """DO_REPOSITION in its frame (MAVSDK's goto_location: GLOBAL, AMSL altitude)."""
        v = self.vehicle
        read = guided.reposition(frame, msg.param2, int(x), int(y), float(z), v, self.home,
                                 v.mode is CopterMode.GUIDED, now_s)
        result = read.result
        if read.target is not None:
            try:
                if read.change_mode and v.mode is not CopterMode.GUIDED:
                    v.set_mode(CopterMode.GUIDED)
                result = Result.ACCEPTED if v.command_target(read.target) else Result.DENIED
            except VehicleRefused as exc:
                result = Result.FAILED
                v.messages.append(exc.reason)
        self._count(f"command_{result.name.lower()}")
        return [dialect.MAVLink_command_ack_message(msg.command, int(result), 0, 0,
                                                    msg.get_srcSystem(), msg.get_srcComponent()),
                *self.statustexts()]

    def _cmd_arm(self, p1: float, p2: float, *rest: float) -> tuple[Result, list[Message]]:
        if p1 >= 0.5:
            self.vehicle.arm()
        else:
            self.vehicle.disarm(force=int(p2) == FORCE_DISARM_MAGIC)
        return Result.ACCEPTED, []

    def _to_mode(self, mode: CopterMode) -> tuple[Result, list[Message]]:
        self.vehicle.set_mode(mode)
        return Result.ACCEPTED, []

    def _cmd_set_mode(self, p1: float, p2: float, *rest: float) -> tuple[Result, list[Message]]:
        if not int(p1) & dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Result.DENIED, []
        try:
            mode = CopterMode(int(p2))
        except ValueError:
            self.vehicle.messages.append(f"Mode change to {int(p2)} failed: unknown mode")
            return Result.FAILED, []
        return self._to_mode(mode)

    def _cmd_takeoff(self, *p: float) -> tuple[Result, list[Message]]:
        self.vehicle.takeoff(p[6])
        return Result.ACCEPTED, []

    def _cmd_speed(self, p1: float, p2: float, *rest: float) -> tuple[Result, list[Message]]:
        if not p2 > 0:
            return Result.DENIED, []
        self.params.set("WPNAV_SPEED", min(2000.0, p2 * 100))
        if self.vehicle.auto is not None:
            self.vehicle.auto.speed_mps = self.params.get("WPNAV_SPEED") / 100
        return Result.ACCEPTED, []

    def _name_of(self, msgid: int) -> str | None:
        cls = dialect.mavlink_map.get(int(msgid))
        return None if cls is None else cls.msgname

    def _cmd_interval(self, p1: float, p2: float, *rest: float) -> tuple[Result, list[Message]]:
        name = self._name_of(int(p1))
        if name is None or name not in BUILDERS or name == "AUTOPILOT_VERSION":
            return Result.DENIED, []
        now_s = rest[-1]
        if p2 == 0:  # the default
            self.link(self._link_now).set_interval(name, DEFAULT_INTERVALS_S.get(name), now_s)
        else:
            self.link(self._link_now).set_interval(name, p2 / 1e6 if p2 > 0 else None, now_s)
        return Result.ACCEPTED, []

    def _cmd_get_interval(self, p1: float, *rest: float) -> tuple[Result, list[Message]]:
        """MESSAGE_INTERVAL for this link, as ArduPilot: -1 when not streamed, 0 and
        FAILED for a message it does not know."""
        name = self._name_of(int(p1))
        if name is None or name not in BUILDERS:
            return Result.FAILED, [dialect.MAVLink_message_interval_message(int(p1), 0)]
        every = self.link(self._link_now).intervals_s.get(name)
        us = -1 if every is None else int(round(every * 1e6))
        return Result.ACCEPTED, [dialect.MAVLink_message_interval_message(int(p1), us)]

    def _cmd_request(self, p1: float, *rest: float) -> tuple[Result, list[Message]]:
        name = self._name_of(int(p1))
        if name is None or name not in BUILDERS:
            return Result.DENIED, []
        msg = self.build(name, rest[-1])
        return (Result.ACCEPTED, [msg]) if msg is not None else (Result.FAILED, [])

    def _on_data_stream(self, msg: Message, now_s: float) -> list[Message]:
        """The legacy REQUEST_DATA_STREAM (MAVProxy sends it): a group's rate, or stop."""
        groups = (DATA_STREAMS.values() if msg.req_stream_id == dialect.MAV_DATA_STREAM_ALL
                  else [DATA_STREAMS.get(msg.req_stream_id, ())])
        link = self.link(self._link_now)
        every = 1.0 / msg.req_message_rate if msg.start_stop and msg.req_message_rate else None
        for names in groups:
            for name in names:
                link.set_interval(name, every, now_s)
        return []

    def _on_timesync(self, msg: Message, now_s: float) -> list[Message]:
        """As ArduPilot: a request (tc1 0) is answered with tc1 = own time (ns since boot:
        its boot clock) and ts1 echoed; a reply to someone else's is not ours."""
        if msg.tc1 != 0:
            return []
        self._count("timesync")
        return [dialect.MAVLink_timesync_message(int(round(self.clock.boot_s(now_s) * 1e9)),
                                                 msg.ts1)]

    def _on_set_mode(self, msg: Message, now_s: float) -> list[Message]:
        try:
            result, _ = self._cmd_set_mode(float(msg.base_mode), float(msg.custom_mode))
        except VehicleRefused as exc:
            result = exc.result
        return [dialect.MAVLink_command_ack_message(dialect.MAVLINK_MSG_ID_SET_MODE, int(result),
                                                    0, 0, msg.get_srcSystem(),
                                                    msg.get_srcComponent()),
                *self.statustexts()]

    def _on_setpoint_local(self, msg: Message, now_s: float) -> list[Message]:
        return self._setpoint(guided.local_target(msg, self.vehicle, self._meant(msg, now_s)),
                              now_s)

    def _on_setpoint_global(self, msg: Message, now_s: float) -> list[Message]:
        return self._setpoint(guided.global_target(msg, self.vehicle, self.home,
                                                   self._meant(msg, now_s)), now_s)

    @staticmethod
    def _meant(msg: Message, now_s: float) -> float:
        stamp_s = msg.time_boot_ms / 1000.0
        return stamp_s if 0.0 <= now_s - stamp_s <= SETPOINT_LEAD_MAX_S else now_s

    def _setpoint(self, read: guided.Decoded, now_s: float) -> list[Message]:
        """SET_POSITION_TARGET_*: flown in GUIDED; one it cannot fly stops it there."""
        v = self.vehicle
        if not MODE_RULES[v.mode].setpoints:  # ArduCopter: not in a guided mode, ignored
            self._count("setpoint_ignored")
        elif read is None:
            self._count("setpoint_force_ignored")
        elif isinstance(read, guided.Stop):
            self._count("setpoint_refused")
            v.guided_stop(now_s)
        elif not v.command_target(read):
            self._count("setpoint_ignored")
        return []

    # parameters

    def _param_value(self, index: int) -> Message:
        name, value, ptype = self.params.entry(index)
        return dialect.MAVLink_param_value_message(name.encode("ascii"), value, int(ptype),
                                                   len(self.params), index)

    def _on_param_list(self, msg: Message, now_s: float) -> list[Message]:
        return [self._param_value(k) for k in range(len(self.params))]

    def _on_param_read(self, msg: Message, now_s: float) -> list[Message]:
        try:
            index = msg.param_index if msg.param_index >= 0 else self.params.index(
                _text(msg.param_id))
            return [self._param_value(index)]
        except (ParamError, IndexError):
            self._count("param_unknown")
            return []

    def _on_param_set(self, msg: Message, now_s: float) -> list[Message]:
        name = _text(msg.param_id)
        try:
            index = self.params.index(name)
        except ParamError:
            self._count("param_unknown")
            return []
        try:
            self.params.set(name, float(msg.param_value))
        except ParamError as exc:
            self.vehicle.messages.append(str(exc)[:50])
        self._apply_params()
        return [self._param_value(index), *self.statustexts()]

    def _apply_params(self) -> None:
        """The parameters the airframe flies by (cm and cm/s, as ArduCopter's)."""
        from dataclasses import replace
        p = self.params
        self.vehicle.limits = replace(
            self.vehicle.limits, rtl_alt_m=p.get("RTL_ALT") / 100,
            land_mps=p.get("LAND_SPEED") / 100, climb_mps=p.get("WPNAV_SPEED_UP") / 100,
            land_high_mps=p.get("WPNAV_SPEED_DN") / 100, guided_timeout_s=p.get("GUID_TIMEOUT"))
        if self.vehicle.follow is not None:
            self.vehicle.follow.set_params(FollowParams.from_table(p.get))

    def _on_follow_target(self, msg: Message, now_s: float) -> list[Message]:
        """FOLLOW_TARGET: a lead's fix for FOLLOW (AP_Follow's reading, `fleettrack.sim.follow`)."""
        f = self.vehicle.follow
        assert f is not None
        lat, lon = int(msg.lat), int(msg.lon)
        fix = None
        if (lat, lon) != (0, 0) and abs(lat) <= 900_000_000 and abs(lon) <= 1_800_000_000 \
                and math.isfinite(msg.alt):
            pos = self.home.to_enu(lat / 1e7, lon / 1e7, float(msg.alt))
            fix = read_fix(int(msg.est_capabilities), int(msg.timestamp), pos,
                           tuple(msg.vel), tuple(msg.acc), now_s)  # type: ignore[arg-type]
        self._count("follow_target" if f.on_fix(msg.get_srcSystem(), fix, now_s)
                    else "follow_target_ignored")
        return []

    # missions

    def _mission_ack(self, msg: Message, result: int, mission_type: int) -> Message:
        return dialect.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                   result, mission_type)

    def _on_mission_request_list(self, msg: Message, now_s: float) -> list[Message]:
        mt = msg.mission_type
        if mt != dialect.MAV_MISSION_TYPE_MISSION:
            return [dialect.MAVLink_mission_count_message(msg.get_srcSystem(),
                                                          msg.get_srcComponent(), 0, mt)]
        return [dialect.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                      len(self.mission), mt)]

    def _on_mission_request_int(self, msg: Message, now_s: float) -> list[Message]:
        if msg.mission_type != dialect.MAV_MISSION_TYPE_MISSION or not \
                0 <= msg.seq < len(self.mission):
            return [self._mission_ack(msg, dialect.MAV_MISSION_INVALID_SEQUENCE,
                                      msg.mission_type)]
        it = self.mission[msg.seq]
        return [dialect.MAVLink_mission_item_int_message(
            msg.get_srcSystem(), msg.get_srcComponent(), msg.seq, it.frame, it.command,
            0, it.autocontinue, it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z,
            msg.mission_type)]

    def _on_mission_count(self, msg: Message, now_s: float) -> list[Message]:
        mt = msg.mission_type
        if mt != dialect.MAV_MISSION_TYPE_MISSION:
            return [self._mission_ack(msg, dialect.MAV_MISSION_UNSUPPORTED, mt)]
        if msg.count > MAX_MISSION_ITEMS:
            return [self._mission_ack(msg, dialect.MAV_MISSION_NO_SPACE, mt)]
        if msg.count == 0:
            self._set_mission([])
            return [self._mission_ack(msg, dialect.MAV_MISSION_ACCEPTED, mt)]
        self._upload[self._link_now] = _Upload(msg.count, mt, [])
        return [dialect.MAVLink_mission_request_int_message(
            msg.get_srcSystem(), msg.get_srcComponent(), 0, mt)]

    def _on_mission_item_int(self, msg: Message, now_s: float) -> list[Message]:
        up = self._upload.get(self._link_now)
        if up is None:
            return [self._mission_ack(msg, dialect.MAV_MISSION_DENIED, msg.mission_type)]
        if msg.seq != len(up.items):
            return [dialect.MAVLink_mission_request_int_message(
                msg.get_srcSystem(), msg.get_srcComponent(), len(up.items), up.mission_type)]
        if msg.frame not in (dialect.MAV_FRAME_GLOBAL, dialect.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                             dialect.MAV_FRAME_GLOBAL_INT,
                             dialect.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, dialect.MAV_FRAME_MISSION):
            del self._upload[self._link_now]
            return [self._mission_ack(msg, dialect.MAV_MISSION_UNSUPPORTED_FRAME, up.mission_type)]
        up.items.append(msg)
        if len(up.items) < up.count:
            return [dialect.MAVLink_mission_request_int_message(
                msg.get_srcSystem(), msg.get_srcComponent(), len(up.items), up.mission_type)]
        self._set_mission(up.items)
        del self._upload[self._link_now]
        return [self._mission_ack(msg, dialect.MAV_MISSION_ACCEPTED, up.mission_type)]

    def _set_mission(self, items: list[Any]) -> None:
        """Store a mission, and what AUTO flies of it (in the vehicle's frame)."""
        self.mission = items
        v = self.vehicle
        v.auto = auto.AutoMission(
            [self._mission_item(it) for it in items],
            speed_mps=self.params.get("WPNAV_SPEED") / 100,
            radius_m=self.params.get("WPNAV_RADIUS") / 100) if items else None

    def _mission_item(self, it: Any) -> auto.Item:
        alt_frame = guided.ALT_FRAMES.get(int(it.frame))
        position = None
        if alt_frame is not None and it.command in auto.NAV_COMMANDS:
            # ArduCopter's loc_from_cmd: latitude/longitude 0 or altitude 0: the current one
            here = it.x == 0 and it.y == 0
            e, n, up = guided.global_point(self.home, self.vehicle, it.x, it.y, float(it.z),
                                           alt_frame) if not here else (0.0, 0.0, 0.0)
            if here:
                e = n = math.nan
                up = float(it.z) - self.home.alt_m if alt_frame == guided.Alt.AMSL else (
                    self.vehicle.home_m[2] + float(it.z))
            position = (e, n, math.nan if it.z == 0 else up)
        return auto.Item(int(it.seq), int(it.command), position, float(it.param1),
                         float(it.param2))

    def _cmd_mission_current(self, p1: float, *rest: float) -> tuple[Result, list[Message]]:
        a = self.vehicle.auto
        if a is None or not math.isfinite(p1) or not a.jump(int(p1), self.vehicle.position_m):
            return Result.DENIED, []
        return Result.ACCEPTED, []

    def _on_mission_set_current(self, msg: Message, now_s: float) -> list[Message]:
        """The mission protocol's jump: answered with MISSION_CURRENT (a bad seq: nothing,
        as ArduPilot, which only sends a STATUSTEXT)."""
        a = self.vehicle.auto
        if a is None or not a.jump(int(msg.seq), self.vehicle.position_m):
            self.vehicle.messages.append(f"Mission seq {msg.seq} invalid")
        return self.statustexts()

    def _on_mission_clear(self, msg: Message, now_s: float) -> list[Message]:
        if msg.mission_type == dialect.MAV_MISSION_TYPE_MISSION:
            self._set_mission([])
            return [self._mission_ack(msg, dialect.MAV_MISSION_ACCEPTED, msg.mission_type)]
        return [self._mission_ack(msg, dialect.MAV_MISSION_UNSUPPORTED, msg.mission_type)]

    def _on_ftp(self, msg: Message, now_s: float) -> list[Message]:
        """MAVLink FTP is not served: NAK every request (FileNotFound), so tools fall back."""
        req = bytes(msg.payload)
        if len(req) < 12:
            return []
        seq = (int.from_bytes(req[0:2], "little") + 1) % 65536
        payload = (seq.to_bytes(2, "little") + req[2:3] + bytes([129, 1, req[3], 0, 0])
                   + req[8:12] + bytes([10]))
        payload += bytes(251 - len(payload))
        return [dialect.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(),
                                                               msg.get_srcComponent(),
                                                               list(payload))]

    _handlers: dict[str, Callable[[CopterService, Message, float], list[Message]]] = {
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "SET_MODE": _on_set_mode,
        "TIMESYNC": _on_timesync,
        "REQUEST_DATA_STREAM": _on_data_stream,
        "SET_POSITION_TARGET_LOCAL_NED": _on_setpoint_local,
        "SET_POSITION_TARGET_GLOBAL_INT": _on_setpoint_global,
        "PARAM_REQUEST_LIST": _on_param_list,
        "PARAM_REQUEST_READ": _on_param_read,
        "PARAM_SET": _on_param_set,
        "FOLLOW_TARGET": _on_follow_target,
        "MISSION_REQUEST_LIST": _on_mission_request_list,
        "MISSION_REQUEST_INT": _on_mission_request_int,
        "MISSION_REQUEST": _on_mission_request_int,
        "MISSION_COUNT": _on_mission_count,
        "MISSION_ITEM_INT": _on_mission_item_int,
        "MISSION_CLEAR_ALL": _on_mission_clear,
        "MISSION_SET_CURRENT": _on_mission_set_current,
        "FILE_TRANSFER_PROTOCOL": _on_ftp,
    }


def _text(value: Any) -> str:
    if isinstance(value, bytes | bytearray):
        value = value.decode("ascii", "replace")
    return str(value).rstrip("\0")
