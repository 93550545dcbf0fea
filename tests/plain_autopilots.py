"""Plain (non-lockstep) autopilots for the free-running companion tests: a real process.

`python tests/plain_autopilots.py --scenario S --n 8 --ports PORTS.json --tracks T.json`

Each vehicle drives the project's simulated multicopter (`fleettrack.core.autopilot`)
on this process's own monotonic clock, knowing nothing of the lockstep, and speaks
MAVLink on its own UDP port as ArduCopter SITL does on a telemetry port: it
streams only HEARTBEAT until a peer asks for more with SET_MESSAGE_INTERVAL,
answers whoever talked to it last, stamps time_boot_ms from its own boot, and
flies ArduCopter's rules: modes by number (STABILIZE 0, GUIDED 4, LAND 9), arming
only with a 3-D fix (after a short GPS warm-up), NAV_TAKEOFF only armed in
GUIDED on the ground, a climb at 2.5 m/s (WPNAV_SPEED_UP's default), setpoints
obeyed only armed, in GUIDED and airborne, LAND at 1 m/s and disarm on touchdown.

The ports it bound go to PORTS.json once it is ready; on SIGTERM it writes every
vehicle's track (unix time, east, north, altitude, mode, armed) to T.json.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleettrack.core.autopilot import SimulatedAutopilot
from fleettrack.core.types import Setpoint
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.mavlink.geo import Home
from fleettrack.scenario import load_scenario

d = mc.dialect
STABILIZE, GUIDED, LAND = 0, 4, 9
MODES = {0, 4, 5, 6, 9}
CLIMB_MPS, LAND_MPS = 2.5, 1.0
GPS_WARMUP_S = 1.0
PHYSICS_HZ = 50.0
HEALTH = d.MAV_SYS_STATUS_SENSOR_GPS | d.MAV_SYS_STATUS_AHRS


@dataclass
class Vehicle:
    uav: int
    ap: SimulatedAutopilot
    home: Home
    boot_s: float
    codec: mc.Codec
    alt_m: float = 0.0
    target_alt_m: float | None = None
    mode: int = STABILIZE
    armed: bool = False
    peer: Any = None
    intervals: dict[int, float] = field(default_factory=dict)  # msg id -> period s
    due: dict[int, float] = field(default_factory=dict)
    track: list[tuple[float, float, float, float, int, bool]] = field(default_factory=list)
    commands: list[tuple[float, int, int]] = field(default_factory=list)

    def boot_ms(self, now: float) -> int:
        return int((now - self.boot_s) * 1000)

    def gps_ok(self, now: float) -> bool:
        return now - self.boot_s >= GPS_WARMUP_S

    def airborne(self) -> bool:
        return self.alt_m > 0.5

    # -- commands ---------------------------------------------------------------

    def on_message(self, msg: Any, now: float) -> list[Any]:
        name = msg.get_type()
        if name == "COMMAND_LONG" and msg.target_system in (0, self.uav):
            result = self.command(msg.command, [msg.param1, msg.param2, msg.param3, msg.param4,
                                                msg.param5, msg.param6, msg.param7], now)
            self.commands.append((time.time(), msg.command, result))
            return [d.MAVLink_command_ack_message(msg.command, result, 0, 0,
                                                  msg.get_srcSystem(), msg.get_srcComponent())]
        if (name == "SET_POSITION_TARGET_GLOBAL_INT" and msg.target_system in (0, self.uav)
                and self.armed and self.mode == GUIDED and self.airborne()):
            e, n, _ = self.home.to_enu(msg.lat_int / 1e7, msg.lon_int / 1e7, 0.0)
            # the velocity is followed from the moment it arrived, as ArduCopter does
            self.ap.command_setpoint(Setpoint(now, (e, n), (msg.vy, msg.vx)), now)
            self.target_alt_m = msg.alt
        return []

    def command(self, cmd: int, p: list[float], now: float) -> int:
        if cmd == d.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            if interval_us <= 0:
                self.intervals.pop(msg_id, None)
            else:
                self.intervals[msg_id] = interval_us / 1e6
                self.due[msg_id] = now
            return d.MAV_RESULT_ACCEPTED
        if cmd == d.MAV_CMD_DO_SET_MODE:
            mode = int(p[1])
            if mode not in MODES:
                return d.MAV_RESULT_UNSUPPORTED
            self.mode = mode
            if mode != GUIDED:
                self.ap.setpoint = None
            return d.MAV_RESULT_ACCEPTED
        if cmd == d.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] >= 0.5:
                if not self.gps_ok(now):
                    return d.MAV_RESULT_FAILED  # PreArm: GPS not ready
                self.armed = True
            elif self.airborne():
                return d.MAV_RESULT_FAILED  # no disarming in flight
            else:
                self.armed, self.alt_m, self.target_alt_m = False, 0.0, None  # on the ground
            return d.MAV_RESULT_ACCEPTED
        if cmd == d.MAV_CMD_NAV_TAKEOFF:
            if not (self.armed and self.mode == GUIDED) or self.airborne():
                return d.MAV_RESULT_FAILED
            self.target_alt_m = p[6]
            return d.MAV_RESULT_ACCEPTED
        return d.MAV_RESULT_UNSUPPORTED

    # -- physics and telemetry --------------------------------------------------------

    def step(self, dt: float, now: float) -> None:
        if self.mode == LAND and self.armed:
            self.ap.setpoint = None
            self.alt_m = max(0.0, self.alt_m - LAND_MPS * dt)
            if self.alt_m == 0.0:
                self.armed = False  # touchdown: ArduCopter disarms by itself
        elif self.armed and self.target_alt_m is not None:
            err = self.target_alt_m - self.alt_m
            self.alt_m += max(-CLIMB_MPS * dt, min(CLIMB_MPS * dt, err))
        if self.airborne():
            self.ap.step(dt, now)
        self.ap.armed, self.ap.guided = self.armed, self.mode == GUIDED

    def telemetry(self, now: float) -> list[Any]:
        out = []
        if now >= self.due.get(-1, 0.0):  # HEARTBEAT at 1 Hz, always
            self.due[-1] = now + 1.0
            base = 1 | (d.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0) | (
                d.MAV_MODE_FLAG_GUIDED_ENABLED if self.mode == GUIDED else 0)
            out.append(d.MAVLink_heartbeat_message(
                d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode,
                d.MAV_STATE_ACTIVE if self.armed else d.MAV_STATE_STANDBY, 3))
        for msg_id, period in self.intervals.items():
            if now < self.due.get(msg_id, 0.0):
                continue
            self.due[msg_id] = self.due.get(msg_id, now) + period
            if self.due[msg_id] < now:
                self.due[msg_id] = now + period
            msg = self.stream(msg_id, now)
            if msg is not None:
                out.append(msg)
        return out

    def stream(self, msg_id: int, now: float) -> Any:
        (e, n), (ve, vn) = self.ap.position_m, self.ap.velocity_mps
        ms = self.boot_ms(now)
        ok = self.gps_ok(now)
        if msg_id == d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = self.home.from_enu(e, n, self.alt_m)
            return d.MAVLink_global_position_int_message(
                ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
                round(self.alt_m * 1000), round(vn * 100), round(ve * 100), 0, 65535)
        if msg_id == d.MAVLINK_MSG_ID_SYS_STATUS:
            return d.MAVLink_sys_status_message(HEALTH, HEALTH, HEALTH if ok else 0, 200,
                                                12600, -1, 90, 0, 0, 0, 0, 0, 0)
        if msg_id == d.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon, alt = self.home.from_enu(e, n, self.alt_m)
            return d.MAVLink_gps_raw_int_message(
                int((now - self.boot_s) * 1e6), 3 if ok else 1, round(lat * 1e7),
                round(lon * 1e7), round(alt * 1000), 80, 120, 0, 65535, 12 if ok else 3)
        if msg_id == d.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed = (d.MAV_LANDED_STATE_IN_AIR if self.airborne()
                      else d.MAV_LANDED_STATE_ON_GROUND)
            return d.MAVLink_extended_sys_state_message(d.MAV_VTOL_STATE_MC, landed)
        if msg_id == d.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return d.MAVLink_local_position_ned_message(ms, n, e, -self.alt_m, vn, ve, 0.0)
        return None


class _Link(asyncio.DatagramProtocol):
    def __init__(self, v: Vehicle):
        self.v = v
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: Any) -> None:
        now = time.monotonic()
        self.v.peer = addr  # SITL-like: answer whoever talked to it last
        for msg in self.v.codec.decode(data):
            for reply in self.v.on_message(msg, now):
                self.send(reply)

    def send(self, msg: Any) -> None:
        if self.transport is not None and self.v.peer is not None:
            self.transport.sendto(self.v.codec.encode(msg), self.v.peer)


async def main(a: argparse.Namespace) -> None:
    sc = load_scenario(a.scenario)
    home = Home(sc.home.lat_deg, sc.home.lon_deg, sc.home.alt_m)
    x0, _ = sc.prior()
    loop = asyncio.get_running_loop()
    links: dict[int, _Link] = {}
    for i in range(1, a.n + 1):
        angle = 2.0 * math.pi * (i - 1) / a.n  # on the ground under its first slot
        start = (float(x0[0]) + sc.radius_m * math.cos(angle),
                 float(x0[1]) + sc.radius_m * math.sin(angle))
        v = Vehicle(i, SimulatedAutopilot(i, start), home, time.monotonic(),
                    mc.Codec(i, ids.AUTOPILOT_COMPONENT))
        _, link = await loop.create_datagram_endpoint(lambda v=v: _Link(v),
                                                      local_addr=("127.0.0.1", 0))
        links[i] = link
    ports = {i: link.transport.get_extra_info("sockname")[1] for i, link in links.items()}
    Path(a.ports).write_text(json.dumps(ports))
    stop = asyncio.Event()
    loop.add_signal_handler(signal.SIGTERM, stop.set)
    loop.add_signal_handler(signal.SIGINT, stop.set)
    period = 1.0 / PHYSICS_HZ
    last = time.monotonic()
    next_track = last
    while not stop.is_set():
        await asyncio.sleep(max(0.0, last + period - time.monotonic()))
        now = time.monotonic()
        dt, last = now - last, now
        for link in links.values():
            v = link.v
            v.step(dt, now)
            for msg in v.telemetry(now):
                link.send(msg)
        if now >= next_track:
            next_track = now + 0.1
            wall = time.time()
            for link in links.values():
                v = link.v
                (e, n) = v.ap.position_m
                v.track.append((wall, e, n, v.alt_m, v.mode, v.armed))
    Path(a.tracks).write_text(json.dumps(
        {str(i): {"track": link.v.track, "commands": link.v.commands}
         for i, link in links.items()}))


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", required=True)
    p.add_argument("--n", type=int, required=True)
    p.add_argument("--ports", required=True, help="write the bound ports here (JSON)")
    p.add_argument("--tracks", required=True, help="write the tracks here on exit (JSON)")
    asyncio.run(main(p.parse_args()))
