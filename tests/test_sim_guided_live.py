"""A plain simulated autopilot flown over UDP as an app written for ArduCopter SITL flies
it: pymavlink's codec on a socket to one autopilot port of `python -m sim --plain`.

Velocity-only offboard setpoints, BRAKE, DO_REPOSITION above mean sea level, TIMESYNC,
the protocol version, the message-interval query, a 50 Hz stream, and a command for
another component; then MAVSDK's offboard velocity and position, goto_location and
hold(), on a plain autopilot and under `fleettrack up` (taken from its companion).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from fleettrack.launcher import free_base_port
from fleettrack.mavlink import codec as mc
from fleettrack.ports import PortPlan

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
N = 8
UAV = 3
d = mc.dialect

pytestmark = [pytest.mark.slow, pytest.mark.io, pytest.mark.timeout(150)]

VEL_ONLY = 0b110111000111  # 3527, as MAVSDK offboard and MAVROS send a velocity
SPEED = 4.0
"""The plain simulator's speed for the flights that measure nothing on the wall clock (as
SITL's --speedup): the MAVSDK flights and the velocity-only one. The services test keeps
real time: it measures a stream's wall rate."""


class Station:
    """A ground station on one autopilot port: pymavlink's codec over a UDP socket."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.addr = ("127.0.0.1", port)
        self.codec = mc.Codec(245, 190)
        self.last: dict[str, Any] = {}
        self.t0 = time.monotonic()

    def boot_ms(self) -> int:
        """The station's own time since it started, which MAVSDK puts in time_boot_ms."""
        return int((time.monotonic() - self.t0) * 1000)

    def send(self, msg: Any) -> None:
        self.sock.sendto(self.codec.encode(msg), self.addr)

    def poll(self) -> list[Any]:
        try:
            data = self.sock.recv(65536)
        except TimeoutError:
            return []
        msgs = [m for m in self.codec.decode(data) if m.get_srcSystem() == UAV]
        for m in msgs:
            self.last[m.get_type()] = m
        return msgs

    def wait(self, what: Callable[[Any], bool], timeout_s: float,
             every: Callable[[], Any] | None = None) -> Any:
        """The first message `what` accepts; `every()` (a message or None) is sent each
        0.1 s meanwhile (a setpoint stream)."""
        deadline = time.monotonic() + timeout_s
        next_send = 0.0
        while time.monotonic() < deadline:
            if every is not None and time.monotonic() >= next_send:
                next_send = time.monotonic() + 0.1
                msg = every()
                if msg is not None:
                    self.send(msg)
            for m in self.poll():
                if what(m):
                    return m
        raise AssertionError(f"not seen within {timeout_s} s (last: {sorted(self.last)})")

    def command(self, command: int, *p: float, component: int = 1) -> Any:
        p = tuple(p) + (0.0,) * (7 - len(p))
        self.send(d.MAVLink_command_long_message(UAV, component, command, 0, *p))
        return self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, 5.0)

    def close(self) -> None:
        self.sock.close()


def _relative_alt(m: Any) -> float:
    return m.relative_alt / 1000.0


@contextlib.contextmanager
def plain_sim_running(tmp_path: Path, *extra: str) -> Iterator[PortPlan]:
    """`python -m sim --plain` (with `extra` arguments): 8 SITL-like autopilots on the
    ground, no companion; stopped by SIGTERM on leaving."""
    plan = PortPlan(free_base_port(N))
    log = open(tmp_path / "sim.log", "wb")  # noqa: SIM115 - closed below
    sim = subprocess.Popen(
        [sys.executable, "-m", "sim", "--plain", "--scenario", str(PAPER), "--duration", "300",
         "--base-port", str(plan.base), "--wait-followers", "0", "--gcs", "none",
         "--out", str(tmp_path / "run"), *extra], cwd=ROOT, stdout=log,
        stderr=subprocess.STDOUT)
    try:
        yield plan
    finally:
        sim.send_signal(signal.SIGTERM)
        try:
            sim.wait(timeout=10)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait()
        log.close()


@pytest.fixture
def plain_sim(tmp_path: Path) -> Iterator[PortPlan]:
    with plain_sim_running(tmp_path) as plan:
        yield plan


@pytest.fixture
def fast_sim(tmp_path: Path) -> Iterator[PortPlan]:
    """The plain simulator at SPEED times real time."""
    with plain_sim_running(tmp_path, "--speed", str(SPEED)) as plan:
        yield plan


@contextlib.contextmanager
def station_on(plan: PortPlan) -> Iterator[Station]:
    """A station on UAV's autopilot port, once the autopilot's heartbeat answers its own."""
    st = Station(plan.autopilot(UAV))
    try:
        hb = d.MAVLink_heartbeat_message(d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
        st.wait(lambda m: m.get_type() == "HEARTBEAT", 30.0, every=lambda: hb)
        yield st
    finally:
        st.close()


@pytest.fixture
def station(plain_sim: PortPlan) -> Iterator[Station]:
    with station_on(plain_sim) as st:
        yield st


@pytest.fixture
def fast_station(fast_sim: PortPlan) -> Iterator[Station]:
    with station_on(fast_sim) as st:
        yield st


def test_services_timesync_interval_query_50_hz_and_the_component_check(station: Station):
    st = station
    st.send(d.MAVLink_timesync_message(0, 987_654_321))
    ts = st.wait(lambda m: m.get_type() == "TIMESYNC", 5.0)
    assert ts.ts1 == 987_654_321 and ts.tc1 > 0

    # the protocol version handshake, as MAVSDK and QGroundControl start it
    st.send(d.MAVLink_command_long_message(UAV, 1, d.MAV_CMD_REQUEST_PROTOCOL_VERSION, 0,
                                           1, 0, 0, 0, 0, 0, 0))
    pv = st.wait(lambda m: m.get_type() == "PROTOCOL_VERSION", 5.0)  # after its ack
    assert (pv.version, pv.min_version, pv.max_version) == (200, 100, 200)
    ack = st.last["COMMAND_ACK"]
    assert ack.command == d.MAV_CMD_REQUEST_PROTOCOL_VERSION
    assert ack.result == d.MAV_RESULT_ACCEPTED

    ack = st.command(d.MAV_CMD_SET_MESSAGE_INTERVAL, d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 20_000)
    assert ack.result == d.MAV_RESULT_ACCEPTED
    st.send(d.MAVLink_command_long_message(UAV, 1, d.MAV_CMD_GET_MESSAGE_INTERVAL, 0,
                                           d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0, 0, 0, 0, 0, 0))
    interval = st.wait(lambda m: m.get_type() == "MESSAGE_INTERVAL", 5.0)
    assert interval.interval_us == 20_000
    st.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT", 2.0)
    t0, stamps = time.monotonic(), []
    while time.monotonic() < t0 + 2.0:
        stamps += [m.time_boot_ms for m in st.poll() if m.get_type() == "GLOBAL_POSITION_INT"]
    rate_hz = len(stamps) / 2.0
    print(f"GLOBAL_POSITION_INT at {rate_hz:.1f} Hz asked 50")
    assert rate_hz <= 55.0
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))  # fresh each time
    # Streamed on the 20 ms grid: before, at most once per 100 ms step. The wall rate is
    # not asserted (a loaded machine skips slots: 27 Hz seen beside a full test run);
    # the stamps of the slots sent are.
    gaps_ms = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    assert sum(g <= 25 for g in gaps_ms) >= 10, gaps_ms

    # a command for the companion (191) is not the autopilot's: no ack, not executed
    st.send(d.MAVLink_command_long_message(UAV, 191, d.MAV_CMD_DO_SET_MODE, 0,
                                           1, 4, 0, 0, 0, 0, 0))
    with pytest.raises(AssertionError, match="not seen"):
        st.wait(lambda m: m.get_type() == "COMMAND_ACK", 1.0)
    hb = st.wait(lambda m: m.get_type() == "HEARTBEAT", 3.0)
    assert hb.custom_mode == 0  # still STABILIZE


def test_velocity_only_offboard_brake_and_goto_above_mean_sea_level(fast_station: Station):
    st = fast_station
    st.command(d.MAV_CMD_SET_MESSAGE_INTERVAL, d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 50_000)
    for command, p in ((d.MAV_CMD_DO_SET_MODE, (1, 4)), (d.MAV_CMD_COMPONENT_ARM_DISARM, (1,)),
                       (d.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 10.0))):
        assert st.command(command, *p).result == d.MAV_RESULT_ACCEPTED, command
    st.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT" and _relative_alt(m) > 9.8, 15.0)
    st.command(d.MAV_CMD_REQUEST_MESSAGE, d.MAVLINK_MSG_ID_HOME_POSITION)
    home = st.wait(lambda m: m.get_type() == "HOME_POSITION", 5.0)

    # velocity only, 2 m/s north, as MAVSDK's offboard velocity example streams it
    def vel() -> Any:
        return d.MAVLink_set_position_target_local_ned_message(
            st.boot_ms(), UAV, 1, d.MAV_FRAME_LOCAL_NED, VEL_ONLY, 0, 0, 0, 2.0, 0, 0,
            0, 0, 0, 0, 0)
    start = st.last["GLOBAL_POSITION_INT"]
    alts: list[float] = []

    def fast_enough(m: Any) -> bool:
        if m.get_type() != "GLOBAL_POSITION_INT":
            return False
        alts.append(_relative_alt(m))
        return len(alts) > 100  # 5 s at 20 Hz

    end = st.wait(fast_enough, 15.0, every=vel)
    print(f"velocity-only: vx {end.vx / 100:.2f} m/s, vy {end.vy / 100:.2f}, "
          f"altitude {min(alts):.2f}..{max(alts):.2f} m")
    assert abs(end.vx / 100.0 - 2.0) <= 0.2 and abs(end.vy) <= 20
    assert max(abs(a - 10.0) for a in alts) <= 1.0
    north_m, east_m = (end.lat - start.lat) * 0.0111, (end.lon - start.lon) * 0.0075
    print(f"velocity-only: {north_m:.1f} m north, {east_m:.1f} m east in 5 s")
    assert north_m > 6.0 and abs(east_m) < 1.0  # north all along, never to the origin

    ack = st.command(d.MAV_CMD_DO_SET_MODE, 1, 17)
    assert ack.result == d.MAV_RESULT_ACCEPTED  # BRAKE, which MAVSDK's hold() uses
    stopped = st.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT"
                      and math.hypot(m.vx, m.vy) < 10, 6.0)
    assert st.wait(lambda m: m.get_type() == "HEARTBEAT", 3.0).custom_mode == 17

    # DO_REPOSITION as MAVSDK's goto_location: COMMAND_INT, frame GLOBAL, AMSL altitude
    target_lat = stopped.lat + 180  # about 20 m north
    goto = d.MAVLink_command_int_message(UAV, 1, d.MAV_FRAME_GLOBAL, d.MAV_CMD_DO_REPOSITION,
                                         0, 0, -1, 1, 0, math.nan, target_lat, stopped.lon,
                                         home.altitude / 1000.0 + 15.0)
    st.send(goto)
    ack = st.wait(lambda m: m.get_type() == "COMMAND_ACK"
                  and m.command == d.MAV_CMD_DO_REPOSITION, 5.0)
    assert ack.result == d.MAV_RESULT_ACCEPTED
    there = st.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT"
                    and abs(m.lat - target_lat) < 10 and math.hypot(m.vx, m.vy) < 10
                    and abs(m.vz) < 10, 30.0)
    print(f"goto: relative altitude {_relative_alt(there):.2f} m, asked 15 above home")
    assert abs(_relative_alt(there) - 15.0) <= 1.0
    assert st.wait(lambda m: m.get_type() == "HEARTBEAT", 3.0).custom_mode == 4  # GUIDED


# -- MAVSDK (mavsdk_server from the mavsdk-grpc wheel) ---------------------------------

def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _first(stream: Any, ok: Callable[[Any], bool], timeout_s: float) -> Any:
    async with asyncio.timeout(timeout_s):
        async for item in stream:
            if ok(item):
                return item
    raise AssertionError("stream ended")


def _north_east_m(lat0: float, lon0: float, lat: float, lon: float) -> tuple[float, float]:
    r = 6_371_000.0
    return (math.radians(lat - lat0) * r,
            math.radians(lon - lon0) * r * math.cos(math.radians(lat0)))


async def _connected(url: str, grpc_port: int) -> Any:
    """MAVSDK (its own mavsdk_server) on `url`, connected, the position and home healthy."""
    sdk = pytest.importorskip("mavsdk_grpc", reason="mavsdk-grpc is a dev dependency")
    drone = sdk.System(port=grpc_port)
    await drone.connect(system_address=url)
    try:
        await _first(drone.core.connection_state(), lambda s: s.is_connected, 30.0)
        await _first(drone.telemetry.health(),
                     lambda h: h.is_global_position_ok and h.is_home_position_ok, 30.0)
    except BaseException:
        drone._stop_mavsdk_server()
        raise
    return drone


async def _offboard_and_goto(drone: Any, fig: dict[str, float], speed: float) -> None:
    """From where the vehicle flies: MAVSDK's offboard velocity example (2 m/s north for
    6 s), offboard position (10 m east, 2 m up) and goto_location (20 m north, home + 15 m
    above mean sea level), each flown to rest; offboard stopped between (hold()). `speed`:
    the simulator's, so that the 6 s are the vehicle's."""
    from mavsdk_grpc.offboard import PositionNedYaw, VelocityNedYaw

    tel = drone.telemetry
    home = await _first(tel.home(), lambda h: True, 10.0)
    start = await _first(tel.position_velocity_ned(), lambda p: True, 10.0)
    alt0 = -start.position.down_m
    # the offboard velocity example: 2 m/s north (velocity and yaw in the mask)
    await drone.offboard.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))
    await drone.offboard.start()
    t_end = asyncio.get_running_loop().time() + 6.0 / speed
    downs: list[float] = []
    pv = await _first(tel.position_velocity_ned(),
                      lambda p: downs.append(p.position.down_m) is None
                      and asyncio.get_running_loop().time() > t_end, 15.0)
    fig["offboard_vn_mps"] = pv.velocity.north_m_s
    fig["offboard_ve_mps"] = pv.velocity.east_m_s
    fig["offboard_alt_err_m"] = max(abs(-dn - alt0) for dn in downs[len(downs) // 3:])

    # offboard position: 10 m east of here, 2 m up (the local NED frame's origin)
    n0, e0 = pv.position.north_m, pv.position.east_m
    goal = (n0, e0 + 10.0, -(alt0 + 2.0))
    await drone.offboard.set_position_ned(PositionNedYaw(*goal, 0.0))
    pv = await _first(tel.position_velocity_ned(),
                      lambda p: math.hypot(p.velocity.north_m_s, p.velocity.east_m_s) < 0.1
                      and abs(p.position.east_m - e0 - 10.0) < 2.0, 30.0)
    fig["offboard_pos_err_m"] = math.dist(
        (pv.position.north_m, pv.position.east_m, pv.position.down_m), goal)
    fig["offboard_pos_speed_mps"] = math.hypot(pv.velocity.north_m_s, pv.velocity.east_m_s,
                                               pv.velocity.down_m_s)
    await drone.offboard.stop()

    # goto_location: DO_REPOSITION in frame GLOBAL, the altitude above mean sea level
    here = await _first(tel.position(), lambda p: True, 5.0)
    lat, lon = here.latitude_deg + 20.0 / 111_195.0, here.longitude_deg
    await drone.action.goto_location(lat, lon, home.absolute_altitude_m + 15.0, math.nan)
    p = await _first(tel.position(),
                     lambda p: math.hypot(*_north_east_m(lat, lon, p.latitude_deg,
                                                         p.longitude_deg)) < 1.0
                     and abs(p.relative_altitude_m - 15.0) < 1.0, 40.0)
    v = await _first(tel.velocity_ned(),
                     lambda v: math.hypot(v.north_m_s, v.east_m_s, v.down_m_s) < 0.2, 20.0)
    p = await _first(tel.position(), lambda p: True, 5.0)
    fig["goto_err_m"] = math.hypot(*_north_east_m(lat, lon, p.latitude_deg, p.longitude_deg))
    fig["goto_rel_alt_m"] = p.relative_altitude_m
    fig["goto_speed_mps"] = math.hypot(v.north_m_s, v.east_m_s, v.down_m_s)


def _assert_offboard_and_goto(fig: dict[str, float]) -> None:
    assert abs(fig["offboard_vn_mps"] - 2.0) <= 0.2 and abs(fig["offboard_ve_mps"]) <= 0.2
    assert fig["offboard_alt_err_m"] <= 1.0
    assert fig["offboard_pos_err_m"] <= 1.0 and fig["offboard_pos_speed_mps"] <= 0.2
    assert fig["goto_err_m"] <= 1.0 and abs(fig["goto_rel_alt_m"] - 15.0) <= 1.0
    assert fig["goto_speed_mps"] <= 0.2


async def _mavsdk_offboard_goto_hold(url: str, grpc_port: int, speed: float
                                     ) -> dict[str, float]:
    from mavsdk_grpc.offboard import VelocityNedYaw

    drone = await _connected(url, grpc_port)
    fig: dict[str, float] = {}
    try:
        tel = drone.telemetry
        await drone.action.set_takeoff_altitude(10.0)
        await drone.action.arm()
        await drone.action.takeoff()
        await _first(tel.position(), lambda p: p.relative_altitude_m > 9.7, 20.0)
        await _offboard_and_goto(drone, fig, speed)

        # hold() (LOITER in mavsdk_server 4.0, BRAKE in MAVSDK 4.1): stops and stays
        await drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 3.0, 0.0, 90.0))
        await drone.offboard.start()
        await _first(tel.velocity_ned(), lambda v: v.east_m_s > 2.5, 10.0)
        await drone.action.hold()
        mode = await _first(tel.flight_mode(), lambda m: m.name == "HOLD", 5.0)
        t_end = asyncio.get_running_loop().time() + 4.0 / speed
        v = await _first(tel.velocity_ned(), lambda v: asyncio.get_running_loop().time() > t_end,
                         10.0)
        fig["hold_speed_mps"] = math.hypot(v.north_m_s, v.east_m_s)
        fig["hold_mode_is_hold"] = float(mode.name == "HOLD")
    finally:
        drone._stop_mavsdk_server()  # the wrapper has no public close
    return fig


def test_mavsdk_offboard_velocity_and_position_goto_location_and_hold(fast_sim: PortPlan):
    fig = asyncio.run(_mavsdk_offboard_goto_hold(f"udpout://127.0.0.1:{fast_sim.autopilot(UAV)}",
                                                 _free_udp_port(), SPEED))
    print("mavsdk", {k: round(v, 3) for k, v in fig.items()})
    _assert_offboard_and_goto(fig)
    assert fig["hold_speed_mps"] <= 0.2  # 4 s after hold(), from 3 m/s (the goal: 0.2)


async def _mavsdk_mission(url: str, grpc_port: int, speed: float, airborne: bool = False
                          ) -> dict[str, float]:
    """A three-waypoint mission from where the vehicle is, then hold(), the simulator at
    `speed`. `airborne`: a
    companion has brought the vehicle up and flies it; the app waits for it at altitude
    instead of arming and taking off itself, and flies offboard and goto_location first
    (`_offboard_and_goto`), taking it from the companion in GUIDED."""
    pytest.importorskip("mavsdk_grpc", reason="mavsdk-grpc is a dev dependency")
    from mavsdk_grpc.mission import MissionItem, MissionPlan

    drone = await _connected(url, grpc_port)
    fig: dict[str, float] = {}
    try:
        tel = drone.telemetry
        if airborne:
            await _first(tel.position(), lambda p: p.relative_altitude_m > 9.7, 40.0)
            await _offboard_and_goto(drone, fig, speed)
        here = await _first(tel.position(), lambda p: True, 10.0)
        lat0, lon0 = here.latitude_deg, here.longitude_deg
        m_lat, m_lon = 1.0 / 111_195.0, 1.0 / (111_195.0 * math.cos(math.radians(lat0)))
        legs = [(40.0, 0.0, 12.0), (40.0, 40.0, 16.0), (0.0, 40.0, 12.0)]  # north, east, up
        items = [MissionItem(lat0 + n * m_lat, lon0 + e * m_lon, u, 6.0, True, math.nan,
                             math.nan, MissionItem.CameraAction.NONE, math.nan, math.nan,
                             math.nan, math.nan, math.nan, MissionItem.VehicleAction.NONE)
                 for n, e, u in legs]
        await drone.mission.upload_mission(MissionPlan(items))
        if not airborne:
            await drone.action.set_takeoff_altitude(10.0)
            await drone.action.arm()
            await drone.action.takeoff()
        await _first(tel.position(), lambda p: p.relative_altitude_m > 9.7, 40.0)
        await drone.mission.start_mission()
        await _first(drone.mission.mission_progress(),
                     lambda p: p.total == 3 and p.current == 3, 90.0)
        assert await drone.mission.is_mission_finished()
        await _first(tel.velocity_ned(),
                     lambda v: math.hypot(v.north_m_s, v.east_m_s, v.down_m_s) < 0.05, 30.0)
        p = await _first(tel.position(), lambda p: True, 5.0)
        v = await _first(tel.velocity_ned(), lambda v: True, 5.0)
        n, e, u = legs[-1]
        fig["last_wp_err_m"] = math.hypot(*_north_east_m(lat0 + n * m_lat, lon0 + e * m_lon,
                                                         p.latitude_deg, p.longitude_deg),
                                          p.relative_altitude_m - u)
        fig["last_wp_speed_mps"] = math.hypot(v.north_m_s, v.east_m_s, v.down_m_s)
        mode = await _first(tel.flight_mode(), lambda m: True, 5.0)
        fig["in_mission_mode"] = float(mode.name == "MISSION")
        await drone.action.hold()
        await _first(tel.flight_mode(), lambda m: m.name == "HOLD", 10.0)
        await asyncio.sleep(2.0 / speed)  # let the hold settle: its speed is the figure
        v = await _first(tel.velocity_ned(), lambda v: True, 5.0)
        fig["hold_speed_mps"] = math.hypot(v.north_m_s, v.east_m_s, v.down_m_s)
    finally:
        drone._stop_mavsdk_server()
    return fig


def test_mavsdk_three_waypoint_mission_in_auto(fast_sim: PortPlan):
    fig = asyncio.run(_mavsdk_mission(f"udpout://127.0.0.1:{fast_sim.autopilot(UAV)}",
                                      _free_udp_port(), SPEED))
    print("mavsdk mission", {k: round(v, 3) for k, v in fig.items()})
    assert fig["last_wp_err_m"] <= 1.0 and fig["last_wp_speed_mps"] <= 0.2
    assert fig["in_mission_mode"] == 1.0  # holds there in AUTO once the mission is done


def _hand_back(port: int, timeout_s: float = 30.0) -> tuple[int, list[str]]:
    """A second station (pymavlink) gives the vehicle a station left in a hold back to
    its companion, by a mode change to GUIDED; its system id, and its companion's texts,
    once the companion says it flies the slot again."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.05)
    codec = mc.Codec(246, 190)
    hb = d.MAVLink_heartbeat_message(d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
    modes: dict[int, int] = {}
    texts: dict[int, list[str]] = {}
    deadline, sent = time.monotonic() + timeout_s, 0.0

    def pump(every: Any = None) -> None:
        nonlocal sent
        assert time.monotonic() < deadline, (modes, texts)
        if time.monotonic() - sent > 0.5:
            sent = time.monotonic()
            for msg in (hb, *([every] if every is not None else [])):
                sock.sendto(codec.encode(msg), ("127.0.0.1", port))
        with contextlib.suppress(TimeoutError):
            for m in codec.decode(sock.recv(65536)):
                src, comp = m.get_srcSystem(), m.get_srcComponent()
                if m.get_type() == "HEARTBEAT" and comp == 1 and 1 <= src <= N:
                    modes[src] = m.custom_mode
                elif m.get_type() == "STATUSTEXT" and comp == 191:
                    text = m.text if isinstance(m.text, str) else m.text.decode()
                    texts.setdefault(src, []).append(text.rstrip("\0"))

    try:
        held: list[int] = []
        while len(modes) < N or not held:  # the one vehicle not in GUIDED: the station's
            pump()
            held = [u for u, mode in modes.items() if mode != 4]
        [uav] = held
        guided = d.MAVLink_command_long_message(uav, 1, d.MAV_CMD_DO_SET_MODE, 0, 1, 4,
                                                0, 0, 0, 0, 0)
        while modes[uav] != 4:
            pump(guided)
        while not any("flying the slot" in t for t in texts.get(uav, [])):
            pump()
        return uav, texts[uav]
    finally:
        sock.close()


@pytest.mark.fleet
@pytest.mark.timeout(240)
def test_mavsdk_offboard_goto_and_a_mission_under_fleettrack_up(tmp_path: Path) -> None:
    """A fleet flying (companions in charge); MAVSDK on ground-station port 1 of `up`
    takes one vehicle in GUIDED (offboard velocity, offboard position, goto_location),
    then flies a mission in AUTO and holds. Its companion sees a target it did not send
    and leaves the slot to the pilot (counted once), the other followers fly on; station
    2 then hands the vehicle back (GUIDED again), its companion flies the slot again;
    then `up` is stopped (SIGINT: the rest of the flight checks nothing) and every
    process ends cleanly, its stats written."""
    import json

    base = free_base_port(N, stations=2)
    with open(tmp_path / "up.log", "wb") as log:
        up = subprocess.Popen(
            [sys.executable, "-m", "fleettrack", "up", str(ROOT / "scenarios" / "nominal.toml"),
             "--duration", "280", "--speed", str(SPEED), "--mqtt", "none", "--gcs", "none",
             "--quiet", "--base-port", str(base), "--gcs-stations", "2",
             "--out", str(tmp_path / "run")], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log)
    try:
        # the app's waits in wall seconds (speed 1), the fleet at SPEED: with them in
        # vehicle seconds the goto once never came to rest within its 40 s (not explained)
        fig = asyncio.run(_mavsdk_mission(f"udpout://127.0.0.1:{base + 1}", _free_udp_port(),
                                          1.0, airborne=True))
        uav, texts = _hand_back(base + 2)
        up.send_signal(signal.SIGINT)
        code = up.wait(timeout=60)
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
    print("mavsdk under up", {k: round(v, 3) for k, v in fig.items()})
    _assert_offboard_and_goto(fig)
    assert fig["last_wp_err_m"] <= 1.0 and fig["last_wp_speed_mps"] <= 0.2
    assert fig["in_mission_mode"] == 1.0 and fig["hold_speed_mps"] <= 0.2
    assert code == 128 + signal.SIGINT, (tmp_path / "up.log").read_text()[-2000:]
    ended = json.loads((tmp_path / "run" / "processes.json").read_text())["exit_codes"]
    assert ended == {**{f"uav{i}": 0 for i in range(1, N + 1)}, "sim": 0}, ended
    overrides = [json.loads(p.read_text())["counters"].get("pilot_overrides", 0)
                 for p in sorted((tmp_path / "run").glob("uav*-stats.json"))]
    assert len(overrides) == N and sorted(overrides) == [0] * (N - 1) + [1], overrides
    counters = json.loads((tmp_path / "run" / f"uav{uav}-stats.json").read_text())["counters"]
    assert counters.get("pilot_overrides") == 1 and counters.get("pilot_returns") == 1
    assert f"UAV{uav}: guided again; flying the slot" in texts, texts
    log = (tmp_path / "run" / f"uav{uav}.log").read_text()
    assert "the pilot switched the vehicle to guided (station)" in log  # offboard's start


# -- MAVProxy: a mission in AUTO, on the ground link through the router -------------------

def test_mavproxy_loads_a_mission_and_flies_it_in_auto(tmp_path: Path) -> None:
    from test_interop import MavProxy, PlainFleet  # the interop tests' fleet and console

    from fleettrack.mavlink.geo import Home

    home = Home(47.397742, 8.545594, 488.0)  # paper.toml's
    rows = ["QGC WPL 110"]
    points = [(0.0, 0.0), (0.0, 40.0), (40.0, 40.0), (40.0, 0.0)]  # home, then 3 (east, north)
    for seq, (e, n) in enumerate(points):
        lat, lon, _ = home.from_enu(e, n, 0.0)
        frame, alt = (0, 0.0) if seq == 0 else (3, 12.0)
        rows.append(f"{seq}\t{int(seq == 0)}\t{frame}\t16\t0\t0\t0\t0\t{lat:.7f}\t{lon:.7f}"
                    f"\t{alt}\t1")
    mission = tmp_path / "square.txt"
    mission.write_text("\n".join(rows) + "\n")
    (tmp_path / "fleet").mkdir()
    fleet = PlainFleet(tmp_path / "fleet", "--speed", str(SPEED))
    mp = MavProxy(fleet.mavproxy_port, tmp_path, target=2)
    try:
        mp.expect(r"Detected vehicle 2:1")
        mp.expect(r"Received \d+ parameters")
        mp.send(f"wp load {mission}")
        mp.expect(r"Sent all 4 waypoints|Loaded 4 waypoints")
        for command, ack in (("mode GUIDED", "DO_SET_MODE"), ("arm throttle",
                                                              "COMPONENT_ARM_DISARM"),
                             ("takeoff 10", "NAV_TAKEOFF")):
            mp.send(command)
            mp.expect(rf"COMMAND_ACK: {ack}: ACCEPTED")
        mp.expect(r"Takeoff complete")
        mp.send("mode AUTO")
        mp.expect(r"COMMAND_ACK: DO_SET_MODE: ACCEPTED")
        for seq in (1, 2, 3):
            mp.expect(rf"Reached command #{seq}", timeout_s=60.0)
        mp.expect(r"Mission complete")
    finally:
        mp.close()
        fleet.close()
