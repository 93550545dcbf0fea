"""A signed fleet signs its ground and autopilot links too, and no value sent
to an autopilot kills the simulator.

A real simulator (`python -m sim`, the fleet's vehicles flying GUIDED, no companions:
`--no-lockstep --wait-followers 0`) with `--signing-key`, its ground output through a
`fleettrack.router.UdpRouter` holding the same key, as `fleettrack up` runs it. An
attacker without the key sends the commands of the issue (force disarm, NAV_LAND, RTL,
DO_SET_MODE, SET_MODE) to the router's ground port, to the simulator's own ground port
and to autopilot ports, and a neighbour with the key sends them under follower 2's ids;
none is obeyed, each is counted. Ground stations with the key (MAVProxy's `signing key
PASSPHRASE` or signing.keys, pymavlink's `setup_signing`, MAVSDK behind a signing
MAVProxy) command as usual. 400 NaN and absurd setpoints leave the simulator alive;
`up` names a dead simulator in an error line.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from test_interop import MavProxy

from fleettrack.launcher import free_base_port
from fleettrack.mavlink import codec as mc
from fleettrack.ports import PortPlan
from fleettrack.router import UdpRouter
from fleettrack.runtime import load_signing_key
from tools.keygen import passphrase_key, write_key

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
N = 8
PASSPHRASE = "fleet-29-passphrase"
d = mc.dialect
GUIDED, LOITER, LAND = 4, 5, 9
ARMED = d.MAV_MODE_FLAG_SAFETY_ARMED


def _fleet(test: Any) -> Any:
    """A test that starts a simulator (the others here are in-process)."""
    for mark in (pytest.mark.slow, pytest.mark.fleet, pytest.mark.timeout(120)):
        test = mark(test)
    return test


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Station:
    """A ground-station socket with its own codec (signed when given the key)."""

    def __init__(self, key: bytes | None, sysid: int = 254, port: int = 0,
                 component: int = 190):
        self.codec = mc.Codec(sysid, component, signing_key=key)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.2)
        self.port = int(self.sock.getsockname()[1])

    def send(self, msg: Any, addr: tuple[str, int]) -> None:
        self.sock.sendto(self.codec.encode(msg, now_s=time.time()), addr)

    def until(self, pred: Any, timeout_s: float = 20.0) -> Any:
        """The first message `pred` takes, within `timeout_s` (else AssertionError)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            for m in self.codec.decode(data, now_s=time.time()):
                if pred(m):
                    return m
        raise AssertionError("no such message in time")

    def drain(self) -> None:
        """Drop what is queued: the next message read was sent from now on."""
        self.sock.setblocking(False)
        try:
            while True:
                self.sock.recvfrom(65536)
        except BlockingIOError:
            pass
        finally:
            self.sock.settimeout(0.2)

    def heartbeat_of(self, uav: int, timeout_s: float = 20.0) -> Any:
        return self.until(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == uav
                          and m.get_srcComponent() == 1, timeout_s)

    def close(self) -> None:
        self.sock.close()


class Proxy(MavProxy):
    """MAVProxy (the tests' driver) with these arguments and environment, whose console
    reader is joined before its pipes close."""

    def __init__(self, args: list[str], cwd: Path, env: dict[str, str] | None = None):
        import queue
        import shutil
        import threading
        exe = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent))
        assert exe is not None, "MAVProxy is a dev dependency: pip install -e '.[dev]'"
        self.p = subprocess.Popen(
            [sys.executable, exe, *args, f"--state-basedir={cwd}"], cwd=cwd,
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, env=env)
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def close(self) -> None:
        self.p.terminate()
        try:
            self.p.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
        self._reader.join(timeout=5)  # it ends at the pipe's end of file
        for pipe in (self.p.stdin, self.p.stdout):
            if pipe is not None:
                pipe.close()


class SimFleet:
    """The simulator and (signed fleets) the router to its ground output."""

    def __init__(self, tmp: Path, key_file: Path | None, outputs: int = 1):
        self.tmp = tmp
        self.key = load_signing_key(str(key_file)) if key_file else None
        self.plan = PortPlan(free_base_port(N))
        self.fleet_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.fleet_sock.bind(("127.0.0.1", 0))
        self.outputs = [_free_udp_port() for _ in range(outputs)]
        self.router = UdpRouter(self.fleet_sock, [("127.0.0.1", p) for p in self.outputs],
                                signing_key=self.key)
        self.listen = ("127.0.0.1", self.router.ground_sock.getsockname()[1])
        self.router.start()
        self.ground_port = _free_udp_port()
        self.log = open(tmp / "sim.log", "wb")  # noqa: SIM115 - closed in close()
        args = [sys.executable, "-m", "sim", "--scenario", str(PAPER), "--no-lockstep",
                "--duration", "300", "--speed", "1", "--base-port", str(self.plan.base),
                "--wait-followers", "0", "--ground-port", str(self.ground_port),
                "--gcs", f"udp:127.0.0.1:{self.fleet_sock.getsockname()[1]}",
                "--out", str(tmp / "run")]
        if key_file is not None:
            args += ["--signing-key", str(key_file)]
        self.sim = subprocess.Popen(args, cwd=ROOT, stdout=self.log, stderr=subprocess.STDOUT)

    def autopilot(self, uav: int) -> tuple[str, int]:
        return ("127.0.0.1", self.plan.autopilot(uav))

    def stop(self) -> dict[str, Any]:
        """Stop the simulator (SIGTERM); its sim-stats.json."""
        if self.sim.poll() is None:
            self.sim.send_signal(signal.SIGTERM)
        try:
            self.sim.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.sim.kill()
            self.sim.wait()
        path = self.tmp / "run" / "sim-stats.json"
        return json.loads(path.read_text()) if path.exists() else {}

    def close(self) -> None:
        self.stop()
        self.router.stop()
        self.fleet_sock.close()
        self.log.close()


@pytest.fixture
def key_file(tmp_path: Path) -> Path:
    path = tmp_path / "fleet.key"
    write_key(path, key=passphrase_key(PASSPHRASE))  # as `fleettrack keygen --passphrase`
    return path


@pytest.fixture
def signed(tmp_path: Path, key_file: Path) -> Iterator[SimFleet]:
    f = SimFleet(tmp_path, key_file, outputs=2)
    yield f
    f.close()


def _long(uav: int, command: int, *p: float, component: int = 1) -> Any:
    params = (list(p) + [0.0] * 7)[:7]
    return d.MAVLink_command_long_message(uav, component, command, 0, *params)


def _attacks(uav: int) -> list[Any]:
    """The issue's unsigned commands to vehicle `uav`: each would take it out of GUIDED
    flight (disarmed, landing, home-bound or in another mode)."""
    return [
        _long(uav, d.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196),  # force disarm
        _long(uav, d.MAV_CMD_NAV_LAND),
        _long(uav, d.MAV_CMD_NAV_LAND, component=191),  # addressed to the companion
        _long(uav, d.MAV_CMD_NAV_RETURN_TO_LAUNCH),
        _long(uav, d.MAV_CMD_DO_SET_MODE, d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LAND),
        d.MAVLink_set_mode_message(uav, d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LAND),
    ]


def _request(uav: int) -> Any:
    """A harmless command that is answered: the sentinel after the attacks."""
    return _long(uav, d.MAV_CMD_REQUEST_MESSAGE, d.MAVLINK_MSG_ID_AUTOPILOT_VERSION)


def _acked(station: Station, uav: int, command: int) -> Any:
    return station.until(lambda m: m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == uav
                         and m.command == command)


@_fleet
def test_a_signed_fleet_obeys_no_unsigned_command_on_any_port(signed: SimFleet) -> None:
    observer = Station(signed.key, port=signed.outputs[0])
    attacker = Station(None, sysid=255)
    sentinel = Station(signed.key, sysid=253)
    neighbour = Station(signed.key, sysid=2, component=191)  # follower 2's companion
    try:
        for uav in range(1, N + 1):  # the fleet is up, every vehicle flying GUIDED
            hb = observer.heartbeat_of(uav)
            assert hb.custom_mode == GUIDED and hb.base_mode & ARMED
        paths = {  # vehicles attacked on each path
            "router": (signed.listen, (1, 2, 3)),
            "sim ground port": (("127.0.0.1", signed.ground_port), (4, 5)),
        }
        sent = {name: 0 for name in paths}
        for name, (addr, uavs) in paths.items():
            for uav in uavs:
                for msg in _attacks(uav) * 3:
                    attacker.send(msg, addr)
                    sent[name] += 1
        for uav in (6, 7):  # straight to the vehicle's own autopilot port
            for msg in _attacks(uav) * 3:
                attacker.send(msg, signed.autopilot(uav))
        # A neighbour (follower 2's companion ids) with the key commands no other vehicle.
        from_neighbour = 0
        for link, (addr, uav) in enumerate([
                (signed.listen, 3), (("127.0.0.1", signed.ground_port), 5),
                (signed.autopilot(6), 6), (signed.autopilot(7), 7)]):
            # a signed stream per path: the router's copies may reach the simulator after
            # the direct ones, which MAVLink's replay check would take for replays
            neighbour.codec = mc.Codec(2, 191, signing_key=signed.key, link_id=link)
            for msg in _attacks(uav):
                neighbour.send(msg, addr)
                from_neighbour += 1
        # The same path signed: answered, so everything sent before was handled.
        for addr, uav in [(signed.listen, 1), (("127.0.0.1", signed.ground_port), 4),
                          (signed.autopilot(6), 6), (signed.autopilot(7), 7)]:
            sentinel.send(_request(uav), addr)
            ack = _acked(sentinel, uav, d.MAV_CMD_REQUEST_MESSAGE)
            assert ack.result == d.MAV_RESULT_ACCEPTED
        observer.drain()  # heartbeats from before the attacks were handled
        for uav in range(1, N + 1):
            hb = observer.heartbeat_of(uav)
            assert hb.custom_mode == GUIDED, f"UAV {uav} left GUIDED: {hb}"
            assert hb.base_mode & ARMED, f"UAV {uav} was disarmed"
        routed = signed.router.stats()["codec"]["ground"]
        assert routed["unsigned"] >= sent["router"]
        st = signed.stop()
        for uav in range(1, N + 1):
            ap = st["autopilots"][str(uav)]
            assert (ap["mode"], ap["phase"]) == ("GUIDED", "flying"), (uav, ap)
            assert not any(k.startswith("command_") and k != "command_accepted"
                           for k in ap["counters"]), ap["counters"]
        assert st["codec"]["ground"]["unsigned"] >= sent["sim ground port"]
        for uav in (6, 7):
            assert st["codec"]["autopilots"][str(uav)]["unsigned"] >= len(_attacks(uav)) * 3
        assert st["peers"]["refused_follower_ids"] >= from_neighbour
    finally:
        for s in (observer, attacker, sentinel, neighbour):
            s.close()


def test_radio_status_is_the_one_unsigned_message_a_signed_link_takes() -> None:
    key = passphrase_key(PASSPHRASE)
    tx = mc.Codec(51, 68)  # a SiK radio: unsigned
    radio = tx.encode(d.MAVLink_radio_status_message(200, 190, 50, 40, 30, 0, 0))
    land = tx.encode(_long(1, d.MAV_CMD_NAV_LAND))
    rx = mc.Codec(1, 1, signing_key=key)
    got = rx.decode(radio + land)
    assert [m.get_type() for m in got] == ["RADIO_STATUS"]
    assert rx.counters.unsigned == 1
    signed_land = mc.Codec(255, 190, signing_key=key).encode(_long(1, d.MAV_CMD_NAV_LAND),
                                                           now_s=time.time())
    assert [m.get_type() for m in rx.decode(signed_land, now_s=time.time())] == [
        "COMMAND_LONG"]


@_fleet
def test_mavproxy_and_pymavlink_with_the_key_command_a_signed_fleet(
        signed: SimFleet, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    observer = Station(signed.key, port=signed.outputs[0])
    mp = Proxy([f"--master=udpin:127.0.0.1:{signed.outputs[1]}", "--target-system=3"],
               tmp_path)
    try:
        mp.expect(r"Detected vehicle 3:1")
        # without the key its packets (heartbeats, the parameter download) are refused
        deadline = time.monotonic() + 20
        while signed.router.stats()["codec"]["ground"]["unsigned"] == 0:
            assert time.monotonic() < deadline, "MAVProxy's unsigned packets not counted"
            time.sleep(0.05)
        mp.send(f"signing key {PASSPHRASE}")
        mp.expect(r"Setup signing key")
        mp.send("mode LOITER")
        mp.expect(r"COMMAND_ACK: DO_SET_MODE: ACCEPTED")
        deadline = time.monotonic() + 20
        while observer.heartbeat_of(3).custom_mode != LOITER:
            assert time.monotonic() < deadline, "MAVProxy's mode change not flown"
    finally:
        mp.close()
        observer.close()
    # pymavlink's own signing (mavutil.setup_signing), straight to autopilot port 4
    observer = Station(signed.key, port=signed.outputs[0])
    monkeypatch.setenv("MAVLINK20", "1")
    from pymavlink import mavutil
    mavutil.set_dialect("ardupilotmega")
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{signed.plan.autopilot(4)}",
                                      source_system=252, source_component=190)
    try:
        conn.setup_signing(signed.key, sign_outgoing=True)
        conn.mav.command_long_send(4, 1, d.MAV_CMD_DO_SET_MODE, 0,
                                   d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LOITER, 0, 0, 0, 0, 0)
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=20)
        assert ack is not None and ack.command == d.MAV_CMD_DO_SET_MODE
        assert ack.result == d.MAV_RESULT_ACCEPTED
        assert ack.get_signed()  # the autopilot port signs what it sends back
        while (hb := observer.heartbeat_of(4)).custom_mode != LOITER:
            pass
        assert hb.base_mode & ARMED
    finally:
        conn.close()
        observer.close()


@_fleet
def test_a_burst_of_nan_setpoints_leaves_the_simulator_alive(tmp_path: Path) -> None:
    fleet = SimFleet(tmp_path, None)
    observer = Station(None, port=fleet.outputs[0])
    attacker = Station(None, sysid=255)
    try:
        observer.heartbeat_of(6)
        nan, inf = float("nan"), float("inf")
        bad = [  # NaN, infinite and absurd targets, local and global
            d.MAVLink_set_position_target_local_ned_message(
                0, 6, 1, d.MAV_FRAME_LOCAL_NED, 0, nan, nan, -20, nan, 0, 0, 0, 0, 0, 0, 0),
            d.MAVLink_set_position_target_local_ned_message(
                0, 6, 1, d.MAV_FRAME_LOCAL_NED, 0, 10, 10, -20, inf, -inf, 0, 0, 0, 0, 0, 0),
            d.MAVLink_set_position_target_local_ned_message(
                0, 6, 1, d.MAV_FRAME_LOCAL_NED, 0, 3e38, -3e38, -20, 0, 0, 0, 0, 0, 0, 0, 0),
            d.MAVLink_set_position_target_global_int_message(
                0, 6, 1, d.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0, 473977000, 85456000, nan,
                0, 0, 0, 0, 0, 0, 0, 0),
        ]
        burst = 400
        for k in range(burst):
            attacker.send(bad[k % len(bad)], fleet.autopilot(6))
        for k in range(40):  # and through the ground port
            attacker.send(bad[k % len(bad)], ("127.0.0.1", fleet.ground_port))
        attacker.send(_request(6), fleet.autopilot(6))
        _acked(attacker, 6, d.MAV_CMD_REQUEST_MESSAGE)
        t0 = observer.until(lambda m: m.get_type() == "GLOBAL_POSITION_INT"
                            and m.get_srcSystem() == 100).time_boot_ms
        pos = observer.until(lambda m: m.get_type() == "LOCAL_POSITION_NED"
                             and m.get_srcSystem() == 6 and m.time_boot_ms > t0 + 2000)
        assert all(abs(v) < 1e4 for v in (pos.x, pos.y, pos.z, pos.vx, pos.vy, pos.vz))
        assert fleet.sim.poll() is None, "the simulator died"
        st = fleet.stop()
        assert fleet.sim.returncode == 0
        assert st["codec"]["autopilots"]["6"]["bad_value"] >= burst
        assert st["codec"]["ground"]["bad_value"] >= 40
    finally:
        observer.close()
        attacker.close()
        fleet.close()


@_fleet
def test_mavsdk_through_mavproxy_with_the_key_commands_a_signed_fleet(
        signed: SimFleet, tmp_path: Path) -> None:
    """MAVSDK cannot sign: MAVProxy with the key (from ~/.mavproxy/signing.keys) between,
    signing what it forwards, as docs/simulator.md says."""
    mavsdk = pytest.importorskip("mavsdk_grpc", reason="mavsdk-grpc is a dev dependency")
    import asyncio

    home = tmp_path / "home"
    (home / ".mavproxy").mkdir(parents=True)
    port = signed.outputs[1]
    (home / ".mavproxy" / "signing.keys").write_text(f"127.0.0.1:{port} {PASSPHRASE}\n")
    sdk_port = _free_udp_port()
    import os

    # MAVProxy as a signing relay, its ids 255:190, which MAVSDK behind it takes too
    mp = Proxy([f"--master=udpin:127.0.0.1:{port}", f"--out=udp:127.0.0.1:{sdk_port}",
                "--source-system=255", "--source-component=190"], tmp_path,
               env={**os.environ, "HOME": str(home)})

    async def rtl() -> None:
        # MAVProxy re-signs a forwarded packet under its own ids: MAVSDK takes them too,
        # so that the replies addressed to them are its own
        drone = mavsdk.System(port=_free_udp_port(), sysid=255, compid=190)
        await drone.connect(system_address=f"udpin://127.0.0.1:{sdk_port}")
        try:
            async with asyncio.timeout(60):
                async for state in drone.core.connection_state():
                    if state.is_connected:
                        break
                async for health in drone.telemetry.health():
                    if health.is_global_position_ok and health.is_home_position_ok:
                        break
                # raises unless the signed fleet acknowledged it ACCEPTED; the flight itself
                # is read from the simulator below (MAVSDK's own flight-mode stream missed
                # the switch once in CI, with the vehicle in RTL on every heartbeat)
                await drone.action.return_to_launch()
        finally:
            drone._stop_mavsdk_server()

    try:
        mp.expect(r"Detected vehicle \d+:1")
        asyncio.run(rtl())
        assert signed.router.stats()["codec"]["ground"]["unsigned"] == 0  # all signed
    finally:
        mp.close()
    modes = [ap["mode"] for ap in signed.stop()["autopilots"].values()]
    assert sorted(modes) == ["GUIDED"] * (N - 1) + ["RTL"], modes  # MAVSDK's vehicle


def test_a_companion_lands_on_the_ground_s_command_never_a_neighbour_s() -> None:
    from companion.bringup import ARMED_FLAG, Phase
    from companion.config import CompanionConfig
    from companion.node import CompanionNode
    from fleettrack.mavlink import ids
    from fleettrack.scenario import load_scenario

    node = CompanionNode(CompanionConfig(uav=1, scenario_path=str(PAPER), clock="free"),
                         load_scenario(PAPER))
    ap = mc.Codec(1, ids.AUTOPILOT_COMPONENT)
    hb = d.MAVLink_heartbeat_message(d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                     1 | ARMED_FLAG, GUIDED, d.MAV_STATE_ACTIVE, 3)
    gpi = d.MAVLink_global_position_int_message(0, 0, 0, 120_000, 20_000, 0, 0, 0, 65535)
    ack = d.MAVLink_command_ack_message(d.MAV_CMD_SET_MESSAGE_INTERVAL,
                                        d.MAV_RESULT_ACCEPTED, 0, 0, 1, 191)
    node.link.peer = ("127.0.0.1", 9)
    node.on_datagram(ap.encode(hb) + ap.encode(gpi), ("127.0.0.1", 9))
    streams = len(node.bringup.config.streams_hz)  # free: SYSTEM_TIME too
    node.on_datagram(b"".join(ap.encode(ack) for _ in range(streams)), ("127.0.0.1", 9))
    for _ in range(3):
        node.on_datagram(ap.encode(hb) + ap.encode(gpi), ("127.0.0.1", 9))
    assert node.bringup.phase is Phase.FLY
    land = _long(1, d.MAV_CMD_NAV_LAND, component=ids.COMPANION_COMPONENT)
    foreign = node.counters["foreign"]
    for sender in (mc.Codec(2, ids.COMPANION_COMPONENT),  # a neighbour
                   mc.Codec(ids.TARGET_SYSTEM, 1)):
        node.on_datagram(sender.encode(land), ("127.0.0.1", 15012))
    assert node.bringup.phase is Phase.FLY
    assert node.counters["foreign"] == foreign + 2
    node.on_datagram(mc.Codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT).encode(land),
                     ("127.0.0.1", 14550))
    assert node.bringup.phase is Phase.LAND


@pytest.mark.slow
@pytest.mark.io
@pytest.mark.timeout(120)
def test_up_names_a_dead_simulator_in_an_error_line(tmp_path: Path) -> None:
    """The simulator dies mid-run (here SIGKILL): `up` ends with exit 1 and an error line
    naming it, not with only a table of what was flown."""
    from test_up_signals import _start, _wait, fleet_pids

    proc, _ = _start(tmp_path)
    sims = [pid for pid in fleet_pids(proc.pid)
            if b"sim" in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")]
    assert len(sims) == 1
    import os
    os.kill(sims[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    lines = [ln for ln in err.decode().splitlines() if ln.startswith("error:")]
    assert lines and "the simulator exited with code -9" in lines[-1], err.decode()[-2000:]
    assert _wait(lambda: not fleet_pids(proc.pid), 10)


def test_keygen_passphrase_gives_mavproxy_s_key(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """`fleettrack keygen --passphrase` reads the passphrase from stdin and writes the key
    MAVProxy's `signing key PASSPHRASE` derives (its own function is the oracle)."""
    import argparse
    import io

    from MAVProxy.modules.mavproxy_signing import SigningModule

    from tools import keygen

    parser = argparse.ArgumentParser()
    keygen.add_arguments(parser)
    path = tmp_path / "fleet.key"
    monkeypatch.setattr(sys, "stdin", io.StringIO(PASSPHRASE + "\n"))
    assert keygen.run(parser.parse_args([str(path), "--passphrase"])) == 0
    assert PASSPHRASE not in path.read_text()
    assert load_signing_key(str(path)) == SigningModule.passphrase_to_key(None, PASSPHRASE)
    assert path.stat().st_mode & 0o777 == 0o600
    capsys.readouterr()
    for bad in ("short", "two words here", "pässphrase-long"):
        monkeypatch.setattr(sys, "stdin", io.StringIO(bad + "\n"))
        assert keygen.run(parser.parse_args([str(tmp_path / "x.key"), "--passphrase"])) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: the passphrase") and err.count("\n") == 1, err
        assert not (tmp_path / "x.key").exists()


LOCAL_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz")
YAW_IGNORED = 0x400 | 0x800


def _local(**kw: float) -> Any:
    f = dict.fromkeys(LOCAL_FIELDS, 0.0) | {"z": -20.0, "yaw": 0.0, "yaw_rate": 0.0}
    mask = int(kw.pop("type_mask", 0))
    f |= kw
    return d.MAVLink_set_position_target_local_ned_message(
        1000, 1, 1, d.MAV_FRAME_LOCAL_NED, mask, *(f[k] for k in LOCAL_FIELDS),
        f["yaw"], f["yaw_rate"])


def test_setpoints_out_of_physical_range_are_refused_before_any_vehicle() -> None:
    from companion.messages import setpoint_msg
    from fleettrack.core.types import Setpoint
    from fleettrack.mavlink.geo import Home

    tx = mc.Codec(1, 191)

    def taken(msg: Any) -> bool:
        rx = mc.Codec(1, 1)
        out = rx.decode(tx.encode(msg))
        assert len(out) + rx.counters.bad_value == 1
        return bool(out)

    sp = Setpoint(12.0, (35.0, -40.0), (3.0, -2.0))  # what the companion sends: taken
    assert taken(setpoint_msg(sp, 1, 20.0, None))
    assert taken(setpoint_msg(sp, 1, 20.0, Home(47.3977, 8.5456, 25.0)))
    assert taken(_local(x=9e5, vx=900.0, afz=-900.0))  # large, still physical
    lim = mc.SETPOINT_LIMITS
    for field in LOCAL_FIELDS:
        big = 2 * max(lim.local_xy_m, lim.alt_m, lim.speed_mps, lim.accel_mps2)
        for bad in (float("nan"), float("inf"), -float("inf"), 3e38, -big):
            assert not taken(_local(**{field: bad})), (field, bad)
    nan = float("nan")
    assert taken(_local(yaw=nan, yaw_rate=nan, type_mask=YAW_IGNORED))  # ignored: left NaN
    assert not taken(_local(yaw=nan, type_mask=0x800))
    assert not taken(_local(yaw_rate=nan, type_mask=0x400))

    def global_int(lat: int, lon: int, alt: float) -> Any:
        return d.MAVLink_set_position_target_global_int_message(
            0, 1, 1, d.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0, lat, lon, alt, *[0.0] * 8)

    assert taken(global_int(473977000, 85456000, 20.0))
    for lat, lon, alt in [(473977000, 85456000, nan), (910000000, 0, 20.0),
                          (0, 1810000000, 20.0), (0, 0, 1e6)]:
        assert not taken(global_int(lat, lon, alt)), (lat, lon, alt)
