"""The router forgets a station that falls silent: after the peer timeout its upstream
link is closed and its per-link state freed, and a station that talks again gets a
fresh link. The configured outputs never expire.

Live: a `fleettrack.router.UdpRouter` on real loopback UDP with a short peer timeout,
one station port, and a pymavlink socket on the fleet side that answers each link
where it is heard from, as the simulator serves each link.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from fleettrack.mavlink import codec as mc
from fleettrack.router import Link, Routes, UdpRouter

d = mc.dialect
TIMEOUT_S = 0.5


# -- the pure decision -------------------------------------------------------------

def test_a_silent_station_is_forgotten_and_its_upstream_port_freed() -> None:
    r = Routes(shared=9, peer_timeout_s=5.0)
    sim = Link("fleet", ("s", 1), 9)
    out = Link("ground", ("q", 14550), 7)
    a, b = Link("ground", ("a", 2), 15001), Link("ground", ("b", 3), 15001)
    r.add_output(out)
    r.heard_from(out, 0.0)  # an output is not a station that can fall silent
    for st, port in ((a, 40001), (b, 40002)):
        assert r.needs_upstream(st)
        r.pair(st, port)
    r.heard_from(a, 100.0)
    r.heard_from(b, 104.0)
    r.route(sim, 1, "HEARTBEAT", 0)
    assert r.expire(105.0) == [] and r.counters["stations_expired"] == 0
    assert r.expire(105.5) == [40001]
    assert a not in r.ground and a not in r.upstream and 40001 not in r.station_at
    assert a not in r.heard and r.counters["stations_expired"] == 1
    # b keeps its own link, and the fleet's shared packets reach the output, not a
    assert r.route(Link("fleet", ("s", 1), 40002), 1, "COMMAND_ACK", 0) == [b]
    assert r.route(sim, 1, "HEARTBEAT", 0) == [out]
    assert r.needs_upstream(a)  # a that talks again is a new station
    assert r.expire(1e6) == [40002] and list(r.ground) == [out]
    assert r.counters["stations_expired"] == 2


def test_a_station_over_the_link_limit_expires_too() -> None:
    r = Routes(shared=9, max_links=0, peer_timeout_s=1.0)
    sim = Link("fleet", ("s", 1), 9)
    c = Link("ground", ("c", 4), 15001)
    assert not r.needs_upstream(c)
    r.route(c, 250, "HEARTBEAT", 0)
    r.heard_from(c, 0.0)
    assert r.route(sim, 1, "HEARTBEAT", 0) == [c]
    assert r.expire(2.0) == [] and r.route(sim, 1, "HEARTBEAT", 0) == []


# -- live ----------------------------------------------------------------------------

class Peer:
    """A pymavlink-codec UDP socket on loopback; keeps what it hears with its sender."""

    def __init__(self, sysid: int, comp: int):
        self.codec = mc.Codec(sysid, comp)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.heard: list[tuple[Any, tuple[str, int]]] = []

    def send(self, msg: Any, to: tuple[str, int]) -> None:
        self.sock.sendto(self.codec.encode(msg), to)

    def pump(self) -> None:
        try:
            while True:
                data, addr = self.sock.recvfrom(65536)
                self.heard.extend((m, addr) for m in self.codec.decode(data))
        except (TimeoutError, BlockingIOError, ConnectionRefusedError):
            pass

    def close(self) -> None:
        self.sock.close()


def heartbeat(kind: int) -> Any:
    return d.MAVLink_heartbeat_message(kind, d.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)


class Bench:
    def __init__(self) -> None:
        self.fleet_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.fleet_sock.bind(("127.0.0.1", 0))
        self.output = Peer(250, 190)  # the configured output (--gcs): listens only
        self.router = UdpRouter(self.fleet_sock, [self.output.sock.getsockname()],
                                station_ports=[0], peer_timeout_s=TIMEOUT_S)
        self.station_port = ("127.0.0.1", self.router.station_ports[0])
        self.sim = Peer(1, 1)  # the fleet side: one vehicle
        self.station = Peer(245, 190)
        self.router.start()

    def until(self, done: Callable[[], bool], within_s: float, what: str) -> None:
        deadline = time.monotonic() + within_s
        while time.monotonic() < deadline:
            for p in (self.sim, self.station, self.output):
                p.pump()
            if done():
                return
        raise AssertionError(f"timed out waiting for {what}")

    def sim_heard_station_from(self) -> set[tuple[str, int]]:
        """The router's ports the fleet heard the station's packets from."""
        return {a for m, a in self.sim.heard if m.get_srcSystem() == 245}

    def close(self) -> None:
        self.router.stop()
        self.fleet_sock.close()
        for p in (self.sim, self.station, self.output):
            p.close()


@pytest.fixture
def bench() -> Iterator[Bench]:
    b = Bench()
    yield b
    b.close()


@pytest.mark.io
def test_a_silent_station_loses_its_link_and_gets_a_fresh_one_when_it_returns(
        bench: Bench) -> None:
    sim, st, out = bench.sim, bench.station, bench.output
    router_fleet = bench.fleet_sock.getsockname()
    sim.send(heartbeat(d.MAV_TYPE_QUADROTOR), router_fleet)  # the fleet is known
    bench.until(lambda: bool(out.heard), 5.0, "the output to hear the fleet")

    st.send(heartbeat(d.MAV_TYPE_GCS), bench.station_port)
    bench.until(lambda: bool(bench.sim_heard_station_from()), 5.0, "the station's link")
    (first,) = bench.sim_heard_station_from()
    assert first != router_fleet and bench.router.stats()["station_links"] == 1
    old_sock = bench.router._socks[first[1]][1]
    sim.send(heartbeat(d.MAV_TYPE_QUADROTOR), first)  # a reply on the station's own link
    bench.until(lambda: bool(st.heard), 5.0, "the reply on the station's link")

    # silent from here on: the link goes, its socket closed, the output keeps its own
    bench.until(lambda: bench.router.stats()["station_links"] == 0, 10 * TIMEOUT_S + 5.0,
                "the silent station's link to expire")
    stats = bench.router.stats()
    assert stats["routes"]["stations_expired"] == 1
    assert old_sock.fileno() == -1 and first[1] not in bench.router._socks
    assert not bench.router.routes.heard and not bench.router.routes.station_at
    st.heard.clear()
    out.heard.clear()
    sim.send(heartbeat(d.MAV_TYPE_QUADROTOR), router_fleet)
    bench.until(lambda: bool(out.heard), 5.0, "the output to hear the fleet still")
    assert not st.heard, "a forgotten station still got the fleet's packets"

    # it talks again: a new link, served as a new station is
    sim.heard.clear()
    st.send(heartbeat(d.MAV_TYPE_GCS), bench.station_port)
    bench.until(lambda: bool(bench.sim_heard_station_from()), 5.0, "the fresh link")
    (second,) = bench.sim_heard_station_from()
    assert second != router_fleet and bench.router.stats()["station_links"] == 1
    assert bench.router._socks[second[1]][1] is not old_sock
    sim.send(heartbeat(d.MAV_TYPE_QUADROTOR), second)
    bench.until(lambda: bool(st.heard), 5.0, "the reply on the fresh link")


@pytest.mark.io
def test_a_station_that_keeps_talking_keeps_its_link(bench: Bench) -> None:
    st = bench.station
    bench.sim.send(heartbeat(d.MAV_TYPE_QUADROTOR), bench.fleet_sock.getsockname())
    bench.until(lambda: bool(bench.output.heard), 5.0, "the output to hear the fleet")
    st.send(heartbeat(d.MAV_TYPE_GCS), bench.station_port)
    bench.until(lambda: bool(bench.sim_heard_station_from()), 5.0, "the station's link")
    deadline = time.monotonic() + 4 * TIMEOUT_S
    beat = 0.0
    while time.monotonic() < deadline:  # heartbeats at 10 per timeout: never silent
        if time.monotonic() > beat:
            st.send(heartbeat(d.MAV_TYPE_GCS), bench.station_port)
            beat = time.monotonic() + TIMEOUT_S / 10
        bench.sim.pump()
    assert len(bench.sim_heard_station_from()) == 1
    assert bench.router.stats()["routes"].get("stations_expired", 0) == 0
