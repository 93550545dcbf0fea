"""Several ground stations at once under the ground router, each on its own link.

A plain simulated fleet (`python -m sim --plain`) sends its ground output to a
`fleettrack.router.UdpRouter` with three station ports from the port plan, as
`fleettrack up` runs it. Station A and C are pymavlink sockets; station B is MAVProxy
(its own heartbeats open B's link, its `--out` brings what it hears to a socket the
test reads, and what that socket sends reaches the fleet through MAVProxy); station D
is on vehicle 4's autopilot port, as at SITL. Each station's stream rates, replies and
acks stay its own; STATUSTEXT reaches all, D too.
Rates are counted over the messages' own stamps (time_boot_ms, simulation time).
"""

from __future__ import annotations

import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from fleettrack.launcher import free_base_port
from fleettrack.mavlink import codec as mc
from fleettrack.ports import PortPlan
from fleettrack.router import Link, Routes, UdpRouter
from fleettrack.runtime import enlarge_receive_buffer

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
N = 8
d = mc.dialect
A_SYS, B_SYS, C_SYS, D_SYS = 245, 246, 247, 248  # the stations' ids (B's test socket)
GPI = d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT


# -- the pure decision -------------------------------------------------------------

def test_each_station_s_own_link_reaches_that_station_only() -> None:
    r = Routes(shared=9)
    sim_shared, out = Link("fleet", ("s", 1), 9), Link("ground", ("q", 14550), 7)
    a, b = Link("ground", ("a", 2), 15001), Link("ground", ("b", 3), 15002)
    r.add_output(out)
    assert not r.needs_upstream(out)  # an output shares the fleet socket's link
    assert r.needs_upstream(a) and r.needs_upstream(b)
    r.pair(a, 40001)
    r.pair(b, 40002)
    assert not r.needs_upstream(a)
    assert r.route(sim_shared, 3, "HEARTBEAT", 0) == [out]
    assert r.route(Link("fleet", ("s", 1), 40001), 3, "COMMAND_ACK", 0) == [a]
    assert r.route(Link("fleet", ("s", 1), 40002), 3, "STATUSTEXT", 0) == [b]
    assert r.route(Link("fleet", ("s", 1), 40001), 3, "FLEET_ESTIMATE", 0) == []
    # a station's packets leave on its own upstream port; the output's on the shared one
    assert r.route(a, A_SYS, "COMMAND_LONG", 3) == [Link("fleet", ("s", 1), 40001)]
    assert r.route(out, 255, "HEARTBEAT", 0) == [sim_shared]
    full = Routes(max_links=1)
    full.pair(a, 40001)
    assert not full.needs_upstream(b) and full.counters["stations_over_limit"] == 1


# -- live: a plain fleet, the router, three stations --------------------------------

class Station:
    """A pymavlink-codec socket: sends to a station port, keeps all it hears."""

    def __init__(self, sysid: int, to: tuple[str, int] | None, bind_port: int = 0):
        self.codec = mc.Codec(sysid, 190)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        enlarge_receive_buffer(self.sock)  # the test's pumping can stall: keep every datagram
        self.sock.bind(("127.0.0.1", bind_port))
        self.sock.settimeout(0.05)
        self.to = to
        self.msgs: list[Any] = []

    def send(self, msg: Any) -> None:
        to = self.to if self.to is not None else self._peer
        self.sock.sendto(self.codec.encode(msg), to)

    def pump(self) -> None:
        try:
            while True:
                data, addr = self.sock.recvfrom(65536)
                if self.to is None:
                    self._peer = addr  # MAVProxy's --out: answer where it sends from
                self.msgs.extend(self.codec.decode(data))
        except (TimeoutError, BlockingIOError):
            pass

    def heartbeat(self) -> None:
        self.send(d.MAVLink_heartbeat_message(d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID,
                                              0, 0, d.MAV_STATE_ACTIVE, 3))

    def of(self, name: str, sysid: int) -> list[Any]:
        return [m for m in self.msgs if m.get_type() == name and m.get_srcSystem() == sysid]

    def close(self) -> None:
        self.sock.close()


def interval(sysid: int, us: int) -> Any:
    return d.MAVLink_command_long_message(sysid, 1, d.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                          GPI, us, 0, 0, 0, 0, 0)


def pump_until(stations: list[Station], done: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    beat = 0.0
    while time.monotonic() < deadline:
        if time.monotonic() > beat:  # stations keep their links, as a real one does
            for s in stations:
                if s.to is not None or hasattr(s, "_peer"):
                    s.heartbeat()
            beat = time.monotonic() + 1.0
        for s in stations:
            s.pump()
        if done():
            return
    raise AssertionError(f"timed out waiting for {what}")


def stamps(st: Station, sysid: int, after_s: float) -> list[float]:
    return [m.time_boot_ms / 1000.0 for m in st.of("GLOBAL_POSITION_INT", sysid)
            if m.time_boot_ms / 1000.0 > after_s]


def rate_hz(ts: list[float], lo: float, hi: float) -> float:
    return sum(lo < t <= hi for t in ts) / (hi - lo)


class Ground:
    def __init__(self, tmp: Path):
        self.plan = PortPlan(free_base_port(N, stations=3), 3)
        self.fleet_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.fleet_sock.bind(("127.0.0.1", 0))
        self.router = UdpRouter(self.fleet_sock, [], station_ports=self.plan.station_ports)
        self.router.start()
        self.logs = [open(tmp / n, "wb") for n in ("sim.log", "mavproxy.log")]  # noqa: SIM115
        self.sim = subprocess.Popen(
            [sys.executable, "-m", "sim", "--plain", "--scenario", str(PAPER),
             "--duration", "300", "--base-port", str(self.plan.base), "--wait-followers", "0",
             "--gcs", f"udp:127.0.0.1:{self.fleet_sock.getsockname()[1]}",
             "--out", str(tmp / "run")],
            cwd=ROOT, stdout=self.logs[0], stderr=subprocess.STDOUT)
        self.a = Station(A_SYS, ("127.0.0.1", self.plan.station(1)))
        self.c = Station(C_SYS, ("127.0.0.1", self.plan.station(3)))
        # and D straight on vehicle 4's autopilot port, as at SITL
        self.d = Station(D_SYS, ("127.0.0.1", self.plan.autopilot(4)))
        self.b = Station(B_SYS, None)  # MAVProxy's --out
        exe = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent))
        assert exe is not None, "MAVProxy is a dev dependency"
        self.mavproxy = subprocess.Popen(
            [sys.executable, exe, f"--master=udpout:127.0.0.1:{self.plan.station(2)}",
             f"--out=udp:127.0.0.1:{self.b.sock.getsockname()[1]}", "--streamrate=-1",
             "--target-system=1", f"--state-basedir={tmp}", "--non-interactive"],
            cwd=tmp, stdin=subprocess.DEVNULL, stdout=self.logs[1], stderr=subprocess.STDOUT)

    def close(self) -> None:
        for p in (self.mavproxy, self.sim):
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.router.stop()
        self.fleet_sock.close()
        for s in (self.a, self.b, self.c, self.d):
            s.close()
        for f in self.logs:
            f.close()


@pytest.fixture
def ground(tmp_path: Path) -> Iterator[Ground]:
    g = Ground(tmp_path)
    yield g
    g.close()


@pytest.mark.io
def test_two_stations_each_get_their_own_rates_replies_and_all_texts(ground: Ground) -> None:
    a, b, c, d4 = ground.a, ground.b, ground.c, ground.d
    every = [a, b, c]
    talkers = [*every, d4]  # all keep their links with heartbeats
    # every station hears the fleet on its own link (B through MAVProxy)
    pump_until(talkers, lambda: all(s.of("GLOBAL_POSITION_INT", 1) and s.of("HEARTBEAT", 2)
                                  for s in every), 60, "every station's streams")
    assert ground.router.stats()["station_links"] == 3

    # A: vehicle 1's position off; B: 10 Hz. Each gets its ack, the other none of it.
    a.send(interval(1, -1))
    b.send(interval(1, 100_000))
    pump_until(talkers, lambda: a.of("COMMAND_ACK", 1) and b.of("COMMAND_ACK", 1), 20, "acks")
    t_off = max(m.time_boot_ms / 1000.0 for m in a.of("GLOBAL_POSITION_INT", 2))
    t_b = max(m.time_boot_ms / 1000.0 for m in b.of("GLOBAL_POSITION_INT", 2))
    pump_until(talkers, lambda: max(stamps(b, 1, 0.0) + [0.0]) > t_b + 5.0
               and max(stamps(a, 2, 0.0) + [0.0]) > t_off + 5.0, 40, "5 s of streams")
    assert stamps(a, 1, t_off + 0.5) == []  # off for A ...
    b10 = rate_hz(stamps(b, 1, 0.0), t_b + 0.5, t_b + 4.5)
    assert 6.0 <= b10 <= 12.0, b10  # ... while B gets its 10 Hz

    # A: 2 Hz now; B keeps its 10 Hz
    a.send(interval(1, 500_000))
    pump_until(talkers, lambda: len(a.of("COMMAND_ACK", 1)) >= 2, 20, "A's second ack")
    t2 = max(m.time_boot_ms / 1000.0 for m in a.of("GLOBAL_POSITION_INT", 2))
    pump_until(talkers, lambda: max(stamps(a, 2, 0.0)) > t2 + 6.0
               and max(stamps(b, 1, 0.0)) > t2 + 6.0, 40, "6 s more of streams")
    a2 = rate_hz(stamps(a, 1, 0.0), t2 + 1.0, t2 + 6.0)
    b10 = rate_hz(stamps(b, 1, 0.0), t2 + 1.0, t2 + 6.0)
    assert 1.2 <= a2 <= 3.0, a2
    assert 6.0 <= b10 <= 12.0, b10

    # each link's interval, asked by each: A's 2 Hz, B's 10 Hz; a TIMESYNC reply to A alone
    ask = d.MAVLink_command_long_message(1, 1, d.MAV_CMD_GET_MESSAGE_INTERVAL, 0,
                                         GPI, 0, 0, 0, 0, 0, 0)
    a.send(ask)
    b.send(ask)
    a.send(d.MAVLink_timesync_message(0, 123456789))
    pump_until(talkers, lambda: a.of("MESSAGE_INTERVAL", 1) and b.of("MESSAGE_INTERVAL", 1)
               and a.of("TIMESYNC", 1), 20, "MESSAGE_INTERVAL and TIMESYNC replies")
    assert [m.interval_us for m in a.of("MESSAGE_INTERVAL", 1)] == [500_000]
    assert [m.interval_us for m in b.of("MESSAGE_INTERVAL", 1)] == [100_000]
    assert c.of("MESSAGE_INTERVAL", 1) == []
    for s in (b, c):
        assert [m for m in s.msgs if m.get_type() == "TIMESYNC" and m.ts1 == 123456789] == []

    # A's parameter read: the reply reaches A alone (C asked nothing)
    a.send(d.MAVLink_param_request_read_message(3, 1, b"SYSID_THISMAV", -1))
    pump_until(talkers, lambda: a.of("PARAM_VALUE", 3), 20, "A's PARAM_VALUE")
    # A arms vehicle 4: its ack to A, its STATUSTEXT to every station
    a.send(d.MAVLink_command_long_message(4, 1, d.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                          1, 0, 0, 0, 0, 0, 0))
    pump_until(talkers, lambda: all(s.of("STATUSTEXT", 4) for s in [*every, d4]), 20,
               "vehicle 4's STATUSTEXT on every station and on its autopilot port")
    assert [m.command for m in a.of("COMMAND_ACK", 4)] == [d.MAV_CMD_COMPONENT_ARM_DISARM]
    for s in every:
        s.pump()
    assert c.of("PARAM_VALUE", 3) == [] and c.of("COMMAND_ACK", 4) == []
    assert b.of("COMMAND_ACK", 4) == [] and c.of("COMMAND_ACK", 1) == []
    assert d4.of("COMMAND_ACK", 4) == []
    assert all(m.target_system != A_SYS for m in b.msgs if m.get_type() == "COMMAND_ACK")
    assert all(m.target_system == A_SYS for m in a.msgs if m.get_type() == "COMMAND_ACK")
    for s in every:  # each link its own sequence: the target's and a vehicle's, no gap
        for sysid in (100, 4):
            seq = [m.get_seq() for m in s.msgs if m.get_srcSystem() == sysid]
            gaps = [(y - x) % 256 for x, y in zip(seq[:-1], seq[1:], strict=True)]
            assert len(seq) > 10 and set(gaps) == {1}, (sysid, seq[:40])
    print("GLOBAL_POSITION_INT: A off, then", a2, "Hz; B", b10, "Hz; texts",
          [[m.text for m in s.of("STATUSTEXT", 4)] for s in every])


# -- up: the station ports, printed and served ---------------------------------------

def test_up_refuses_more_stations_than_the_plan_holds(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    from fleettrack.cli import main

    code = main(["up", str(ROOT / "scenarios" / "nominal.toml"), "--gcs-stations", "10",
                 "--quiet", "--out", str(tmp_path / "run")])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and "--gcs-stations must be 0..9" in err[0], err
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
@pytest.mark.fleet
@pytest.mark.timeout(180)
def test_up_prints_each_station_port_and_serves_a_station_on_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import threading

    from fleettrack.cli import main

    text = (ROOT / "scenarios" / "nominal.toml").read_text().replace("uavs = 8", "uavs = 3")
    scenario = tmp_path / "three.toml"
    scenario.write_text(text.replace('name = "nominal"', 'name = "three"'))
    base = free_base_port(3, stations=2)
    station = Station(A_SYS, ("127.0.0.1", base + 2))
    heard: set[int] = set()
    stop = threading.Event()

    def talk() -> None:  # a station on port 2: heartbeats until the vehicles answer
        while not stop.is_set() and not {1, 2, 3} <= heard:
            station.heartbeat()
            station.pump()
            heard.update(m.get_srcSystem() for m in station.msgs
                         if m.get_type() == "HEARTBEAT")
            stop.wait(0.1)

    t = threading.Thread(target=talk, daemon=True)
    t.start()
    try:
        code = main(["up", str(scenario), "--duration", "20", "--speed", "5", "--mqtt", "none",
                     "--gcs", "none", "--quiet", "--base-port", str(base),
                     "--gcs-stations", "2", "--out", str(tmp_path / "run")])
    finally:
        stop.set()
        t.join(timeout=5)
        station.close()
    err = capsys.readouterr().err
    assert code == 0, err
    for k in (1, 2):
        assert f"ground station {k}: udp:127.0.0.1:{base + k}" in err, err
    assert {1, 2, 3} <= heard  # the vehicles, on station 2's own link
    import json
    assert json.loads((tmp_path / "run" / "router-stats.json").read_text())[
        "station_links"] == 1
