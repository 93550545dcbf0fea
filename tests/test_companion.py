"""The companion's pure protocol objects, without sockets: autopilot types, the bring-up
state table, the step clocks, observations fused at their timestamps, the tracking protocol."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion import clock as clk
from companion.autopilots import ARDUCOPTER, AUTOPILOT_TYPES, PX4, autopilot_type
from companion.bringup import (
    ARMED_FLAG,
    HEALTH_BITS,
    NAV_ALT_M,
    Bringup,
    BringupConfig,
    Command,
    Event,
    Phase,
    standard_streams,
    transitions,
)
from companion.tracking import Alarm, Emit, Timer, Tracking
from fleettrack.core import models
from fleettrack.core.kalman import TrackFilter
from fleettrack.core.timestamps import combine, observation_at
from fleettrack.core.types import FINAL_STAGE, Observation
from fleettrack.mavlink import codec as mc
from fleettrack.scenario import load_scenario

d = mc.dialect
PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"
ACCEPTED = d.MAV_RESULT_ACCEPTED

# -- autopilot types ------------------------------------------------------------------


def test_ardupilot_modes_are_arducopter_numbers() -> None:
    assert ARDUCOPTER.custom_mode("guided") == 4 and ARDUCOPTER.custom_mode("land") == 9
    assert ARDUCOPTER.custom_mode("stabilize") == 0 and ARDUCOPTER.custom_mode("rtl") == 6
    r = ARDUCOPTER.mode_request("guided")
    assert (r.base_mode, r.custom_mode, r.custom_submode) == (1, 4, 0)
    assert ARDUCOPTER.mode_name(5) == "loiter" and ARDUCOPTER.mode_name(99) is None


def test_px4_modes_pack_main_and_sub_mode() -> None:
    assert PX4.custom_mode("guided") == 6 << 16  # OFFBOARD
    r = PX4.mode_request("land")  # AUTO.LAND: main 4, sub 6
    assert (r.base_mode, r.custom_mode, r.custom_submode) == (1, 4, 6)
    r = PX4.mode_request("takeoff")
    assert (r.custom_mode, r.custom_submode) == (4, 2)
    assert PX4.mode_name((4 << 16) | (3 << 24) | 0x1234) == "loiter"  # low bits reserved


def test_one_registry_and_a_clear_error() -> None:
    assert set(AUTOPILOT_TYPES) == {"ardupilot", "px4"}
    with pytest.raises(ValueError, match="use one of ardupilot, px4"):
        autopilot_type("betaflight")
    with pytest.raises(ValueError, match="no mode 'acro'"):
        PX4.custom_mode("acro")


# -- bring-up ---------------------------------------------------------------------------


class Vehicle:
    """Feeds a Bringup what an autopilot would say, and answers its commands like one."""

    def __init__(self, ap=ARDUCOPTER, alt_m: float = 20.0) -> None:
        self.b = Bringup(BringupConfig(ap, alt_m, standard_streams(10.0)))
        self.ap, self.t, self.sent = ap, 0.0, []
        self.armed, self.mode, self.alt = False, ap.custom_mode("stabilize" if ap is ARDUCOPTER
                                                                else "posctl"), 0.0

    def heartbeat(self) -> None:
        self.b.on_heartbeat(self.t, ARMED_FLAG if self.armed else 0, self.mode)

    def run(self, seconds: float, healthy: bool = True, answer: bool = True) -> list[Command]:
        got = []
        for _ in range(int(seconds * 10)):
            self.t += 0.1
            if round(self.t * 10) % 10 == 0:
                self.heartbeat()
                if healthy:
                    self.b.on_sys_status(HEALTH_BITS, HEALTH_BITS, HEALTH_BITS)
                    self.b.on_gps_raw(3)
            self.b.on_global_position(100.0 + self.alt, self.alt)
            for c in self.b.poll(self.t):
                got.append(c)
                if answer:
                    self.answer(c)
        self.sent += got
        return got

    def answer(self, c: Command) -> None:
        result = ACCEPTED
        if c.command == d.MAV_CMD_DO_SET_MODE:
            main, sub = int(c.params[1]), int(c.params[2])
            self.mode = (main << 16) | (sub << 24) if self.ap.px4_encoding else main
        elif c.command == d.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = c.params[0] == 1.0
        elif c.command == d.MAV_CMD_NAV_TAKEOFF:
            self.alt = 20.0  # climbs (in a step, for the test)
        self.b.on_command_ack(self.t, c.command, result)


def _names(cmds: list[Command]) -> list[int]:
    return [c.command for c in cmds]


def test_ardupilot_bring_up_in_order_then_lands_and_disarms() -> None:
    v = Vehicle()
    assert v.b.phase is Phase.WAIT_HEARTBEAT and v.run(0.5) == []  # no heartbeat: nothing
    cmds = v.run(3.0)
    assert _names(cmds) == [d.MAV_CMD_SET_MESSAGE_INTERVAL] * 5 + [
        d.MAV_CMD_DO_SET_MODE, d.MAV_CMD_COMPONENT_ARM_DISARM, d.MAV_CMD_NAV_TAKEOFF]
    assert cmds[0].params[:2] == (float(d.MAVLINK_MSG_ID_SYS_STATUS), 500_000.0)
    assert cmds[2].params[:2] == (float(d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT), 100_000.0)
    assert cmds[4].params[:2] == (float(d.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED), 250_000.0)
    assert cmds[5].params[:2] == (1, 4)  # GUIDED by its ArduCopter number
    assert cmds[6].params[0] == 1.0
    assert cmds[7].params[6] == 20.0  # ArduCopter: altitude above home
    assert v.b.phase is Phase.FLY and v.b.flying and v.b.wants_setpoints
    order = [p for _, p in v.b.history]
    assert order == [Phase.REQUEST_STREAMS, Phase.WAIT_HEALTH, Phase.SET_GUIDED, Phase.ARM,
                     Phase.TAKEOFF, Phase.CLIMB, Phase.FLY]
    v.b.request_land(v.t)
    cmds = v.run(1.0)
    assert _names(cmds) == [d.MAV_CMD_DO_SET_MODE] and cmds[0].params[:2] == (1, 9)
    v.alt = 0.0  # down; ArduPilot would disarm by itself, this one waits to be told
    cmds = v.run(1.0)
    assert _names(cmds) == [d.MAV_CMD_COMPONENT_ARM_DISARM] and cmds[0].params[0] == 0.0
    v.run(1.1)
    assert v.b.phase is Phase.DONE and not v.armed


def test_px4_arms_and_takes_off_before_offboard() -> None:
    v = Vehicle(PX4)
    cmds = v.run(4.0)
    names = _names(cmds)[5:]
    assert names == [d.MAV_CMD_COMPONENT_ARM_DISARM, d.MAV_CMD_NAV_TAKEOFF, d.MAV_CMD_DO_SET_MODE]
    takeoff = cmds[6]
    assert takeoff.params[6] == pytest.approx(120.0)  # PX4: AMSL, home 100 m + 20 m
    assert cmds[7].params[:3] == (1, 6, 0)  # OFFBOARD
    assert v.b.phase is Phase.FLY


def test_px4_streams_setpoints_before_it_asks_for_offboard() -> None:
    b = Bringup(BringupConfig(PX4, 20.0, ()))
    b.phase = Phase.SET_GUIDED
    assert b.wants_setpoints and b.airborne
    b2 = Bringup(BringupConfig(ARDUCOPTER, 20.0, ()))
    b2.phase = Phase.SET_GUIDED
    assert not b2.wants_setpoints and not b2.airborne


def test_ardupilot_flies_the_slot_once_off_the_ground_not_at_altitude() -> None:
    # a position target ends ArduCopter's GUIDED takeoff: the vehicle climbs on its way;
    # one sent before lift-off would end the takeoff on the ground
    b = Bringup(BringupConfig(ARDUCOPTER, 20.0, ()))
    b.phase = Phase.CLIMB
    b.on_heartbeat(0.0, ARMED_FLAG, 4)
    b.on_extended_sys_state(d.MAV_LANDED_STATE_ON_GROUND)
    b.on_global_position(102.5, 2.5)  # a stale ON_GROUND: wait
    b.poll(0.0)
    assert b.phase is Phase.CLIMB and not b.wants_setpoints
    b.on_extended_sys_state(d.MAV_LANDED_STATE_TAKEOFF)
    b.on_global_position(101.5, 1.5)  # off the ground, below NAV_ALT_M: wait
    b.poll(0.1)
    assert b.phase is Phase.CLIMB and not b.wants_setpoints
    b.on_global_position(102.0, NAV_ALT_M)
    b.poll(0.2)
    assert b.phase is Phase.FLY and b.wants_setpoints
    px4 = Bringup(BringupConfig(PX4, 20.0, ()))
    px4.phase = Phase.CLIMB
    px4.on_heartbeat(0.0, ARMED_FLAG, 0)
    px4.on_global_position(110.0, 10.0)
    px4.poll(0.0)
    assert px4.phase is Phase.CLIMB and not px4.wants_setpoints  # PX4: offboard at altitude
    px4.on_global_position(118.0, 18.0)
    px4.poll(0.1)
    assert px4.phase is Phase.SET_GUIDED


def test_a_refused_command_is_sent_again_with_the_confirmation_counted() -> None:
    v = Vehicle()
    v.run(1.0)  # heartbeat, streams answered
    v.b.on_heartbeat(v.t, 0, 0)
    arm_refused = []
    for _ in range(40):
        v.t += 0.1
        if round(v.t * 10) % 10 == 0:
            v.heartbeat()
            v.b.on_sys_status(HEALTH_BITS, HEALTH_BITS, HEALTH_BITS)
            v.b.on_gps_raw(3)
        v.b.on_global_position(100.0, 0.0)
        for c in v.b.poll(v.t):
            if c.command == d.MAV_CMD_COMPONENT_ARM_DISARM:
                arm_refused.append(c)
                v.b.on_command_ack(v.t, c.command, d.MAV_RESULT_DENIED)  # pre-arm check fails
            else:
                v.answer(c)
    assert v.b.phase is Phase.ARM
    assert [c.confirmation for c in arm_refused] == list(range(len(arm_refused)))
    assert len(arm_refused) >= 2


def test_health_waits_for_a_3d_fix_and_healthy_sensors() -> None:
    v = Vehicle()
    v.run(1.0)
    for fix, health in ((2, HEALTH_BITS), (3, 0)):
        b = v.b
        b.on_gps_raw(fix)
        b.on_sys_status(HEALTH_BITS, HEALTH_BITS, health)
        for _ in range(5):
            v.t += 1.0
            b.on_heartbeat(v.t, 0, 0)
            b.poll(v.t)
        assert b.phase is Phase.WAIT_HEALTH, (fix, health)
    v.b.on_gps_raw(3)
    v.b.on_sys_status(HEALTH_BITS, HEALTH_BITS, HEALTH_BITS)
    v.b.poll(v.t)
    assert v.b.phase is Phase.SET_GUIDED


def test_health_messages_never_sent_are_not_waited_for_past_two_heartbeats() -> None:
    v = Vehicle()
    v.run(1.1, healthy=False)
    assert v.b.phase is Phase.WAIT_HEALTH
    v.run(1.0, healthy=False)
    assert v.b.phase is Phase.WAIT_HEALTH  # one heartbeat into the wait
    v.run(1.0, healthy=False)
    assert v.b.phase not in (Phase.WAIT_HEALTH, Phase.WAIT_HEARTBEAT)


def test_an_autopilot_that_refuses_every_stream_is_not_waited_for() -> None:
    b = Bringup(BringupConfig(ARDUCOPTER, 20.0, standard_streams(10.0)))
    b.on_heartbeat(0.0, 0, 0)
    assert len(b.poll(0.0)) == 5
    for _ in range(5):
        b.on_command_ack(0.01, d.MAV_CMD_SET_MESSAGE_INTERVAL, d.MAV_RESULT_UNSUPPORTED)
    b.on_global_position(100.0, 0.0)
    cmds = b.poll(0.02)
    assert b.phase is Phase.SET_GUIDED and _names(cmds) == [d.MAV_CMD_DO_SET_MODE]


def test_a_vehicle_already_flying_is_taken_over_without_arming_or_takeoff() -> None:
    v = Vehicle()
    v.armed, v.mode, v.alt = True, 4, 20.0
    cmds = v.run(1.5)
    assert d.MAV_CMD_COMPONENT_ARM_DISARM not in _names(cmds)
    assert d.MAV_CMD_NAV_TAKEOFF not in _names(cmds)
    assert v.b.phase is Phase.FLY


def test_a_lost_link_starts_over_and_land_on_the_ground_just_finishes() -> None:
    v = Vehicle()
    v.run(3.0)
    assert v.b.phase is Phase.FLY
    v.t += 3.5
    v.b.poll(v.t)
    assert v.b.phase is Phase.WAIT_HEARTBEAT
    b = Bringup(BringupConfig())
    b.on_heartbeat(0.0, 0, 0)
    b.poll(0.0)
    assert b.phase is Phase.WAIT_HEALTH  # no streams to ask for
    b.request_land(0.1)  # on the ground: nothing to land, the bring-up is over
    assert b.phase is Phase.DONE
    b.on_heartbeat(0.2, 0, 0)
    assert b.poll(0.2) == [] and b.phase is Phase.DONE


def test_the_table_has_a_land_move_from_every_phase_that_can_fly() -> None:
    for after in (False, True):
        table = transitions(after)
        for phase in (Phase.ARM, Phase.TAKEOFF, Phase.CLIMB, Phase.FLY, Phase.SET_GUIDED):
            assert table[(phase, Event.LAND)] is Phase.LAND
        for phase in (Phase.WAIT_HEARTBEAT, Phase.REQUEST_STREAMS, Phase.WAIT_HEALTH):
            assert table[(phase, Event.STAND_DOWN)] is Phase.DONE  # known down
            assert table[(phase, Event.LAND)] is Phase.LAND  # may still be flying
        assert table[(Phase.PILOT, Event.LAND)] is Phase.LAND
        assert table[(Phase.PILOT, Event.HAND_OVER)] is Phase.DONE
        for phase in (Phase.LAND, Phase.DISARM):  # a landing outlives a silent link
            assert (phase, Event.LINK_LOST) not in table


def test_a_land_request_in_a_restart_of_the_bring_up_lands_a_flying_vehicle() -> None:
    """Heartbeats withheld for over 3 s (a starved machine) restart the bring-up; a
    land request then must land the vehicle, not end as if it were on the ground."""
    v = Vehicle()
    v.run(3.0)
    assert v.b.phase is Phase.FLY
    v.t += 3.5  # no heartbeat for 3.5 s
    v.b.poll(v.t)
    assert v.b.phase is Phase.WAIT_HEARTBEAT and v.b.may_be_flying
    v.b.request_exit(v.t)
    assert v.b.phase is Phase.LAND
    cmds = v.b.poll(v.t) + v.b.poll(v.t + 1.0)  # still silent: asked for again
    assert _names(cmds) == [d.MAV_CMD_DO_SET_MODE] * 2 and cmds[0].params[:2] == (1, 9)
    assert v.b.phase is Phase.LAND
    for c in cmds:
        v.answer(c)
    v.t += 1.0
    v.alt = 0.0
    v.run(3.0)
    assert v.b.phase is Phase.DONE and not v.armed and v.mode == 9


def test_exit_in_a_restart_with_the_vehicle_down_and_disarmed_just_finishes() -> None:
    v = Vehicle()
    v.run(3.0)
    v.b.view.armed, v.b.view.on_ground = False, True
    v.t += 3.5
    v.b.poll(v.t)
    v.b.request_exit(v.t)
    assert v.b.phase is Phase.DONE and v.b.poll(v.t + 1.0) == []


def _flying() -> Vehicle:
    v = Vehicle()
    v.run(3.0)
    assert v.b.phase is Phase.FLY
    v.run(2.0)  # guided heartbeats heard in FLY
    return v


def test_a_pilot_taking_the_vehicle_is_reported_and_left_alone() -> None:
    v = _flying()
    assert v.b.drain_changes() == []
    v.mode = ARDUCOPTER.custom_mode("rtl")  # the ground station's RTL
    cmds = v.run(3.0)
    assert v.b.phase is Phase.PILOT and cmds == [] and not v.b.wants_setpoints
    changes = v.b.drain_changes()
    assert [(c.mode, c.away) for c in changes] == [("rtl", True)]
    assert v.b.drain_changes() == []  # once
    v.mode = ARDUCOPTER.custom_mode("guided")
    v.run(3.0)  # no target reported in two heartbeats: an autopilot that reports none
    assert v.b.phase is Phase.FLY and v.b.wants_setpoints
    assert [(c.mode, c.away) for c in v.b.drain_changes()] == [("guided", False)]


VEL_ONLY = 0b110111000111  # MAVSDK's offboard velocity
POS_ONLY = 0b110111111000  # its offboard position, goto_location's reposition
POS_VEL = 0b110111000000  # the companion's setpoints
IDLE = 0b110000000111  # GUIDED entered without a target: a zero velocity (and accel)


def test_a_station_flying_the_vehicle_in_guided_is_a_pilot_too() -> None:
    v = _flying()
    v.b.on_position_target(VEL_ONLY, 0.0, 0.0, 0.0)  # before one of ours: the takeoff's
    assert v.b.poll(v.t) == [] and v.b.phase is Phase.FLY
    v.b.on_position_target(POS_VEL, 1.0, 0.0, 0.0)  # ours
    v.run(0.5)
    assert v.b.phase is Phase.FLY and v.b.drain_changes() == []
    v.b.on_position_target(VEL_ONLY, 2.0, 0.0, 0.0)  # MAVSDK's offboard velocity
    v.b.poll(v.t)
    assert v.b.phase is Phase.PILOT and not v.b.wants_setpoints
    assert [(c.mode, c.away) for c in v.b.drain_changes()] == [("guided (station)", True)]
    v.b.on_position_target(POS_ONLY, 0.0, 0.0, 0.0)
    v.run(2.0)  # guided all along: still theirs
    assert v.b.phase is Phase.PILOT
    v.mode = ARDUCOPTER.custom_mode("brake")  # offboard stopped: hold()
    v.run(1.0)
    v.mode = ARDUCOPTER.custom_mode("guided")  # goto_location: guided with its target
    v.run(1.0)
    v.b.on_position_target(POS_ONLY, 0.0, 0.0, 0.0)
    v.run(3.0)
    assert v.b.phase is Phase.PILOT and v.b.drain_changes() == []
    v.mode = ARDUCOPTER.custom_mode("loiter")  # the station hands back: out and into
    v.run(1.0)
    v.mode = ARDUCOPTER.custom_mode("guided")
    v.run(1.0)
    assert v.b.phase is Phase.PILOT  # waits for the target report
    v.b.on_position_target(IDLE, 0.0, 0.0, 0.0)
    v.b.poll(v.t)
    assert v.b.phase is Phase.FLY and v.b.wants_setpoints
    assert [(c.mode, c.away) for c in v.b.drain_changes()] == [("guided", False)]


def test_targets_are_not_judged_in_follow_nor_on_px4() -> None:
    for b in (Bringup(BringupConfig(ARDUCOPTER, fly_mode="follow")),
              Bringup(BringupConfig(PX4))):
        assert not b.targets.enabled


def test_a_mode_unknown_to_the_table_is_a_pilot_too_and_exit_leaves_it_to_them() -> None:
    v = _flying()
    v.mode = 99
    v.run(2.0)
    assert v.b.phase is Phase.PILOT
    assert [c.mode for c in v.b.drain_changes()] == ["mode 99"]
    v.b.request_exit(v.t)  # the pilot has it: not landed from under them
    assert v.b.phase is Phase.DONE and v.run(2.0) == []


def test_the_pilot_keeps_the_vehicle_through_a_restart_of_the_bring_up() -> None:
    v = _flying()
    v.mode = ARDUCOPTER.custom_mode("loiter")
    v.run(2.0)
    assert v.b.phase is Phase.PILOT
    v.t += 3.5
    v.b.poll(v.t)
    assert v.b.phase is Phase.WAIT_HEARTBEAT
    cmds = v.run(3.0)  # heartbeats again: not switched back to guided behind the pilot
    assert d.MAV_CMD_DO_SET_MODE not in _names(cmds) and v.b.phase is Phase.PILOT
    assert v.mode == ARDUCOPTER.custom_mode("loiter")


def test_a_stale_heartbeat_from_before_the_switch_is_no_pilot() -> None:
    b = Bringup(BringupConfig())
    b.on_heartbeat(0.0, ARMED_FLAG, 4)
    b.on_global_position(120.0, 20.0)
    b.on_sys_status(HEALTH_BITS, HEALTH_BITS, HEALTH_BITS)
    b.on_gps_raw(3)
    b.poll(0.0)
    assert b.phase is Phase.FLY
    b.on_heartbeat(0.1, ARMED_FLAG, 0)  # one late heartbeat of STABILIZE
    b.poll(0.1)
    assert b.phase is Phase.FLY
    b.on_heartbeat(1.1, ARMED_FLAG, 0)  # and another: it is the pilot's
    b.poll(1.1)
    assert b.phase is Phase.PILOT


def test_arming_waits_for_the_fleet_to_agree_when_asked() -> None:
    b = Bringup(BringupConfig(await_fleet=True))
    for t in range(4):
        b.on_heartbeat(float(t), 0, 0)
        b.on_global_position(100.0, 0.0)
        b.on_sys_status(HEALTH_BITS, HEALTH_BITS, HEALTH_BITS)
        b.on_gps_raw(3)
        b.poll(float(t))
    assert b.phase is Phase.WAIT_HEALTH
    b.on_fleet_agreed()
    b.poll(4.0)
    assert b.phase is Phase.SET_GUIDED


# -- step clocks --------------------------------------------------------------------------


def test_free_clock_steps_on_the_grid_of_the_data_time() -> None:
    c = clk.FreeClock(0.1, 0.03)
    assert c.due(0.0) is None and c.wait_s(0.0) == pytest.approx(0.1)  # no time base yet
    c.saw(5.0, 100.004)  # data time 5.0 arrived 4 ms late at wall 100.004
    c.saw(5.1, 100.101)  # this one only 1 ms: the better sample
    assert c.offset_s() == pytest.approx(5.1 - 100.101)
    assert c.due(100.101 + 0.01) == 5.0  # data time 5.11: step 5.0 is due (5.0 + lag)
    assert c.due(100.101 + 0.02) is None  # 5.12: step 5.1 waits for its lag
    assert c.due(100.101 + 0.03) == 5.1
    assert c.due(100.101 + 0.05) is None  # not twice
    assert c.wait_s(100.101 + 0.05) == pytest.approx(0.08)
    assert c.due(100.101 + 0.531) == 5.6  # a stall skips to the latest due step
    assert c.step_time(56) == 56 * 100_000 / 1e6


def test_free_clock_sees_a_restarted_run() -> None:
    c = clk.FreeClock(0.1, 0.03)
    for k in range(20):
        c.saw(10.0 + 0.1 * k, 50.0 + 0.1 * k)
    assert not c.saw(2.0, 52.5)  # one old stamp: late data, not a restart
    assert not c.saw(0.1, 52.6)
    assert not c.saw(0.2, 52.7)
    assert c.saw(0.3, 52.8)  # three in a row, increasing
    assert c.now_s(52.8) == pytest.approx(0.3)


def test_tick_clock_counts_stale_ticks_and_sees_a_reset() -> None:
    c = clk.TickClock()
    for k in range(1, 40):
        assert c.tick(k * 0.1, k * 0.01) is clk.Tick.STEP
    assert c.tick(2.0, 0.5) is clk.Tick.STALE
    assert c.tick(0.1, 0.6) is clk.Tick.STALE
    assert c.tick(0.2, 0.7) is clk.Tick.STALE
    assert c.tick(0.3, 0.8) is clk.Tick.RESET and c.last_s == 0.3


def test_liveness_is_lost_once_and_found_again() -> None:
    c = clk.TickClock()
    assert not c.live.check(100.0)  # never heard: not lost
    c.live.heard(0.0)
    assert not c.live.check(1.0) and c.live.check(2.0) and not c.live.check(3.0)
    assert c.live.heard(3.1)


# -- observations at their own time ---------------------------------------------------------


def test_an_observation_is_carried_along_the_prediction() -> None:
    cv = models.ConstantVelocity(0.01)
    x = np.array([10.0, 20.0, 8.0, 6.0])
    obs = Observation(1.05, (18.0, 26.0), (9.0, 9.0))
    moved = observation_at(cv, x, 1.0, obs, 1.1)
    assert moved.t_s == 1.1
    assert moved.z_m == pytest.approx((18.0 + 8 * 0.05, 26.0 + 6 * 0.05))
    assert moved.var_m2[0] == pytest.approx(9.0 + 0.01 * 0.05**3 / 3)
    late = observation_at(cv, x, 1.0, Observation(0.9, (9.2, 19.4), (9.0, 9.0)), 1.1)
    assert late.z_m == pytest.approx((9.2 + 1.6, 19.4 + 1.2))  # before the filter: 0.2 s on
    assert observation_at(cv, x, 1.0, obs, 1.05) is obs
    lti = models.PaperLTI(0.001, (8.0, 6.0), 0.01, 0.1)
    m = observation_at(lti, np.array([10.0, 20.0]), 1.0, obs, 1.1)
    assert m.z_m[0] == pytest.approx(18.0 + 0.05 * 8.0 - 10.0 * 0.001 * 0.5, abs=1e-3)


@pytest.mark.parametrize("dt_obs", [0.0, 0.03, 0.07, -0.05])
def test_carried_observation_matches_the_update_at_its_own_time(dt_obs: float) -> None:
    """Oracle: predict to the observation's time, update there, predict to the step (the
    exact filter) against carrying the observation to the step and updating there."""
    cv = models.ConstantVelocity(0.5)
    x0, P0 = np.array([0.0, 0.0, 8.0, 6.0]), np.diag([4.0, 4.0, 1.0, 1.0])
    t_f, t_step = 1.0, 1.1
    t_obs = t_step - 0.1 + dt_obs if dt_obs >= 0 else t_f + dt_obs
    z, R = np.array([0.9 + 8 * (t_obs - 1), 1.1 + 6 * (t_obs - 1)]), np.diag([9.0, 9.0])
    if t_obs >= t_f:
        exact = TrackFilter(cv, x0, P0, t_f)
        exact.predict_to(t_obs)
        exact.update(z, R)
        exact.predict_to(t_step)
        x_exact = exact.x
    else:  # late: the exact answer re-runs the filter from before the observation
        F_back = models.F(cv, t_obs - t_f)
        exact = TrackFilter(cv, F_back @ x0, P0, t_obs)
        exact.update(z, R)
        exact.predict_to(t_step)
        x_exact = exact.x
    carried = observation_at(cv, x0, t_f, Observation(t_obs, tuple(z), (9.0, 9.0)), t_step)
    f = TrackFilter(cv, x0, P0, t_f)
    f.predict_to(t_step)
    f.update(np.array(carried.z_m), np.diag(carried.var_m2))
    assert f.x[:2] == pytest.approx(x_exact[:2], abs=0.02)


def test_combine_is_the_information_weighted_mean() -> None:
    a = Observation(2.0, (1.0, 2.0), (1.0, 4.0))
    b = Observation(2.0, (3.0, 6.0), (1.0, 4.0))
    c = combine([a, b])
    assert c.z_m == (2.0, 4.0) and c.var_m2 == (0.5, 2.0)
    assert combine([a]) is a
    with pytest.raises(ValueError):
        combine([a, Observation(2.1, (0, 0), (1, 1))])


# -- the tracking protocol, free-running -----------------------------------------------


def _free(uav: int = 1) -> Tracking:
    return Tracking(load_scenario(PAPER), uav, free=True)


def test_free_tracking_fuses_off_grid_and_late_observations() -> None:
    tr = _free()
    wall0 = 1000.0
    arrivals = []
    for k in range(1, 60):
        t_obs = k * 0.1 - 0.037  # the sensor's own schedule, off the step grid
        late = k % 7 == 0  # every 7th comes after its step has run
        arrivals.append((wall0 + t_obs + (0.15 if late else 0.002),
                         Observation(t_obs, (8.0 * t_obs, 6.0 * t_obs), (9.0, 9.0))))
    late_fed = sum(k % 7 == 0 for k in range(1, 60))
    steps = 0
    for now in np.arange(wall0, wall0 + 6.2, 0.005):
        while arrivals and arrivals[0][0] <= now:
            tr.observation(arrivals.pop(0)[1], now)
        t = tr.clock.due(now)  # the shell steps when the clock says
        if t is not None:
            tr.step(t, now)
            steps += 1
            for out in tr.drain():  # neighbours are silent: every round times out
                if isinstance(out, Timer):
                    tr.grace(out.key)
    f = tr.follower
    assert steps >= 55
    assert tr.counters["late"] == 0  # nothing dropped
    assert tr.counters["carried_late"] >= late_fed - 2
    assert f.counters.observations_used >= 50
    x = f.final.x
    assert np.hypot(x[0] - 8.0 * f.final.t_s, x[1] - 6.0 * f.final.t_s) < 1.0


def test_free_tracking_emits_round_messages_and_the_final_on_its_grid() -> None:
    tr = _free(uav=2)
    tr.observation(Observation(0.48, (3.84, 2.88), (9.0, 9.0)), 10.0)
    t = tr.clock.due(10.0 + 0.02 + 0.03 + 0.001)
    assert t == 0.5
    tr.step(t, 10.051)
    out = tr.drain()
    first = out[0]
    assert isinstance(first, Emit) and first.first and first.message.t_s == 0.5
    assert first.obs_wall == 10.0
    assert any(isinstance(o, Timer) for o in out)
    while tr.follower.in_step:
        tr.grace((tr.follower.t_s, tr.follower.stage))
    finals = [o for o in tr.drain() if isinstance(o, Emit) and o.message.is_final]
    assert len(finals) == 1 and finals[0].obs_wall == 10.0


def test_lockstep_tracking_drops_an_observation_of_another_tick() -> None:
    tr = Tracking(load_scenario(PAPER), 1, free=False)
    tr.tick(0.1, 0.0)
    tr.observation(Observation(0.25, (1.0, 1.0), (9.0, 9.0)), 0.01)
    tr.tick(0.2, 0.02)
    assert tr.counters["late"] == 1
    tr.observation(Observation(0.1, (1.0, 1.0), (9.0, 9.0)), 0.03)  # its step is past
    assert tr.counters["late"] == 2
    assert not any(isinstance(o, Alarm) for o in tr.drain())


def test_the_lockstep_announcement_turns_the_round_timer_into_a_dead_hub_guard() -> None:
    from companion.tracking import GRACE_MIN_S, LOCKSTEP_GRACE_S

    def first_timer(announce: bool) -> Timer:
        tr = Tracking(load_scenario(PAPER), 1, free=False)
        if announce:  # what the simulator puts ahead of the first tick: ends no round
            tr.sync(0.0, FINAL_STAGE)
        tr.tick(0.1, 0.0)
        tr.pump()
        assert tr.follower.in_step and tr.counters["rounds_synced"] == 0
        return next(o for o in tr.drain() if isinstance(o, Timer))

    told, untold = first_timer(True), first_timer(False)
    assert told.key == (0.1, -1) and told.delay_s == LOCKSTEP_GRACE_S  # one a step
    assert untold.key == (0.1, 0) and untold.delay_s == GRACE_MIN_S  # one a round


# -- the shell, in-process (no socket) ---------------------------------------------------


def _node(**kw):
    from companion.config import CompanionConfig
    from companion.node import CompanionNode

    return CompanionNode(CompanionConfig(uav=1, scenario_path=str(PAPER), **kw),
                         load_scenario(PAPER))


def test_a_land_command_to_the_companion_is_acknowledged_and_lands() -> None:
    from fleettrack.mavlink import ids

    node = _node(clock="free")
    ap = mc.Codec(1, ids.AUTOPILOT_COMPONENT)
    hb = d.MAVLink_heartbeat_message(d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                     1 | ARMED_FLAG, 4, d.MAV_STATE_ACTIVE, 3)
    gpi = d.MAVLink_global_position_int_message(0, 0, 0, 120_000, 20_000, 0, 0, 0, 65535)
    ack = d.MAVLink_command_ack_message(d.MAV_CMD_SET_MESSAGE_INTERVAL, ACCEPTED, 0, 0, 1, 191)
    node.link.peer = ("127.0.0.1", 9)
    node.on_datagram(ap.encode(hb) + ap.encode(gpi), ("127.0.0.1", 9))
    streams = len(node.bringup.config.streams_hz)  # free: SYSTEM_TIME too, for its time base
    node.on_datagram(b"".join(ap.encode(ack) for _ in range(streams)), ("127.0.0.1", 9))
    for _ in range(3):
        node.on_datagram(ap.encode(hb) + ap.encode(gpi), ("127.0.0.1", 9))
    assert node.bringup.phase is Phase.FLY  # armed in GUIDED at 20 m: taken over as it is
    gcs = mc.Codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT)
    land = d.MAVLink_command_long_message(1, ids.COMPANION_COMPONENT, d.MAV_CMD_NAV_LAND, 0,
                                          0, 0, 0, 0, 0, 0, 0)
    node.on_datagram(gcs.encode(land), ("127.0.0.1", 14550))
    assert node.bringup.phase is Phase.LAND


def test_free_clock_takes_autopilot_telemetry_only_from_the_autopilot_link() -> None:
    from fleettrack.mavlink import ids

    node = _node(clock="free")
    node.link.peer = ("127.0.0.1", 9)
    ap = mc.Codec(1, ids.AUTOPILOT_COMPONENT)
    hb = d.MAVLink_heartbeat_message(d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                     1, 0, d.MAV_STATE_ACTIVE, 3)
    node.on_datagram(ap.encode(hb), ("127.0.0.1", 10))  # another port: not the link
    assert node.bringup.view.heartbeat_s is None
    node.on_datagram(ap.encode(hb), ("127.0.0.1", 9))
    assert node.bringup.view.heartbeat_s is not None


def test_a_vehicle_that_seems_down_is_put_in_land_before_the_disarm() -> None:
    """A SIGTERM as the take-off starts: the last EXTENDED_SYS_STATE still says ON_GROUND;
    a disarm at once would be refused in the air and leave it climbing in GUIDED."""
    v = Vehicle()
    v.run(3.0)
    v.b.on_extended_sys_state(d.MAV_LANDED_STATE_ON_GROUND)  # stale: lifting off
    v.b.request_exit(v.t)
    assert v.b.phase is Phase.LAND
    cmds = v.b.poll(v.t)
    assert _names(cmds) == [d.MAV_CMD_DO_SET_MODE] and cmds[0].params[:2] == (1, 9)
    v.answer(cmds[0])
    v.b.poll(v.t)
    assert v.b.phase is Phase.DISARM  # in LAND, down: now the disarm


@pytest.mark.io
def test_the_companion_lands_on_its_own_error_too(monkeypatch: pytest.MonkeyPatch) -> None:
    """A task's error ends the TaskGroup: the landing still comes before the exit."""
    import asyncio

    import companion.node as node_module

    node = _node(clock="free")
    node.bringup.on_heartbeat(0.0, ARMED_FLAG, 4)  # armed, 20 m up, in a restart
    node.bringup.on_global_position(120.0, 20.0)
    landed: list[float] = []

    async def nothing() -> None:
        return None

    async def land(timeout_s: float) -> None:
        landed.append(timeout_s)

    async def broken(stop, tasks) -> None:  # noqa: ANN001 - run_until_stopped's
        raise RuntimeError("a bug in a task")

    monkeypatch.setattr(node, "open", nothing)
    monkeypatch.setattr(node, "_land", land)
    monkeypatch.setattr(node_module, "run_until_stopped", broken)
    with pytest.raises(RuntimeError, match="a bug"):
        asyncio.run(node.run())
    assert landed == [node.cfg.land_timeout_s]


@pytest.mark.io
def test_a_lockstep_landing_whose_simulator_never_ticked_ends_after_the_silence(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A lockstep companion stopped while it starts (its simulator gone with the launcher)
    lands first and has never had a tick: its simulator counts as gone SIM_SILENT_S after
    the landing began, not after the whole landing timeout."""
    import asyncio
    import time

    import companion.node as node_module

    monkeypatch.setattr(node_module, "SIM_SILENT_S", 0.3)
    node = _node()
    assert not node.cfg.free and node.tracking.clock.live.last_wall is None

    async def land() -> float:
        t0 = time.perf_counter()
        async with asyncio.timeout(5.0):  # far less than the landing's own 30 s
            await node._land(30.0)
        return time.perf_counter() - t0

    took = asyncio.run(land())
    assert node.bringup.phase is not Phase.DONE  # nothing landed: it gave up on the sim
    assert 0.3 <= took < 2.0, took


def test_a_fleet_that_starts_in_the_air_is_landed_on_exit_before_anything_is_heard() -> None:
    b = Bringup(BringupConfig(ARDUCOPTER, starts_airborne=True))
    assert b.may_be_flying
    b.request_exit(0.0)  # SIGTERM before the autopilot's first word
    cmds = b.poll(0.0)
    assert b.phase is Phase.LAND and _names(cmds) == [d.MAV_CMD_DO_SET_MODE]
    assert cmds[0].params[:2] == (1, ARDUCOPTER.custom_mode("land"))
    assert _names(b.poll(1.1)) == [d.MAV_CMD_DO_SET_MODE]  # again, until it is heard
    b.on_heartbeat(1.2, 0, ARDUCOPTER.custom_mode("land"))  # down and disarmed
    b.poll(1.2)
    assert b.phase is Phase.DONE
    assert not Bringup(BringupConfig(ARDUCOPTER)).may_be_flying  # a plain one: on the ground
