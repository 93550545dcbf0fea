"""The simulated ArduCopter read as an app written for SITL reads it, without sockets:
type masks and frames of SET_POSITION_TARGET_* and DO_REPOSITION (ArduCopter's
GCS_Mavlink.cpp and mode_guided.cpp), BRAKE / POSHOLD / ALT_HOLD, and the ground
services (TIMESYNC, the message-interval query, commands for its own component only)."""

from __future__ import annotations

import math

import pytest

from fleettrack.mavlink import codec as mc
from fleettrack.mavlink.geo import Home
from fleettrack.sim import guided
from fleettrack.sim.autopilot import CopterService
from fleettrack.sim.vehicle import CopterMode, GuidedTarget, Phase, Vehicle, VehicleRefused

d = mc.dialect
HOME = Home(47.397742, 8.545594, 488.0)
DT = 0.05

VEL_ONLY = 0b110111000111  # 3527: velocity, no yaw, no yaw rate (MAVSDK offboard, MAVROS)
POS_ONLY = 0b110111111000
POS_VEL = 0b110111000000
POS_ACC = 0b110000111000  # position and acceleration: not a combination ArduCopter flies
ACC_ONLY = 0b110000111111
POS_YAW = 0b100111111000


def _flying_service(alt_m: float = 10.0) -> tuple[CopterService, float]:
    """A plain autopilot armed in GUIDED and taken off to alt_m, as an app does it."""
    srv = CopterService(1, Vehicle((0.0, 0.0, 0.0)), HOME)
    for command, p in ((d.MAV_CMD_DO_SET_MODE, (1.0, 4.0)),
                       (d.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,)),
                       (d.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, alt_m))):
        assert _cmd(srv, command, *p)[0].result == d.MAV_RESULT_ACCEPTED
    t = 0.0
    while srv.vehicle.phase is Phase.TAKEOFF:
        t = _fly(srv, 0.5, t)
    assert abs(srv.vehicle.position_m[2] - alt_m) < 0.2
    return srv, t


def _fly(srv: CopterService, seconds: float, t: float, every: object = None) -> float:
    """Fly for `seconds`; `every(t)` (a message or None) is handled every 0.1 s."""
    for k in range(int(round(seconds / DT))):
        if every is not None and k % 2 == 0:
            msg = every(t)  # type: ignore[operator]
            if msg is not None:
                srv.handle(msg, t, "gcs")
        t += DT
        srv.vehicle.step(DT, t)
    return t


def _cmd(srv: CopterService, command: int, *p: float, t: float = 0.0,
         component: int = 1) -> list:
    p = tuple(p) + (0.0,) * (7 - len(p))
    msg = d.MAVLink_command_long_message(1, component, command, 0, *p)
    msg._header.srcSystem, msg._header.srcComponent = 245, 190
    return srv.handle(msg, t, "gcs")


def _local(mask: int, frame: int = d.MAV_FRAME_LOCAL_NED, pos=(0.0, 0.0, 0.0),
           vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), yaw: float = 0.0,
           yaw_rate: float = 0.0, t_ms: int = 0):
    return d.MAVLink_set_position_target_local_ned_message(t_ms, 1, 1, frame, mask, *pos, *vel,
                                                           *acc, yaw, yaw_rate)


def _global(mask: int, frame: int, lat: float, lon: float, alt: float, vel=(0.0, 0.0, 0.0)):
    return d.MAVLink_set_position_target_global_int_message(
        0, 1, 1, frame, mask, round(lat * 1e7), round(lon * 1e7), alt, *vel, 0, 0, 0, 0, 0)


def _reposition(frame: int, lat: float, lon: float, alt: float, flags: int = 1):
    return d.MAVLink_command_int_message(1, 1, frame, d.MAV_CMD_DO_REPOSITION, 0, 0,
                                         -1.0, float(flags), 0.0, math.nan,
                                         round(lat * 1e7), round(lon * 1e7), alt)


def _speed(v: Vehicle) -> float:
    return math.hypot(v.velocity_mps[0], v.velocity_mps[1])


# -- type masks --------------------------------------------------------------------

def test_a_velocity_only_setpoint_flies_at_that_velocity_and_holds_the_altitude():
    srv, t = _flying_service(10.0)
    v = srv.vehicle
    v.position_m = (0.0, -30.0, 10.0)  # not at the origin: a position loop would show
    lowest = highest = v.position_m[2]
    for _ in range(8):
        t = _fly(srv, 1.0, t, every=lambda t: _local(VEL_ONLY, vel=(2.0, 0.0, 0.0)))
        lowest, highest = min(lowest, v.position_m[2]), max(highest, v.position_m[2])
    vn, ve = v.velocity_mps[1], v.velocity_mps[0]
    assert abs(vn - 2.0) <= 0.2 and abs(ve) < 0.05
    assert v.position_m[1] > -30.0 + 12.0  # north all along, never to the origin
    assert abs(v.position_m[0]) < 0.1
    assert lowest >= 9.0 and highest <= 11.0


def test_a_velocity_expires_after_guid_timeout_and_the_vehicle_stops():
    srv, t = _flying_service(10.0)
    srv.handle(_local(VEL_ONLY, vel=(0.0, 3.0, 0.0)), t, "gcs")
    t = _fly(srv, 2.5, t)
    assert _speed(srv.vehicle) > 2.5  # still flying it, 2.5 s after the last one
    t = _fly(srv, 3.0, t)
    assert _speed(srv.vehicle) < 0.1  # GUID_TIMEOUT 3 s: velocity target zeroed


def test_position_only_position_velocity_and_climb_rate():
    srv, t = _flying_service(10.0)
    srv.handle(_local(POS_ONLY, pos=(40.0, -20.0, -15.0)), t, "gcs")
    t = _fly(srv, 25.0, t)
    e, n, u = srv.vehicle.position_m
    assert abs(n - 40.0) < 0.5 and abs(e + 20.0) < 0.5 and abs(u - 15.0) < 0.2
    # velocity only, climbing at 1 m/s: up, not to some altitude
    t = _fly(srv, 3.0, t, every=lambda t: _local(VEL_ONLY, vel=(0.0, 0.0, -1.0)))
    assert 17.0 < srv.vehicle.position_m[2] < 18.5
    assert abs(srv.vehicle.velocity_mps[2] - 1.0) < 0.05


def test_an_acceleration_alone_accelerates_and_position_with_acceleration_stops_it():
    srv, t = _flying_service(10.0)
    t = _fly(srv, 2.0, t, every=lambda t: _local(ACC_ONLY, acc=(1.0, 0.0, 0.0)))
    assert 1.6 < srv.vehicle.velocity_mps[1] < 2.4  # 1 m/s^2 north for 2 s
    srv.handle(_local(POS_ACC, pos=(100.0, 0.0, -10.0), acc=(1.0, 0.0, 0.0)), t, "gcs")
    assert srv.counters["setpoint_refused"] == 1
    t = _fly(srv, 8.0, t)
    assert _speed(srv.vehicle) < 0.1 and srv.vehicle.position_m[1] < 10.0  # stopped, held
    assert srv.vehicle.mode is CopterMode.GUIDED


def test_a_force_setpoint_is_ignored_and_an_unknown_frame_stops():
    srv, t = _flying_service(10.0)
    t = _fly(srv, 2.0, t, every=lambda t: _local(VEL_ONLY, vel=(3.0, 0.0, 0.0)))
    srv.handle(_local(ACC_ONLY | guided.FORCE_SET, acc=(5.0, 0.0, 0.0)), t, "gcs")
    assert srv.counters["setpoint_force_ignored"] == 1
    assert srv.vehicle.setpoint is not None and srv.vehicle.setpoint.velocity_mps is not None
    srv.handle(_local(VEL_ONLY, frame=d.MAV_FRAME_GLOBAL, vel=(3.0, 0.0, 0.0)), t, "gcs")
    assert srv.counters["setpoint_refused"] == 1
    _fly(srv, 6.0, t)
    assert _speed(srv.vehicle) < 0.1


def test_setpoints_outside_guided_are_ignored():
    srv, t = _flying_service(10.0)
    _cmd(srv, d.MAV_CMD_DO_SET_MODE, 1, CopterMode.LOITER)
    srv.handle(_local(VEL_ONLY, vel=(3.0, 0.0, 0.0)), t, "gcs")
    _fly(srv, 3.0, t)
    assert _speed(srv.vehicle) < 0.1 and srv.counters["setpoint_ignored"] == 1


# -- frames --------------------------------------------------------------------------

def _fly_east(srv: CopterService, t: float) -> float:
    """Fly east for a while, then stop: the heading stays east (90 degrees)."""
    t = _fly(srv, 4.0, t, every=lambda t: _local(VEL_ONLY, vel=(0.0, 3.0, 0.0)))
    t = _fly(srv, 4.0, t, every=lambda t: _local(VEL_ONLY))
    assert abs(math.degrees(srv.vehicle.yaw_rad) - 90.0) < 1.0
    return t


def test_body_offset_ned_moves_along_the_heading():
    srv, t = _flying_service(10.0)
    t = _fly_east(srv, t)
    e0, n0, u0 = srv.vehicle.position_m
    srv.handle(_local(POS_ONLY, frame=d.MAV_FRAME_BODY_OFFSET_NED, pos=(20.0, 0.0, -2.0)),
               t, "gcs")
    _fly(srv, 20.0, t)
    e, n, u = srv.vehicle.position_m
    assert abs(e - (e0 + 20.0)) < 0.5 and abs(n - n0) < 0.5 and abs(u - (u0 + 2.0)) < 0.2


def test_body_ned_velocity_turns_with_the_heading_and_local_offset_does_not():
    srv, t = _flying_service(10.0)
    t = _fly_east(srv, t)
    # to the right: south; a yaw rate of 0 holds the heading (without it ArduCopter turns
    # to face the velocity, and a body-frame velocity turns with it)
    hold_heading = VEL_ONLY & ~guided.YAW_RATE_IGNORE
    t = _fly(srv, 3.0, t, every=lambda t: _local(hold_heading, frame=d.MAV_FRAME_BODY_NED,
                                               vel=(0.0, 2.0, 0.0)))
    assert abs(srv.vehicle.velocity_mps[1] + 2.0) < 0.2 and abs(srv.vehicle.velocity_mps[0]) < 0.2
    t = _fly(srv, 3.0, t, every=lambda t: _local(VEL_ONLY))
    e0, n0, _ = srv.vehicle.position_m
    srv.handle(_local(POS_ONLY, frame=d.MAV_FRAME_LOCAL_OFFSET_NED, pos=(10.0, 0.0, 0.0)),
               t, "gcs")
    _fly(srv, 15.0, t)
    e, n, _ = srv.vehicle.position_m
    assert abs(n - (n0 + 10.0)) < 0.5 and abs(e - e0) < 0.5


def test_a_yaw_target_turns_the_vehicle():
    srv, t = _flying_service(10.0)
    srv.handle(_local(POS_YAW, pos=(0.0, 0.0, -10.0), yaw=math.radians(135.0)), t, "gcs")
    _fly(srv, 3.0, t)
    assert abs(math.degrees(srv.vehicle.yaw_rad) - 135.0) < 1.0


def test_a_yaw_rate_turns_the_vehicle_until_it_expires():
    srv, t = _flying_service(10.0)
    rate_only = POS_ONLY & ~guided.YAW_RATE_IGNORE
    srv.handle(_local(rate_only, pos=(0.0, 0.0, -10.0), yaw_rate=math.radians(20.0)), t, "gcs")
    t = _fly(srv, 2.0, t)
    assert abs(math.degrees(srv.vehicle.yaw_rad) - 40.0) < 1.5
    _fly(srv, 4.0, t)
    assert abs(math.degrees(srv.vehicle.yaw_rad) - 60.0) < 1.5  # held after GUID_TIMEOUT


def test_do_reposition_in_frame_global_reads_the_altitude_above_mean_sea_level():
    # MAVSDK's goto_location: COMMAND_INT, frame GLOBAL, z above mean sea level
    srv, t = _flying_service(10.0)
    lat, lon, _ = HOME.from_enu(30.0, 40.0, 0.0)
    ack = srv.handle(_reposition(d.MAV_FRAME_GLOBAL, lat, lon, HOME.alt_m + 15.0), t, "gcs")[0]
    assert ack.command == d.MAV_CMD_DO_REPOSITION and ack.result == d.MAV_RESULT_ACCEPTED
    _fly(srv, 30.0, t)
    e, n, u = srv.vehicle.position_m
    assert abs(u - 15.0) <= 1.0 and abs(e - 30.0) < 1.0 and abs(n - 40.0) < 1.0


@pytest.mark.parametrize("frame", [d.MAV_FRAME_GLOBAL_RELATIVE_ALT, d.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                                   d.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                   d.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT])
def test_do_reposition_relative_and_terrain_altitudes_are_above_home(frame):
    srv, t = _flying_service(10.0)
    lat, lon, _ = HOME.from_enu(-20.0, 10.0, 0.0)
    assert srv.handle(_reposition(frame, lat, lon, 6.0), t, "gcs")[0].result == 0
    _fly(srv, 30.0, t)
    assert abs(srv.vehicle.position_m[2] - 6.0) < 0.2


def test_do_reposition_as_command_long_is_read_in_frame_global():
    srv, t = _flying_service(10.0)
    lat, lon, _ = HOME.from_enu(-25.0, 15.0, 0.0)
    out = _cmd(srv, d.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, lat, lon, HOME.alt_m + 8.0, t=t)
    assert out[0].result == d.MAV_RESULT_ACCEPTED
    _fly(srv, 30.0, t)
    e, n, u = srv.vehicle.position_m
    assert abs(u - 8.0) < 0.2 and abs(e + 25.0) < 1.0 and abs(n - 15.0) < 1.0  # float32: ~1 m
    bad = _cmd(srv, d.MAV_CMD_DO_REPOSITION, -1, 1, 0, 0, math.nan, lon, 500.0, t=t)
    assert bad[0].result == d.MAV_RESULT_DENIED


def test_do_reposition_refusals_and_the_mode_change_flag():
    srv, t = _flying_service(10.0)
    _cmd(srv, d.MAV_CMD_DO_SET_MODE, 1, CopterMode.LOITER)
    lat, lon, _ = HOME.from_enu(30.0, 0.0, 0.0)
    no_flag = _reposition(d.MAV_FRAME_GLOBAL, lat, lon, HOME.alt_m + 10.0, flags=0)
    assert srv.handle(no_flag, t, "gcs")[0].result == d.MAV_RESULT_DENIED
    assert srv.vehicle.mode is CopterMode.LOITER
    ok = srv.handle(_reposition(d.MAV_FRAME_GLOBAL, lat, lon, HOME.alt_m + 10.0), t, "gcs")[0]
    assert ok.result == d.MAV_RESULT_ACCEPTED and srv.vehicle.mode is CopterMode.GUIDED
    for bad in (_reposition(d.MAV_FRAME_LOCAL_NED, lat, lon, 10.0),
                _reposition(d.MAV_FRAME_GLOBAL_RELATIVE_ALT, lat, lon, 0.0),  # "here": sanitized
                _reposition(d.MAV_FRAME_GLOBAL, 0.0, 0.0, 500.0)):
        assert srv.handle(bad, t, "gcs")[0].result == d.MAV_RESULT_DENIED


def test_set_position_target_global_int_in_each_altitude_frame():
    for frame, alt in ((d.MAV_FRAME_GLOBAL_INT, HOME.alt_m + 12.0),
                       (d.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 12.0),
                       (d.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, 12.0)):
        srv, t = _flying_service(10.0)
        lat, lon, _ = HOME.from_enu(25.0, -15.0, 0.0)
        srv.handle(_global(POS_ONLY, frame, lat, lon, alt), t, "gcs")
        _fly(srv, 25.0, t)
        e, n, u = srv.vehicle.position_m
        assert abs(u - 12.0) < 0.2 and abs(e - 25.0) < 0.5 and abs(n + 15.0) < 0.5, frame
    # position and velocity above terrain: ArduCopter's posvel controller refuses it
    srv, t = _flying_service(10.0)
    srv.handle(_global(POS_VEL, d.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, lat, lon, 12.0), t, "gcs")
    assert srv.counters["setpoint_refused"] == 1
    # velocity only in a global message: north-east-down, never turned
    t = _fly(srv, 4.0, t, every=lambda t: _global(VEL_ONLY, d.MAV_FRAME_GLOBAL_INT, 0, 0, 0,
                                                 vel=(0.0, -2.0, 0.0)))
    assert abs(srv.vehicle.velocity_mps[0] + 2.0) < 0.2


def test_the_decoders_refuse_non_finite_values():
    v = Vehicle.flying((0.0, 0.0, 10.0))
    read = guided.local_target(_local(VEL_ONLY, vel=(math.nan, 0.0, 0.0)), v, 0.0)
    assert isinstance(read, guided.Stop) and "finite" in read.reason
    with pytest.raises(ValueError, match="finite"):
        GuidedTarget(0.0, (math.inf, 0.0, 0.0))


# -- modes -----------------------------------------------------------------------------

def test_brake_is_accepted_stops_the_vehicle_and_holds():
    srv, t = _flying_service(10.0)
    t = _fly(srv, 5.0, t, every=lambda t: _local(VEL_ONLY, vel=(5.0, 0.0, 0.0)))
    assert _speed(srv.vehicle) > 4.5
    ack = _cmd(srv, d.MAV_CMD_DO_SET_MODE, 1, 17, t=t)[0]
    assert ack.result == d.MAV_RESULT_ACCEPTED and srv.build("HEARTBEAT", t).custom_mode == 17
    t = _fly(srv, 3.0, t)
    assert _speed(srv.vehicle) < 0.1
    stopped = srv.vehicle.position_m
    _fly(srv, 10.0, t)
    assert math.dist(stopped, srv.vehicle.position_m) < 0.3
    assert srv.build("HEARTBEAT", t).base_mode & d.MAV_MODE_FLAG_GUIDED_ENABLED


def test_brake_ends_a_landing_and_cannot_be_armed_in():
    v = Vehicle((0.0, 0.0, 0.0), mode=CopterMode.BRAKE)
    with pytest.raises(VehicleRefused, match="not armable"):
        v.arm()
    v = Vehicle.flying((0.0, 0.0, 20.0))
    v.set_mode(CopterMode.LAND)
    for _ in range(40):
        v.step(DT, 0.0)
    v.set_mode(CopterMode.BRAKE)
    assert v.phase is Phase.FLYING
    alt = v.position_m[2]
    for _ in range(100):
        v.step(DT, 0.0)
    assert abs(v.position_m[2] - alt) < 0.2


def test_poshold_holds_position_and_alt_hold_holds_altitude():
    srv, t = _flying_service(10.0)
    t = _fly(srv, 3.0, t, every=lambda t: _local(VEL_ONLY, vel=(3.0, 0.0, 0.0)))
    entered = srv.vehicle.position_m
    assert _cmd(srv, d.MAV_CMD_DO_SET_MODE, 1, 16, t=t)[0].result == d.MAV_RESULT_ACCEPTED
    t = _fly(srv, 15.0, t)
    assert math.dist(entered[:2], srv.vehicle.position_m[:2]) < 3.0 and _speed(srv.vehicle) < 0.1
    assert abs(srv.vehicle.position_m[2] - 10.0) < 0.2
    t = _fly(srv, 3.0, t)
    assert _cmd(srv, d.MAV_CMD_DO_SET_MODE, 1, 4, t=t)[0].result == d.MAV_RESULT_ACCEPTED
    t = _fly(srv, 3.0, t, every=lambda t: _local(VEL_ONLY, vel=(3.0, 0.0, 0.0)))
    assert _cmd(srv, d.MAV_CMD_DO_SET_MODE, 1, 2, t=t)[0].result == d.MAV_RESULT_ACCEPTED
    speed0 = _speed(srv.vehicle)
    t = _fly(srv, 5.0, t)
    assert 0.0 < _speed(srv.vehicle) < speed0  # no position hold: only drag slows it
    assert abs(srv.vehicle.position_m[2] - 10.0) < 0.2
    assert not srv.build("HEARTBEAT", t).base_mode & d.MAV_MODE_FLAG_GUIDED_ENABLED


def test_alt_hold_needs_no_position_and_arms():
    v = Vehicle((0.0, 0.0, 0.0), gps_ok=False)
    v.set_mode(CopterMode.ALT_HOLD)
    v.arm()
    assert v.armed
    with pytest.raises(VehicleRefused, match="position"):
        v.set_mode(CopterMode.POSHOLD)


# -- services --------------------------------------------------------------------------

def test_timesync_requests_are_answered_with_own_time_and_the_echo():
    srv = CopterService(1, Vehicle((0.0, 0.0, 0.0)), HOME)
    out = srv.handle(d.MAVLink_timesync_message(0, 123_456_789), 12.5, "gcs")
    assert [m.get_type() for m in out] == ["TIMESYNC"]
    assert out[0].tc1 == 12_500_000_000 and out[0].ts1 == 123_456_789
    assert srv.handle(d.MAVLink_timesync_message(5, 123), 12.5, "gcs") == []  # a reply


def test_get_message_interval_reports_this_links_rate():
    srv = CopterService(1, Vehicle((0.0, 0.0, 0.0)), HOME)
    _cmd(srv, d.MAV_CMD_SET_MESSAGE_INTERVAL, d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 20_000)
    out = _cmd(srv, d.MAV_CMD_GET_MESSAGE_INTERVAL, d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
    assert out[0].result == d.MAV_RESULT_ACCEPTED
    assert out[1].get_type() == "MESSAGE_INTERVAL" and out[1].interval_us == 20_000
    _cmd(srv, d.MAV_CMD_SET_MESSAGE_INTERVAL, d.MAVLINK_MSG_ID_ATTITUDE, -1)
    assert _cmd(srv, d.MAV_CMD_GET_MESSAGE_INTERVAL, d.MAVLINK_MSG_ID_ATTITUDE)[1].interval_us == -1
    other = srv.handle(d.MAVLink_command_long_message(
        1, 1, d.MAV_CMD_GET_MESSAGE_INTERVAL, 0, d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        0, 0, 0, 0, 0, 0), 0.0, "other")
    assert other[1].interval_us == 250_000  # another link: its own (default) rate
    out = _cmd(srv, d.MAV_CMD_GET_MESSAGE_INTERVAL, 42999)
    assert out[0].result == d.MAV_RESULT_FAILED and out[1].interval_us == 0


@pytest.mark.parametrize("component", [0, 1])
def test_commands_for_the_autopilot_or_every_component_are_executed(component):
    srv = CopterService(1, Vehicle((0.0, 0.0, 0.0)), HOME)
    out = _cmd(srv, d.MAV_CMD_COMPONENT_ARM_DISARM, 1, component=component)
    assert out[0].result == d.MAV_RESULT_ACCEPTED and srv.vehicle.armed


def test_a_command_for_another_component_is_not_executed_nor_acked():
    srv = CopterService(1, Vehicle((0.0, 0.0, 0.0)), HOME)
    assert _cmd(srv, d.MAV_CMD_COMPONENT_ARM_DISARM, 1, component=191) == []
    assert not srv.vehicle.armed
    lat, lon, _ = HOME.from_enu(10.0, 0.0, 0.0)
    msg = d.MAVLink_command_int_message(1, 191, d.MAV_FRAME_GLOBAL, d.MAV_CMD_DO_SET_MODE,
                                        0, 0, 1, 4, 0, 0, 0, 0, 0)
    assert srv.handle(msg, 0.0, "gcs") == [] and srv.vehicle.mode is CopterMode.STABILIZE
    assert srv.counters["command_other_component"] == 2


@pytest.mark.parametrize("command, p", [
    (d.MAV_CMD_DO_SET_MODE, (math.nan, 4.0)), (d.MAV_CMD_DO_SET_MODE, (1.0, math.inf)),
    (d.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, math.nan)),
    (d.MAV_CMD_SET_MESSAGE_INTERVAL, (math.nan, 1e5)), (d.MAV_CMD_REQUEST_MESSAGE, (math.inf,)),
    (d.MAV_CMD_GET_MESSAGE_INTERVAL, (-math.inf,))])
def test_a_non_finite_whole_number_parameter_is_denied_not_raised(command, p):
    srv = CopterService(1, Vehicle((0.0, 0.0, 0.0)), HOME)
    out = _cmd(srv, command, *p)
    assert out[0].command == command and out[0].result == d.MAV_RESULT_DENIED
    assert srv.counters["command_non_integer"] == 1
    assert srv.vehicle.mode is CopterMode.STABILIZE and not srv.vehicle.armed


# -- AUTO --------------------------------------------------------------------------------

REL = d.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


def _item(seq: int, command: int, east_north: tuple[float, float] | None = None,
          alt: float = 0.0, p1: float = 0.0, p2: float = 0.0, frame: int = REL):
    lat = lon = 0
    if east_north is not None:
        la, lo, _ = HOME.from_enu(*east_north, 0.0)
        lat, lon = round(la * 1e7), round(lo * 1e7)
    return d.MAVLink_mission_item_int_message(1, 1, seq, frame, command, 0, 1, p1, p2, 0, 0,
                                              lat, lon, alt, 0)


def _upload(srv: CopterService, items: list) -> None:
    out = srv.handle(d.MAVLink_mission_count_message(1, 1, len(items), 0), 0.0, "gcs")
    for it in items:
        assert out[0].get_type() == "MISSION_REQUEST_INT" and out[0].seq == it.seq
        out = srv.handle(it, 0.0, "gcs")
    assert out[0].get_type() == "MISSION_ACK" and out[0].type == d.MAV_MISSION_ACCEPTED


def _fly_auto(srv: CopterService, seconds: float, t: float, log: list) -> float:
    """Fly, keeping what the service sends: (t, message) of the mission's news."""
    for _ in range(int(round(seconds / DT))):
        t += DT
        srv.vehicle.step(DT, t)
        for m in srv.statustexts():
            log.append((t, m, srv.vehicle.position_m))
    return t


def test_auto_flies_the_stored_mission_and_reports_its_progress_as_sitl():
    srv, t = _flying_service(10.0)
    wps = [(60.0, 0.0, 10.0), (60.0, 60.0, 20.0), (0.0, 60.0, 15.0)]
    _upload(srv, [_item(0, 16, (0.0, 0.0)),  # home: never flown
                  _item(1, d.MAV_CMD_DO_CHANGE_SPEED, p1=1, p2=5.0, frame=d.MAV_FRAME_MISSION),
                  _item(2, 16, wps[0][:2], wps[0][2]),
                  _item(3, 16, wps[1][:2], wps[1][2], p1=3.0),  # hold 3 s there
                  _item(4, 19, wps[2][:2], wps[2][2], p1=4.0),  # loiter 4 s
                  _item(5, 20)])
    assert srv.build("MISSION_CURRENT", t).total == 5
    out = _cmd(srv, d.MAV_CMD_DO_SET_MODE, 1, 3, t=t)
    assert out[0].result == d.MAV_RESULT_ACCEPTED and srv.build("HEARTBEAT", t).custom_mode == 3
    log: list = [(t, m, srv.vehicle.position_m) for m in out[1:]]  # news ride on the ack
    t = _fly_auto(srv, 120.0, t, log)
    current = [m.seq for _, m, _ in log if m.get_type() == "MISSION_CURRENT"]
    reached = [(tt, m.seq, p) for tt, m, p in log if m.get_type() == "MISSION_ITEM_REACHED"]
    assert current == [2, 3, 4, 5]  # the NAV items, as ArduPilot reports them
    assert [s for _, s, _ in reached] == [2, 3, 4, 5]
    for (_, seq, pos), wp in zip(reached[:3], wps, strict=True):
        assert math.dist(pos, wp) < 2.0 + 1e-6, seq  # within WPNAV_RADIUS
    assert reached[2][0] - reached[1][0] > 4.0  # the loiter's 4 s (and the way there)
    assert srv.vehicle.phase is Phase.DISARMED  # RTL: home, landed, disarmed
    assert math.dist(srv.vehicle.position_m, (0.0, 0.0, 0.0)) < 1.5
    texts = [m.text for _, m, _ in log if m.get_type() == "STATUSTEXT"]
    assert "Reached command #2" in texts and "Mission complete" in texts
    assert srv.build("MISSION_CURRENT", t).mission_state == 5  # complete


def test_auto_rtl_climbs_where_it_is_before_flying_home():
    srv, t = _flying_service(10.0)
    _upload(srv, [_item(0, 16, (0.0, 0.0)), _item(1, 16, (50.0, 0.0), 6.0), _item(2, 20)])
    _cmd(srv, d.MAV_CMD_DO_SET_MODE, 1, 3, t=t)
    log: list = []
    track: list = []
    for _ in range(120):
        t = _fly_auto(srv, 0.5, t, log)
        track.append((t, srv.vehicle.position_m))
    t1, e1 = next((tt, p[0]) for tt, m, p in log if m.get_type() == "MISSION_ITEM_REACHED")
    assert e1 > 45.0
    homeward = [p for tt, p in track if tt > t1 and p[0] > 2.0]  # not yet over home
    assert homeward and all(p[2] >= 14.4 or p[0] > e1 - 3.0 for p in homeward)  # climbs first
    assert srv.vehicle.phase is Phase.DISARMED and abs(srv.vehicle.position_m[0]) < 1.5


def test_auto_keeps_the_mission_speed_and_holds_at_the_last_waypoint():
    srv, t = _flying_service(10.0)
    _upload(srv, [_item(0, 16, (0.0, 0.0)),
                  _item(1, d.MAV_CMD_DO_CHANGE_SPEED, p2=4.0, frame=d.MAV_FRAME_MISSION),
                  _item(2, 16, (0.0, 80.0), 12.0)])
    assert _cmd(srv, d.MAV_CMD_MISSION_START, t=t)[0].result == d.MAV_RESULT_ACCEPTED
    assert srv.vehicle.mode is CopterMode.AUTO  # as QGroundControl starts a mission
    t = _fly(srv, 10.0, t)
    assert abs(_speed(srv.vehicle) - 4.0) < 0.2  # DO_CHANGE_SPEED 4 m/s, mid-leg
    t = _fly(srv, 30.0, t)
    e, n, u = srv.vehicle.position_m
    assert math.dist((e, n, u), (0.0, 80.0, 12.0)) < 1.0 and _speed(srv.vehicle) < 0.2
    assert srv.vehicle.mode is CopterMode.AUTO and srv.vehicle.armed  # loiters in AUTO


def test_auto_from_the_ground_needs_a_takeoff_and_lands_with_nav_land():
    srv = CopterService(1, Vehicle((0.0, 0.0, 0.0)), HOME)
    _cmd(srv, d.MAV_CMD_DO_SET_MODE, 1, 4)
    _cmd(srv, d.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _upload(srv, [_item(0, 16, (0.0, 0.0)), _item(1, 16, (30.0, 0.0), 10.0)])
    ack = _cmd(srv, d.MAV_CMD_DO_SET_MODE, 1, 3)[0]
    assert ack.result == d.MAV_RESULT_FAILED and srv.vehicle.mode is CopterMode.GUIDED
    _upload(srv, [_item(0, 16, (0.0, 0.0)), _item(1, 22, alt=8.0),
                  _item(2, 16, (30.0, 0.0), 10.0), _item(3, 21, (30.0, 20.0))])
    assert _cmd(srv, d.MAV_CMD_DO_SET_MODE, 1, 3)[0].result == d.MAV_RESULT_ACCEPTED
    log: list = []
    _fly_auto(srv, 60.0, 0.0, log)
    reached = [(m.seq, p) for _, m, p in log if m.get_type() == "MISSION_ITEM_REACHED"]
    assert [s for s, _ in reached] == [1, 2, 3]
    assert abs(reached[0][1][2] - 8.0) < 0.2  # the takeoff altitude
    assert srv.vehicle.phase is Phase.DISARMED
    assert math.dist(srv.vehicle.position_m, (30.0, 20.0, 0.0)) < 1.0  # landed there


def test_the_protocol_version_request_is_answered_with_protocol_version():
    # PROTOCOL_VERSION (300) is MAVLink's own; pymavlink's message definitions lack it, so
    # the dialect defines it as upstream does: the CRC extra is the standard one
    assert d.MAVLink_protocol_version_message.crc_extra == 217
    srv = CopterService(1, Vehicle((0.0, 0.0, 0.0)), HOME)
    out = _cmd(srv, d.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1)
    assert [m.get_type() for m in out] == ["COMMAND_ACK", "PROTOCOL_VERSION"]
    assert out[0].result == d.MAV_RESULT_ACCEPTED
    pv = out[1]
    assert (pv.version, pv.min_version, pv.max_version) == (200, 100, 200)
    assert list(pv.spec_version_hash) == [0] * 8 and list(pv.library_version_hash) == [0] * 8
    out = _cmd(srv, d.MAV_CMD_REQUEST_MESSAGE, d.MAVLINK_MSG_ID_PROTOCOL_VERSION)
    assert [m.get_type() for m in out] == ["COMMAND_ACK", "PROTOCOL_VERSION"]
    out = _cmd(srv, d.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    assert out[1].capabilities & d.MAV_PROTOCOL_CAPABILITY_MAVLINK2


def test_mission_set_current_jumps_and_is_answered_with_mission_current():
    srv, t = _flying_service(10.0)
    _upload(srv, [_item(0, 16, (0.0, 0.0)), _item(1, 16, (80.0, 0.0), 10.0),
                  _item(2, 16, (0.0, -30.0), 10.0)])
    srv.statustexts()  # the takeoff's news, already sent
    out = srv.handle(d.MAVLink_mission_set_current_message(1, 1, 2), t, "gcs")
    assert [(m.get_type(), m.seq) for m in out] == [("MISSION_CURRENT", 2)]
    _cmd(srv, d.MAV_CMD_DO_SET_MODE, 1, 3, t=t)
    log: list = []
    _fly_auto(srv, 20.0, t, log)
    reached = [m.seq for _, m, _ in log if m.get_type() == "MISSION_ITEM_REACHED"]
    assert reached == [2] and srv.vehicle.position_m[0] < 1.0  # item 1 skipped
    assert _cmd(srv, d.MAV_CMD_DO_SET_MISSION_CURRENT, 7)[0].result == d.MAV_RESULT_DENIED
    bad = srv.handle(d.MAVLink_mission_set_current_message(1, 1, 9), t, "gcs")
    assert [m.get_type() for m in bad] == ["STATUSTEXT"]


def _submode(read: object) -> str:
    if read is None:
        return "ignored"
    if isinstance(read, guided.Stop):
        return "stop"
    assert isinstance(read, GuidedTarget)
    return "+".join(name for name, v in (("pos", read.position_m), ("vel", read.velocity_mps),
                                         ("acc", read.accel_mps2)) if v is not None)


@pytest.mark.parametrize(("mask", "expected"), [
    (0b110111111000, "pos"),
    (0b110111000111, "vel"),
    (0b110111000000, "pos+vel"),
    (0b110000000000, "pos+vel+acc"),
    (0b110000000111, "vel+acc"),
    (0b110000111111, "acc"),
    (0b110000111000, "stop"),  # position and acceleration
    (0b110111111111, "stop"),  # nothing
    (0b110111111110, "stop"),  # one position bit ignored: the whole position is
    (0b111000111111, "ignored"),  # a force setpoint
    (0b111111111000, "pos"),  # the force bit without an acceleration: a position
])
def test_the_type_mask_combinations_as_arducopters_if_chain(mask, expected):
    v = Vehicle.flying((0.0, 0.0, 10.0))
    msg = _local(mask, pos=(1.0, 2.0, -3.0), vel=(0.5, 0.0, 0.0), acc=(0.1, 0.0, 0.0))
    assert _submode(guided.local_target(msg, v, 0.0)) == expected
    gmsg = d.MAVLink_set_position_target_global_int_message(
        0, 1, 1, d.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask, 473977420, 85455940, 5.0,
        0.5, 0, 0, 0.1, 0, 0, 0, 0)
    g_expected = "pos+vel" if expected == "pos+vel+acc" else expected  # posvel: no accel
    assert _submode(guided.global_target(gmsg, v, HOME, 0.0)) == g_expected


def test_every_simulated_mode_is_in_the_companions_arducopter_table():
    # the companion reads a HEARTBEAT's custom_mode by the autopilot type's table: each
    # mode the simulated ArduCopter flies has its name and number there
    from companion.autopilots import ARDUCOPTER

    for mode in CopterMode:
        assert ARDUCOPTER.custom_mode(mode.name.lower()) == int(mode), mode
        assert ARDUCOPTER.mode_name(int(mode)) == mode.name.lower()


def test_the_guided_target_is_reported_with_its_sub_mode_and_only_in_guided():
    srv, t = _flying_service(10.0)

    def report() -> tuple[int, tuple[float, ...]]:
        m = srv.build("POSITION_TARGET_LOCAL_NED", t)
        return m.type_mask, (m.x, m.y, m.z, m.vx, m.vy, m.vz)

    srv.vehicle.setpoint = None
    mask, _ = report()  # GUIDED without a target: a zero velocity, as ModeGuided::init
    assert mask & guided.POS_IGNORE and not mask & guided.VEL_IGNORE
    t = _fly(srv, 0.5, t, every=lambda t: _local(VEL_ONLY, vel=(2.0, 0.0, 0.0)))
    mask, f = report()
    assert mask & guided.POS_IGNORE and not mask & guided.VEL_IGNORE and f[3] == 2.0
    t = _fly(srv, 0.5, t, every=lambda t: _local(POS_VEL, pos=(5.0, 3.0, -12.0),
                                                 vel=(1.0, 0.0, 0.0)))
    mask, f = report()
    assert not mask & (guided.POS_IGNORE | guided.VEL_IGNORE)
    assert f[:4] == pytest.approx((5.0, 3.0, -12.0, 1.0))
    t = _fly(srv, 0.5, t, every=lambda t: _local(POS_ONLY, pos=(5.0, 3.0, -12.0)))
    assert report()[0] & guided.VEL_IGNORE and not report()[0] & guided.POS_IGNORE
    _cmd(srv, d.MAV_CMD_DO_SET_MODE, 1, 5, t=t)  # LOITER: no target reported, none streamed
    assert srv.build("POSITION_TARGET_LOCAL_NED", t) is None
    link = srv.link("gcs")
    link.set_interval("POSITION_TARGET_LOCAL_NED", 0.25, t)
    assert "POSITION_TARGET_LOCAL_NED" not in [m.get_type() for m in srv.due("gcs", t)]
    out = _cmd(srv, d.MAV_CMD_REQUEST_MESSAGE, d.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, t=t)
    assert [m.get_type() for m in out] == ["COMMAND_ACK"] and out[0].result == d.MAV_RESULT_FAILED
