"""Real ground stations against the simulated autopilots: MAVProxy (headless) and MAVSDK
(mavsdk_server from the mavsdk-grpc wheel), both installed by the dev extras.

One simulator with plain (SITL-like) autopilots and 8 vehicles sends its ground link to
a `fleettrack.router.UdpRouter`; MAVProxy listens on one router output, MAVSDK connects
to the router's listening port, both at once. MAVSDK also connects straight to one
autopilot port, as to SITL.
"""

from __future__ import annotations

import asyncio
import dataclasses
import queue
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from fleettrack.launcher import free_base_port
from fleettrack.mavlink import codec as mc
from fleettrack.ports import PortPlan
from fleettrack.router import UdpRouter

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
N = 8

pytestmark = [pytest.mark.slow, pytest.mark.fleet, pytest.mark.timeout(150)]


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class PlainFleet:
    def __init__(self, tmp: Path, *extra: str):
        self.tmp = tmp
        self.plan = PortPlan(free_base_port(N))
        self.fleet_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.fleet_sock.bind(("127.0.0.1", 0))
        self.mavproxy_port = _free_udp_port()
        self.router = UdpRouter(self.fleet_sock, [("127.0.0.1", self.mavproxy_port)])
        self.listen_port = self.router.ground_sock.getsockname()[1]
        self.router.start()
        self.log = open(tmp / "sim.log", "wb")  # noqa: SIM115 - closed in close()
        self.sim = subprocess.Popen(
            [sys.executable, "-m", "sim", "--plain", "--scenario", str(PAPER),
             "--duration", "300", "--base-port", str(self.plan.base), "--wait-followers", "0",
             "--gcs", f"udp:127.0.0.1:{self.fleet_sock.getsockname()[1]}",
             "--out", str(tmp / "run"), *extra],
            cwd=ROOT, stdout=self.log, stderr=subprocess.STDOUT)

    def close(self) -> None:
        self.sim.send_signal(signal.SIGTERM)
        try:
            self.sim.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.sim.kill()
            self.sim.wait()
        self.router.stop()
        self.fleet_sock.close()
        self.log.close()


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PlainFleet]:
    f = PlainFleet(tmp_path_factory.mktemp("interop"))
    yield f
    f.close()


@pytest.fixture
def fresh(tmp_path: Path) -> Iterator[PlainFleet]:
    """A fleet of its own: every vehicle still on the ground, whichever one a tool picks."""
    f = PlainFleet(tmp_path)
    yield f
    f.close()


class MavProxy:
    """MAVProxy on a pipe: commands in, its console lines out (awaited by pattern)."""

    def __init__(self, port: int, cwd: Path, target: int):
        exe = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent))
        assert exe is not None, "MAVProxy is a dev dependency: pip install -e '.[dev]'"
        self.p = subprocess.Popen(
            [sys.executable, exe, f"--master=udpin:127.0.0.1:{port}",
             f"--target-system={target}", f"--state-basedir={cwd}"],
            cwd=cwd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.put(line)

    def send(self, command: str) -> None:
        assert self.p.stdin is not None
        self.p.stdin.write(command + "\n")
        self.p.stdin.flush()

    def expect(self, pattern: str, timeout_s: float = 45.0) -> re.Match[str]:
        deadline = time.monotonic() + timeout_s
        rx = re.compile(pattern)
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                break
            self.seen.append(line)
            m = rx.search(line)
            if m:
                return m
        raise AssertionError(f"MAVProxy never printed /{pattern}/; last lines:\n"
                             + "".join(self.seen[-30:]))

    def close(self) -> None:
        self.p.terminate()
        try:
            self.p.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
        for pipe in (self.p.stdin, self.p.stdout):
            if pipe is not None:
                pipe.close()


def test_mavproxy_mode_arm_takeoff_and_link_without_loss(fresh: PlainFleet,
                                                          tmp_path: Path) -> None:
    mp = MavProxy(fresh.mavproxy_port, tmp_path, target=2)
    try:
        mp.expect(r"Detected vehicle 2:1")
        mp.expect(r"Received \d+ parameters")
        mp.send("mode GUIDED")
        mp.expect(r"COMMAND_ACK: DO_SET_MODE: ACCEPTED")
        mp.send("arm throttle")
        mp.expect(r"COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED")
        mp.send("takeoff 8")
        mp.expect(r"COMMAND_ACK: NAV_TAKEOFF: ACCEPTED")
        mp.expect(r"Takeoff complete")
        mp.send("link")
        m = mp.expect(r"link 1 OK \((\d+) packets.*?(\d+) lost, ([\d.]+)% loss")
        assert int(m.group(1)) > 500
        assert int(m.group(2)) == 0 and float(m.group(3)) == 0.0
        assert not any("Detected vehicle 255" in line or "Detected vehicle 245" in line
                       for line in mp.seen)  # nothing echoed
    finally:
        mp.close()


def _mavsdk():
    return pytest.importorskip("mavsdk_grpc", reason="mavsdk-grpc is a dev dependency")


async def _mavsdk_session(url: str, grpc_port: int) -> dict[str, float]:
    System = _mavsdk().System
    drone = System(port=grpc_port)
    await drone.connect(system_address=url)
    try:
        return await _fly(drone)
    finally:
        drone._stop_mavsdk_server()  # the wrapper has no public close


async def _fly(drone) -> dict[str, float]:
    figures: dict[str, float] = {}
    async with asyncio.timeout(60):
        async for state in drone.core.connection_state():
            if state.is_connected:
                break
        t0 = time.monotonic()
        async for health in drone.telemetry.health():
            if health.is_global_position_ok and health.is_home_position_ok:
                break
        figures["health_s"] = time.monotonic() - t0
        async for home in drone.telemetry.home():
            assert abs(home.latitude_deg - 47.3977) < 0.01
            break
        async for gps in drone.telemetry.gps_info():
            assert gps.num_satellites >= 8
            break
        async for battery in drone.telemetry.battery():
            assert 90 <= battery.remaining_percent <= 100 and battery.voltage_v > 14
            break
        version = await drone.info.get_version()
        assert version.flight_sw_major == 4
        t0 = time.monotonic()
        assert await drone.param.get_param_float("WPNAV_SPEED") > 0
        figures["param_get_s"] = time.monotonic() - t0
        await drone.param.set_param_float("FOLL_DIST_MAX", 42.0)
        assert await drone.param.get_param_float("FOLL_DIST_MAX") == 42.0
        t0 = time.monotonic()
        params = await drone.param.get_all_params()
        figures["param_list_s"] = time.monotonic() - t0
        assert len(params.float_params) + len(params.int_params) >= 40
        t0 = time.monotonic()
        assert await drone.mission_raw.download_mission() == []
        figures["mission_s"] = time.monotonic() - t0
        await drone.action.set_takeoff_altitude(6.0)
        await drone.action.arm()
        await drone.action.takeoff()
        async for pos in drone.telemetry.position():
            if pos.relative_altitude_m > 5.0:
                break
        await drone.action.hold()
        async for mode in drone.telemetry.flight_mode():
            if mode.name == "HOLD":
                break
        await drone.action.land()
    return figures


def _run_mavsdk(url: str) -> dict[str, float]:
    figures = asyncio.run(_mavsdk_session(url, _free_udp_port()))
    assert figures["health_s"] <= 5.0
    assert figures["param_get_s"] <= 1.0 and figures["param_list_s"] <= 5.0
    assert figures["mission_s"] <= 1.0
    return figures


def test_mavsdk_through_the_router_while_mavproxy_is_on(fresh: PlainFleet,
                                                         tmp_path: Path) -> None:
    mp = MavProxy(fresh.mavproxy_port, tmp_path, target=1)
    try:
        mp.expect(r"Detected vehicle 1:1")
        figures = _run_mavsdk(f"udpout://127.0.0.1:{fresh.listen_port}")
        print("mavsdk via router", figures)
        mp.send("link")
        m = mp.expect(r"link 1 OK .*?(\d+) lost, ([\d.]+)% loss")
        assert int(m.group(1)) == 0
    finally:
        mp.close()


def test_mavsdk_straight_to_one_autopilot_port(fresh: PlainFleet) -> None:
    figures = _run_mavsdk(f"udpout://127.0.0.1:{fresh.plan.autopilot(5)}")
    print("mavsdk direct", figures)


def test_a_station_hears_the_fleet_but_never_its_own_packets(fleet: PlainFleet) -> None:
    codec = mc.Codec(254, 190)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
        gcs.bind(("127.0.0.1", 0))
        gcs.settimeout(0.5)
        hb = mc.dialect.MAVLink_heartbeat_message(mc.dialect.MAV_TYPE_GCS,
                                                  mc.dialect.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
        systems: set[int] = set()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not set(range(1, N + 1)) <= systems:
            gcs.sendto(codec.encode(hb), ("127.0.0.1", fleet.listen_port))
            try:
                data = gcs.recv(65536)
            except TimeoutError:
                continue
            for msg in codec.decode(data):
                systems.add(msg.get_srcSystem())
                assert not msg.get_type().startswith("FLEET_")
        assert set(range(1, N + 1)) <= systems
        assert 254 not in systems  # its own heartbeats never come back
        assert systems <= set(range(1, N + 1)) | {100}  # no other station echoed either


def test_lockstep_fleet_ground_link_is_two_way(tmp_path: Path) -> None:
    """Under the launcher (`fleettrack up`), a station on --gcs commands a vehicle of the
    lockstep fleet through the router and gets its ack; its own packets never come back."""
    from fleet_helpers import fleet_spec

    from fleettrack.launcher import Fleet

    d = mc.dialect
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
        gcs.bind(("127.0.0.1", 0))
        gcs.settimeout(0.2)
        spec = fleet_spec(tmp_path, duration_s=40.0, speed=2.0)
        spec = dataclasses.replace(spec, gcs=gcs.getsockname())
        fleet = Fleet(spec)
        codec = mc.Codec(255, 190)
        acks: list = []
        systems: set[int] = set()
        try:
            fleet.start()
            deadline = time.monotonic() + 60
            router = None
            while time.monotonic() < deadline and not acks:
                try:
                    data, router = gcs.recvfrom(65536)
                except TimeoutError:
                    continue
                for msg in codec.decode(data):
                    systems.add(msg.get_srcSystem())
                    assert not msg.get_type().startswith("FLEET_")
                    if msg.get_type() == "COMMAND_ACK" and msg.get_srcSystem() == 3:
                        acks.append(msg)
                if router is not None and 3 in systems:
                    cmd = d.MAVLink_command_long_message(3, 1, d.MAV_CMD_DO_SET_MODE, 0,
                                                         1, 5, 0, 0, 0, 0, 0)
                    gcs.sendto(codec.encode(cmd), router)
        finally:
            fleet.stop()
    assert acks and acks[0].command == d.MAV_CMD_DO_SET_MODE
    assert acks[0].result == d.MAV_RESULT_ACCEPTED and acks[0].target_system == 255
    assert 255 not in systems and set(range(1, 9)) <= systems


def test_an_autopilot_port_streams_to_each_peer_with_its_own_sequence(
        fleet: PlainFleet) -> None:
    hb = mc.dialect.MAVLink_heartbeat_message(mc.dialect.MAV_TYPE_GCS,
                                              mc.dialect.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
    peers = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    seqs: list[list[int]] = [[], []]
    try:
        for k, s in enumerate(peers):
            s.bind(("127.0.0.1", 0))
            s.settimeout(0.5)
            s.sendto(mc.Codec(240 + k, 190).encode(hb), ("127.0.0.1", fleet.plan.autopilot(4)))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and min(len(q) for q in seqs) < 40:
            for k, s in enumerate(peers):
                try:
                    data = s.recv(65536)
                except TimeoutError:
                    continue
                seqs[k] += [m.get_seq() for m in mc.Codec(240 + k, 190).decode(data)
                            if m.get_srcSystem() == 4]
    finally:
        for s in peers:
            s.close()
    for q in seqs:
        assert len(q) >= 40
        assert all((b - a) % 256 == 1 for a, b in zip(q, q[1:], strict=False)), q
