"""The simulator's pure objects, without sockets: vehicle table, MAVLink services, hub,
fault book, router."""

from __future__ import annotations

import numpy as np
import pytest

from fleettrack.core.link import LinkEmulator
from fleettrack.core.types import FINAL_STAGE, FaultKind, Setpoint
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink.geo import Home
from fleettrack.router import Link, Routes
from fleettrack.sim.autopilot import CopterService
from fleettrack.sim.faultbook import CommandRecord, FaultBook, LabelRecord
from fleettrack.sim.hub import LOCKSTEP_TOLD_EVERY, Dropped, Forward, Hub, Sync
from fleettrack.sim.params import ParamError, ParamTable, copter_params
from fleettrack.sim.vehicle import (
    TRANSITIONS,
    CopterMode,
    Event,
    Phase,
    Result,
    Vehicle,
    VehicleRefused,
)
from fleettrack.telemetry.topics import FaultCommand

d = mc.dialect
HOME = Home(47.397742, 8.545594, 488.0)


def _fly(v: Vehicle, seconds: float, t0: float = 0.0) -> float:
    t = t0
    for _ in range(int(seconds / 0.05)):
        t += 0.05
        v.step(0.05, t)
    return t


# -- the vehicle's table ---------------------------------------------------------

def test_every_move_in_the_table_leads_to_a_phase():
    assert all(isinstance(p, Phase) for p in TRANSITIONS.values())
    v = Vehicle((0.0, 0.0, 0.0))
    with pytest.raises(VehicleRefused) as exc:
        v._move(Event.CLIMBED)  # not in the table while disarmed
    assert exc.value.result is Result.DENIED


def test_arm_takeoff_guided_setpoint_land_disarm():
    v = Vehicle((0.0, 0.0, 0.0))
    sp = Setpoint(0.0, (30.0, 0.0), (0.0, 0.0))
    assert not v.command_setpoint(sp)  # disarmed, STABILIZE: ignored
    with pytest.raises(VehicleRefused, match="not armed"):
        v.set_mode(CopterMode.GUIDED) or v.takeoff(10.0)
    v.arm()
    assert v.armed and v.phase is Phase.GROUND
    v.takeoff(10.0)
    t = _fly(v, 8.0)
    assert v.phase is Phase.FLYING and abs(v.position_m[2] - 10.0) < 0.2
    assert v.command_setpoint(Setpoint(t, (30.0, 0.0), (0.0, 0.0)))
    t = _fly(v, 10.0, t)
    assert abs(v.position_m[0] - 30.0) < 1.0
    with pytest.raises(VehicleRefused, match="in the air"):
        v.disarm()
    v.set_mode(CopterMode.LAND)
    assert v.phase is Phase.LANDING
    _fly(v, 30.0, t)
    assert v.phase is Phase.DISARMED and v.position_m[2] == 0.0 and not v.armed


def _taking_off(alt_m: float = 20.0) -> Vehicle:
    v = Vehicle((0.0, 0.0, 0.0))
    v.set_mode(CopterMode.GUIDED)
    v.arm()
    v.takeoff(alt_m)
    return v


def test_a_position_target_during_the_takeoff_ends_it_and_is_flown_at_once():
    # ArduCopter: ModeGuided::set_destination* leave the TakeOff submode for position
    # control; the vehicle heads for the target while it finishes the climb
    v = _taking_off(20.0)
    t = _fly(v, 2.0)
    assert v.phase is Phase.TAKEOFF and 3.0 < v.position_m[2] < 7.0
    assert v.command_setpoint(Setpoint(t, (60.0, 0.0), (0.0, 0.0)), 20.0)
    assert v.phase is Phase.FLYING and v.landed_state == d.MAV_LANDED_STATE_IN_AIR
    t = _fly(v, 3.0, t)
    assert v.position_m[0] > 20.0 and v.position_m[2] < 19.0  # on its way, still climbing
    t = _fly(v, 12.0, t)
    assert abs(v.position_m[0] - 60.0) < 1.0 and abs(v.position_m[2] - 20.0) < 0.2
    assert not any("Takeoff complete" in m for m in v.messages)  # the takeoff was ended


def test_a_target_below_the_takeoff_altitude_is_taken_once_off_the_ground():
    v = _taking_off(20.0)
    t = _fly(v, 1.0)  # about 2.5 m up
    assert 0.0 < v.position_m[2] < 5.0
    assert v.command_setpoint(Setpoint(t, (0.0, 40.0), (0.0, 0.0)), 8.0)
    t = _fly(v, 3.0, t)
    assert v.position_m[1] > 10.0  # flying, not climbing in place to 20 m first
    _fly(v, 15.0, t)
    assert abs(v.position_m[2] - 8.0) < 0.2 and abs(v.position_m[1] - 40.0) < 1.0


def test_a_position_target_before_lift_off_drops_the_takeoff():
    # ArduCopter: the position controller's ground handling while land_complete is set
    v = _taking_off(20.0)
    assert v.landed_state == d.MAV_LANDED_STATE_ON_GROUND  # not off the ground yet
    assert not v.command_setpoint(Setpoint(0.0, (60.0, 0.0), (0.0, 0.0)), 20.0)
    assert v.phase is Phase.GROUND and v.armed
    _fly(v, 5.0)
    assert v.position_m == (0.0, 0.0, 0.0) and v.landed_state == d.MAV_LANDED_STATE_ON_GROUND
    v.takeoff(20.0)  # a new takeoff is accepted
    _fly(v, 1.0)
    assert v.phase is Phase.TAKEOFF and v.landed_state == d.MAV_LANDED_STATE_TAKEOFF


def test_the_service_flies_a_local_setpoint_sent_during_the_takeoff():
    srv = _service()
    for command, p in ((d.MAV_CMD_DO_SET_MODE, (1.0, 4.0)),
                       (d.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,)),
                       (d.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 20.0))):
        assert _cmd(srv, command, *p)[0].result == d.MAV_RESULT_ACCEPTED
    t = _fly(srv.vehicle, 2.0)
    msg = d.MAVLink_set_position_target_local_ned_message(
        int(t * 1000), 2, 1, d.MAV_FRAME_LOCAL_NED, 0b110111000000, 0.0, 50.0, -20.0,
        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    srv.handle(msg, t, "companion")
    assert srv.vehicle.phase is Phase.FLYING and srv.vehicle.setpoint is not None
    _fly(srv.vehicle, 3.0, t)
    assert srv.vehicle.position_m[0] > 15.0  # east: the NED target's y


def test_setpoints_ignored_outside_guided_and_rtl_returns_home():
    v = Vehicle.flying((50.0, 0.0, 20.0), mode=CopterMode.LOITER)
    assert not v.command_setpoint(Setpoint(0.0, (0.0, 90.0), (0.0, 0.0)))
    t = _fly(v, 3.0)
    assert abs(v.position_m[0] - 50.0) < 0.5  # LOITER holds
    v.set_mode(CopterMode.RTL)
    _fly(v, 120.0, t)
    assert v.phase is Phase.DISARMED and abs(v.position_m[0]) < 1.5


def test_no_arming_in_rtl_or_land_nor_without_position():
    v = Vehicle((0.0, 0.0, 0.0), mode=CopterMode.LAND)
    with pytest.raises(VehicleRefused, match="not armable"):
        v.arm()
    v = Vehicle((0.0, 0.0, 0.0), gps_ok=False)
    with pytest.raises(VehicleRefused, match="position"):
        v.set_mode(CopterMode.GUIDED)


def test_battery_drains_while_armed():
    v = Vehicle.flying((0.0, 0.0, 10.0))
    _fly(v, 60.0)
    assert 0.9 < v.battery < 0.96


# -- parameters and MAVLink services -------------------------------------------

def test_param_table_counts_indexes_and_ranges():
    t = ParamTable(copter_params(3))
    assert t.get("SYSID_THISMAV") == 3
    name, value, _ = t.entry(t.index("RTL_ALT"))
    assert (name, value) == ("RTL_ALT", 1500)
    with pytest.raises(ParamError):
        t.set("RTL_ALT", -5)
    with pytest.raises(ParamError):
        t.get("NOPE")


def _service() -> CopterService:
    return CopterService(2, Vehicle((0.0, 0.0, 0.0)), HOME)


def _cmd(srv: CopterService, command: int, *p: float, t: float = 0.0) -> list:
    p = tuple(p) + (0.0,) * (7 - len(p))
    msg = d.MAVLink_command_long_message(2, 1, command, 0, *p)
    msg._header.srcSystem, msg._header.srcComponent = 245, 190
    return srv.handle(msg, t, "gcs")


def test_every_command_is_acked_unsupported_ones_too():
    srv = _service()
    ack = _cmd(srv, d.MAV_CMD_DO_SET_HOME)[0]
    assert ack.get_type() == "COMMAND_ACK" and ack.result == d.MAV_RESULT_UNSUPPORTED
    assert ack.target_system == 245
    assert _cmd(srv, d.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10)[0].result != 0
    assert _cmd(srv, d.MAV_CMD_DO_SET_MODE, 1, 4)[0].result == d.MAV_RESULT_ACCEPTED
    assert _cmd(srv, d.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0].result == d.MAV_RESULT_ACCEPTED
    assert _cmd(srv, d.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10)[0].result == 0
    hb = srv.build("HEARTBEAT", 0.0)
    assert hb.custom_mode == 4 and hb.base_mode & d.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.base_mode & d.MAV_MODE_FLAG_GUIDED_ENABLED
    out = _cmd(srv, d.MAV_CMD_REQUEST_MESSAGE, d.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert out[0].result == 0 and out[1].get_type() == "AUTOPILOT_VERSION"
    assert out[1].capabilities & d.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    other = d.MAVLink_command_long_message(7, 1, d.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
    assert srv.handle(other, 0.0, "gcs") == []  # for another system: not ours


def test_message_interval_is_per_link():
    srv = _service()
    _cmd(srv, d.MAV_CMD_SET_MESSAGE_INTERVAL, d.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50_000)
    assert srv.links["gcs"].intervals_s["LOCAL_POSITION_NED"] == 0.05
    assert srv.link("other").intervals_s["LOCAL_POSITION_NED"] == 0.25
    names = [m.get_type() for t in np.arange(0, 1.0, 0.05) for m in srv.due("gcs", float(t))]
    assert names.count("LOCAL_POSITION_NED") == 20 and names.count("HEARTBEAT") == 1


def test_params_list_read_set():
    srv = _service()
    req = d.MAVLink_param_request_list_message(2, 1)
    values = srv.handle(req, 0.0, "gcs")
    assert [v.param_index for v in values] == list(range(len(srv.params)))
    assert {v.param_count for v in values} == {len(srv.params)}
    out = srv.handle(d.MAVLink_param_set_message(2, 1, b"WPNAV_SPEED", 800.0, 9), 0.0, "gcs")
    assert out[0].param_value == 800.0 and srv.params.get("WPNAV_SPEED") == 800.0
    out = srv.handle(d.MAVLink_param_request_read_message(2, 1, b"FOLL_ENABLE", -1), 0.0, "g")
    assert out[0].param_id == "FOLL_ENABLE"


def test_missions_download_empty_and_upload():
    srv = _service()
    out = srv.handle(d.MAVLink_mission_request_list_message(2, 1, 0), 0.0, "gcs")
    assert out[0].get_type() == "MISSION_COUNT" and out[0].count == 0
    out = srv.handle(d.MAVLink_mission_count_message(2, 1, 1, 0), 0.0, "gcs")
    assert out[0].get_type() == "MISSION_REQUEST_INT" and out[0].seq == 0
    item = d.MAVLink_mission_item_int_message(2, 1, 0, d.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                              16, 0, 1, 0, 0, 0, 0, 473977420, 85455940, 10, 0)
    out = srv.handle(item, 0.0, "gcs")
    assert out[0].get_type() == "MISSION_ACK" and out[0].type == d.MAV_MISSION_ACCEPTED
    assert len(srv.mission) == 1
    out = srv.handle(d.MAVLink_mission_count_message(2, 1, 1, d.MAV_MISSION_TYPE_FENCE), 0., "g")
    assert out[0].type == d.MAV_MISSION_UNSUPPORTED


# -- hub and barrier -------------------------------------------------------------

def _hub(ok: bool = True, lockstep: bool = True) -> Hub:
    link_ok = np.full((10, 2, 4, 2), ok)
    hub = Hub(4, LinkEmulator(link_ok, 4, 1), 0.1, lockstep)
    for i in range(1, 5):
        hub.join(i, 0.0)
    hub.begin_step(0)
    return hub


def test_round_inputs_leave_together_and_finals_complete_the_barrier():
    hub = _hub()
    out1 = hub.route(1, 1, 0, 100_000, b"a", 0.1)
    assert out1 == []  # 2 and 4 wait for their other neighbour
    out3 = hub.route(3, 3, 0, 100_000, b"c", 0.1)
    assert Forward(2, b"a") in out3 and Forward(2, b"c") in out3
    assert not hub.complete
    for i in range(1, 5):
        hub.route(i, i, FINAL_STAGE, 100_000, b"f", 0.1)
    assert hub.complete and hub.take_held(2) == [b"f", b"f"]
    assert hub.end_step() == []


def test_drops_are_reported_and_trigger_a_sync():
    hub = _hub(ok=False)
    out = [a for i in range(1, 5) for a in hub.route(i, i, 0, 100_000, b"x", 0.1)]
    assert sum(isinstance(a, Dropped) for a in out) == 8
    assert any(isinstance(a, Sync) and a.dsts == (1, 2, 3, 4) for a in out)
    assert hub.route(2, 3, 0, 100_000, b"x", 0.1) is None and hub.drops["foreign"] == 1


def test_silent_member_is_dropped_after_three_misses():
    hub = _hub()
    for k in range(3):
        hub.begin_step(k)
        for i in (1, 2, 3):
            hub.route(i, i, FINAL_STAGE, (k + 1) * 100_000, b"f", 0.1)
        dropped = hub.end_step()
    assert dropped == [4]
    hub.begin_step(3)
    assert hub.members == {1, 2, 3}


def test_a_lockstep_hub_tells_each_follower_on_its_first_tick_and_every_tenth_step():
    hub = _hub()
    told = []
    for k in range(25):
        hub.begin_step(k)
        asking = (1, 2, 3) if k < 13 else (1, 2, 3, 4)  # 4's first tick is at step 13
        told.append([i for i in asking if hub.tells_lockstep(i)])
    assert told[0] == [1, 2, 3] and told[10] == [1, 2, 3] and told[20] == [1, 2, 3, 4]
    assert told[13] == [4]
    assert all(told[k] == [] for k in range(25) if k % LOCKSTEP_TOLD_EVERY and k != 13)
    free = _hub(lockstep=False)
    assert not any(free.tells_lockstep(i) for i in range(1, 5))


# -- fault book --------------------------------------------------------------------

def test_fault_book_injects_clears_and_refuses():
    book = FaultBook(4, first_index=2)
    out = book.apply(FaultCommand("inject", "cn", uav=1, peer=2), 5.0, 5.1)
    assert out.ok and book.live.cut == {(1, 2), (2, 1)}
    cmd, label = out.records
    assert isinstance(cmd, CommandRecord) and cmd.kind is FaultKind.CN and cmd.t_s == 5.0
    assert isinstance(label, LabelRecord) and label.index == 2 and label.t_s == 5.1
    assert label.detail == "cn:both"
    assert not book.apply(FaultCommand("inject", "cn", uav=2, peer=1), 5.0, 5.1).ok
    assert not book.apply(FaultCommand("inject", "cn", uav=1, peer=3), 5.0, 5.1).ok
    assert "cannot be applied live" in book.apply(
        FaultCommand("inject", "stuck", uav=1), 5.0, 5.1).reason
    assert book.apply(FaultCommand("inject", "bias", uav=3, x=2.0), 6.0, 6.1).ok
    assert book.live.bias_m == {3: (2.0, 0.0)}
    out = book.apply(FaultCommand("clear", "all"), 7.0, 7.1)
    assert out.ok and not book.live.active() and len(out.records) == 4


# -- router ------------------------------------------------------------------------

def test_router_routes_by_target_and_never_echoes():
    r = Routes()
    sim, mp, sdk = Link("fleet", ("s", 1)), Link("ground", ("m", 2)), Link("ground", ("k", 3))
    r.add(mp)
    assert r.route(sim, 3, "HEARTBEAT", 0) == [mp]
    r.add(sdk)
    assert set(r.route(sim, 3, "HEARTBEAT", 0)) == {mp, sdk}
    assert r.route(sim, 3, "FLEET_ESTIMATE", 0) == []  # own messages stay off
    assert r.route(mp, 255, "COMMAND_LONG", 3) == [sim]
    assert r.route(mp, 255, "HEARTBEAT", 0) == [sim]  # not to the other station
    assert Routes(own_messages=True).route(sim, 3, "FLEET_ESTIMATE", 0) == []  # no ground yet


def test_command_int_is_acked_like_command_long():
    srv = _service()
    msg = d.MAVLink_command_int_message(2, 1, 0, d.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0,
                                        d.MAVLINK_MSG_ID_ATTITUDE, 100_000, 0, 0, 0, 0, 0)
    ack = srv.handle(msg, 0.0, "gcs")[0]
    assert ack.command == d.MAV_CMD_SET_MESSAGE_INTERVAL and ack.result == 0
    assert srv.links["gcs"].intervals_s["ATTITUDE"] == 0.1
    msg = d.MAVLink_command_int_message(2, 1, 0, d.MAV_CMD_DO_SET_ROI, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    assert srv.handle(msg, 0.0, "gcs")[0].result == d.MAV_RESULT_UNSUPPORTED


def test_set_mode_message_is_acked_with_its_message_id():
    srv = _service()
    out = srv.handle(d.MAVLink_set_mode_message(2, 1, 5), 0.0, "gcs")
    assert out[0].command == d.MAVLINK_MSG_ID_SET_MODE and out[0].result == 0
    assert srv.vehicle.mode is CopterMode.LOITER


def test_parameters_change_how_the_airframe_flies():
    srv = _service()
    srv.handle(d.MAVLink_param_set_message(2, 1, b"RTL_ALT", 3000.0, 9), 0.0, "gcs")
    assert srv.vehicle.limits.rtl_alt_m == 30.0
    out = srv.handle(d.MAVLink_param_set_message(2, 1, b"RTL_ALT", -1.0, 9), 0.0, "gcs")
    assert out[0].param_value == 3000.0  # refused: the value stays, and says why
    assert any(m.get_type() == "STATUSTEXT" for m in out)
