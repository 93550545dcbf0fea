"""What the simulated ArduCopter sends: each link's stream schedule, its boot clock, and
every message it builds (for a stream, on request, in a reply). Pure.

`BUILDERS` names each message `CopterService.build` can make, from the service's vehicle,
home, parameters, mission and clock; a builder may give None (not sent in the vehicle's
mode: POSITION_TARGET_LOCAL_NED outside GUIDED). `LinkStreams` is one link's schedule,
changed by SET_MESSAGE_INTERVAL and REQUEST_DATA_STREAM, up to 50 Hz.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from fleettrack.core.timebase import RUN_EPOCH_UNIX_S
from fleettrack.mavlink import codec as mc
from fleettrack.sim import guided
from fleettrack.sim.vehicle import MODE_RULES, CopterMode

if TYPE_CHECKING:
    from fleettrack.sim.autopilot import CopterService

dialect = mc.dialect
Message = Any

DEFAULT_INTERVALS_S: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 0.5,
    "GPS_RAW_INT": 0.5,
    "GLOBAL_POSITION_INT": 0.25,
    "LOCAL_POSITION_NED": 0.25,
    "ATTITUDE": 0.25,
    "VFR_HUD": 0.25,
    "EXTENDED_SYS_STATE": 1.0,
    "BATTERY_STATUS": 1.0,
    "HOME_POSITION": 5.0,
    "MISSION_CURRENT": 0.5,
}
"""What a SITL streams to a new link (its SRn_ defaults, roughly), seconds between messages."""

CAPABILITIES = (dialect.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | dialect.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | dialect.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | dialect.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | dialect.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                | dialect.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | dialect.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)

_SENSORS = (dialect.MAV_SYS_STATUS_SENSOR_3D_GYRO | dialect.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | dialect.MAV_SYS_STATUS_SENSOR_3D_MAG | dialect.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | dialect.MAV_SYS_STATUS_SENSOR_GPS | dialect.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | dialect.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | dialect.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | dialect.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | dialect.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | dialect.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | dialect.MAV_SYS_STATUS_AHRS
            | dialect.MAV_SYS_STATUS_SENSOR_BATTERY | dialect.MAV_SYS_STATUS_PREARM_CHECK)

_POSITION_MODES = {mode for mode, rule in MODE_RULES.items() if rule.needs_position}
"""HEARTBEAT's GUIDED_ENABLED flag: ArduCopter sets it in the modes that navigate."""


DATA_STREAMS: dict[int, tuple[str, ...]] = {
    dialect.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT", "EXTENDED_SYS_STATE",
                                              "BATTERY_STATUS", "MISSION_CURRENT"),
    dialect.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    dialect.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    dialect.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
}
"""REQUEST_DATA_STREAM's legacy groups (ArduPilot's SRn_ groups) -> the messages they hold."""


MIN_INTERVAL_S = 0.02
"""The fastest stream: 50 Hz."""


@dataclass
class LinkStreams:
    """One link's stream schedule: message name -> (interval s, next due s)."""

    intervals_s: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_INTERVALS_S))
    due_s: dict[str, float] = field(default_factory=dict)

    def set_interval(self, name: str, interval_s: float | None, now_s: float) -> None:
        """None or <= 0: stop the stream. At most 50 Hz (ArduPilot's SRn_ range)."""
        if interval_s is None or interval_s <= 0:
            self.intervals_s.pop(name, None)
            self.due_s.pop(name, None)
        else:
            self.intervals_s[name] = max(MIN_INTERVAL_S, interval_s)
            self.due_s[name] = now_s

    def due(self, now_s: float) -> list[str]:
        out = []
        for name, every in self.intervals_s.items():
            t = self.due_s.get(name, now_s)
            if now_s + 1e-9 >= t:
                out.append(name)
                # keep the phase; after a long gap, start again from now
                self.due_s[name] = t + every if t + every > now_s else now_s + every
        return out


@dataclass(frozen=True)
class AutopilotClock:
    """The autopilot's boot clock against the run's time t: offset + (1 + drift) t, after
    booting `booted_s` before the run. The default is the run's time itself (a lockstep
    companion steps on its `time_boot_ms`)."""

    offset_s: float = 0.0
    drift_ppm: float = 0.0
    booted_s: float = 0.0

    def boot_s(self, t_s: float) -> float:
        return max(0.0, self.booted_s + self.offset_s + (1.0 + self.drift_ppm * 1e-6) * t_s)

    def boot_ms(self, t_s: float) -> int:
        return int(round(self.boot_s(t_s) * 1000)) & 0xFFFFFFFF

    @property
    def faulty(self) -> bool:
        return self.offset_s != 0.0 or self.drift_ppm != 0.0


FAULTY_CLOCK_BOOTED_S = 1.0
"""An autopilot given a clock fault booted this long before the run (then its offset)."""


def base_mode(srv: CopterService) -> int:
    """HEARTBEAT's base_mode, as ArduCopter's."""
    v = srv.vehicle
    base = (dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | dialect.MAV_MODE_FLAG_STABILIZE_ENABLED
            | dialect.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
    if v.mode in _POSITION_MODES:
        base |= dialect.MAV_MODE_FLAG_GUIDED_ENABLED
    if v.armed:
        base |= dialect.MAV_MODE_FLAG_SAFETY_ARMED
    return base


def _heartbeat(srv: CopterService, now_s: float) -> Message:
    v = srv.vehicle
    state = dialect.MAV_STATE_ACTIVE if v.armed else dialect.MAV_STATE_STANDBY
    return dialect.MAVLink_heartbeat_message(
        dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, base_mode(srv),
        int(v.mode), state, 3)

def _lla(srv: CopterService) -> tuple[float, float, float]:
    e, n, u = srv.vehicle.position_m
    return srv.home.from_enu(e, n, u)

def _global_position(srv: CopterService, now_s: float) -> Message:
    (e, n, u), (ve, vn, vu) = srv.vehicle.position_m, srv.vehicle.velocity_mps
    lat, lon, alt = srv.home.from_enu(e, n, u)
    return mc.global_position_int_msg(srv.clock.boot_s(now_s), lat, lon, alt,
                                      relative_alt_m=u,
                                      vel_ned_mps=(vn, ve, -vu),
                                      hdg_deg=math.degrees(srv.vehicle.yaw_rad) % 360)

def _local_position(srv: CopterService, now_s: float) -> Message:
    (e, n, u), (ve, vn, vu) = srv.vehicle.position_m, srv.vehicle.velocity_mps
    return dialect.MAVLink_local_position_ned_message(srv.clock.boot_ms(now_s), n, e, -u,
                                                      vn, ve, -vu)

def _gps_raw(srv: CopterService, now_s: float) -> Message:
    lat, lon, alt = _lla(srv)
    ve, vn, _ = srv.vehicle.velocity_mps
    ok = srv.vehicle.gps_ok
    cog = int(math.degrees(math.atan2(ve, vn)) % 360 * 100)
    return dialect.MAVLink_gps_raw_int_message(
        int(srv.clock.boot_s(now_s) * 1e6), 3 if ok else 1, int(round(lat * 1e7)),
        int(round(lon * 1e7)),
        int(round(alt * 1000)), 121, 200, int(math.hypot(ve, vn) * 100), cog,
        10 if ok else 0)

def _attitude(srv: CopterService, now_s: float) -> Message:
    return dialect.MAVLink_attitude_message(srv.clock.boot_ms(now_s), 0.0, 0.0,
                                            _yaw_pm_pi(srv), 0.0, 0.0, 0.0)

def _yaw_pm_pi(srv: CopterService) -> float:
    return math.atan2(math.sin(srv.vehicle.yaw_rad), math.cos(srv.vehicle.yaw_rad))

def _vfr_hud(srv: CopterService, now_s: float) -> Message:
    ve, vn, vu = srv.vehicle.velocity_mps
    _, _, alt = _lla(srv)
    gs = math.hypot(ve, vn)
    throttle = 0 if not srv.vehicle.armed else (15 if srv.vehicle.position_m[2] <= 0 else 50)
    heading = int(math.degrees(srv.vehicle.yaw_rad)) % 360
    return dialect.MAVLink_vfr_hud_message(gs, gs, heading, throttle, alt, vu)

def _home_position(srv: CopterService, now_s: float) -> Message:
    e, n, u = srv.vehicle.home_m
    lat, lon, alt = srv.home.from_enu(e, n, u)
    return dialect.MAVLink_home_position_message(
        int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), n, e, -u,
        [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(srv.clock.boot_s(now_s) * 1e6))

def mission_current(srv: CopterService, now_s: float) -> Message:
    """ArduPilot's: the current item, the items but home, and AUTO's state."""
    a = srv.vehicle.auto
    if a is None:
        return dialect.MAVLink_mission_current_message(
            0, 65535, dialect.MISSION_STATE_NO_MISSION, 0)
    flying = srv.vehicle.mode is CopterMode.AUTO
    state = (dialect.MISSION_STATE_COMPLETE if a.finished
             else dialect.MISSION_STATE_ACTIVE if flying
             else dialect.MISSION_STATE_NOT_STARTED if a.current == 0
             else dialect.MISSION_STATE_PAUSED)
    return dialect.MAVLink_mission_current_message(  # mission_mode 1: in AUTO, 2: not
        min(a.current, len(a.items) - 1), len(a.items) - 1, state, 1 if flying else 2)

def _extended_sys_state(srv: CopterService, now_s: float) -> Message:
    return dialect.MAVLink_extended_sys_state_message(0, srv.vehicle.landed_state)

def _battery_volts(srv: CopterService) -> float:
    return 4 * (3.5 + 0.7 * srv.vehicle.battery)  # a 4-cell pack, 14.0..16.8 V

def _battery_status(srv: CopterService, now_s: float) -> Message:
    cell_mv = int(_battery_volts(srv) * 250)
    current_ca = 1500 if srv.vehicle.armed else 50
    used_mah = int((1.0 - srv.vehicle.battery) * srv.params.get("BATT_CAPACITY"))
    return dialect.MAVLink_battery_status_message(
        0, dialect.MAV_BATTERY_FUNCTION_ALL, dialect.MAV_BATTERY_TYPE_LIPO, 32767,
        [cell_mv] * 4 + [65535] * 6, current_ca, used_mah, -1,
        int(round(srv.vehicle.battery * 100)))

def _sys_status(srv: CopterService, now_s: float) -> Message:
    health = _SENSORS if srv.vehicle.gps_ok else _SENSORS & ~dialect.MAV_SYS_STATUS_SENSOR_GPS
    health |= dialect.MAV_SYS_STATUS_GEOFENCE  # healthy: not breached (as ArduPilot)
    return dialect.MAVLink_sys_status_message(
        _SENSORS, _SENSORS, health, 120, int(_battery_volts(srv) * 1000),
        1500 if srv.vehicle.armed else 50, int(round(srv.vehicle.battery * 100)),
        0, 0, 0, 0, 0, 0)

def _system_time(srv: CopterService, now_s: float) -> Message:
    """As ArduPilot's send_system_time: its UTC (GPS) time and its boot clock, read at
    the same instant."""
    return dialect.MAVLink_system_time_message(
        int(round((RUN_EPOCH_UNIX_S + now_s) * 1e6)), srv.clock.boot_ms(now_s))

def _autopilot_version(srv: CopterService, now_s: float) -> Message:
    version = (4 << 24) | (5 << 16) | (7 << 8) | 255  # 4.5.7, official
    return dialect.MAVLink_autopilot_version_message(
        CAPABILITIES, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5741,
        srv.sysid)

def _protocol_version(srv: CopterService, now_s: float) -> Message:
    """MAVLink 2 spoken, 1 and 2 understood; no git hashes to give (zeros)."""
    return dialect.MAVLink_protocol_version_message(200, 100, 200, [0] * 8, [0] * 8)

def _position_target(srv: CopterService, now_s: float) -> Message:
    return guided.target_report(srv.vehicle, srv.clock.boot_ms(now_s))

BUILDERS: dict[str, Callable[[CopterService, float], Message]] = {
    "HEARTBEAT": _heartbeat,
    "SYS_STATUS": _sys_status,
    "GPS_RAW_INT": _gps_raw,
    "GLOBAL_POSITION_INT": _global_position,
    "LOCAL_POSITION_NED": _local_position,
    "ATTITUDE": _attitude,
    "VFR_HUD": _vfr_hud,
    "HOME_POSITION": _home_position,
    "EXTENDED_SYS_STATE": _extended_sys_state,
    "MISSION_CURRENT": mission_current,
    "BATTERY_STATUS": _battery_status,
    "AUTOPILOT_VERSION": _autopilot_version,
    "SYSTEM_TIME": _system_time,
    "POSITION_TARGET_LOCAL_NED": _position_target,  # None outside GUIDED
    "PROTOCOL_VERSION": _protocol_version,
}

