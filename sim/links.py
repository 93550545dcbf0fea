"""The simulator's links to ground stations: the ground port, and other peers of the
autopilot ports (a ground station pointed at one vehicle, as at SITL).

Each (vehicle, peer) pair has its own codec, so its own sequence counter: MAVProxy
`link` counts loss per link. Nothing here is recorded in the tlog but the target's
GLOBAL_POSITION_INT (through `send`); the rest is counted in `peers`.

A signed fleet signs these links too, as ArduPilot does once signing is on: what the
ground port and an autopilot port send is signed with the fleet's key, and what they
receive unsigned (but RADIO_STATUS) or badly signed is refused before any vehicle sees
it, counted in `ground_rx` and `port_rx` (sim-stats.json `codec.ground`,
`codec.autopilots`). Who may command a vehicle: a ground station on the ground port,
the companion or a ground station on the vehicle's own autopilot port; signed, in a
signed fleet. The hub port acts on no command, and no port on a message with another
follower's system id (`peers["refused_follower_ids"]`): a neighbour, even signed,
commands no vehicle.

Each link has its own state, as on SITL: stream rates (`CopterService.link`), replies
(to the link that asked) and sequence. STATUSTEXT is the vehicle's news and goes to every
link, as SITL's `send_text` does, even the text of a reply ("Arming motors" after the
ack): the asker gets it after its reply, every other ground link and every other peer of
the vehicle's autopilot port (not its companion, whose own replies it gets) at once.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.mavlink.geo import Home
from fleettrack.sim.autopilot import CopterService
from sim.outbox import Outbox

log = logging.getLogger(__name__)
dialect = mc.dialect
Addr = tuple[str, int]

STREAM_EVERY_S = 0.02
"""How often the streams are looked at between steps (wall time): rates up to 50 Hz."""

MAX_STEP_S = 0.05
"""Plain autopilots: the airframe's longest integration step (between simulation steps
it is flown to the time the streams report)."""

NEWS = frozenset({"STATUSTEXT"})
"""Replies that go to every link (SITL's send_text), not only to the link that asked."""

TARGET_COMPONENT = dialect.MAV_COMP_ID_USER1
"""The target's component: not 1 (MAV_COMP_ID_AUTOPILOT1), so no tool takes it for a vehicle."""


class Endpoint(asyncio.DatagramProtocol):
    def __init__(self, on_datagram: Callable[[bytes, Any], None]):
        self.on_datagram = on_datagram

    def datagram_received(self, data: bytes, addr: Any) -> None:
        try:
            self.on_datagram(data, addr)
        except Exception:  # a bug must not stop the socket: log it and go on
            log.exception("error handling a datagram from %s", addr)

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable: peer not up yet
        log.debug("udp error: %s", exc)


def target_heartbeat() -> Any:
    """The target's HEARTBEAT: a generic thing with no autopilot (pymavlink, MAVProxy and
    MAVSDK do not count it as a vehicle; QGroundControl only takes component 1)."""
    return dialect.MAVLink_heartbeat_message(dialect.MAV_TYPE_GENERIC,
                                             dialect.MAV_AUTOPILOT_INVALID, 0, 0,
                                             dialect.MAV_STATE_ACTIVE, 3)


class PeerLinks:
    def __init__(self, services: dict[int, CopterService], home: Home, outbox: Outbox,
                 send: Callable[..., None], clock: Callable[[], float] | None = None,
                 key: bytes | None = None, peer_timeout_s: float = 30.0):
        self.services = services
        self.home = home
        self.out = outbox
        self.send = send  # Ground._send(codec, msg, addr, transport, record=...)
        self.clock = clock  # paces the streams (None: simulation time)
        self.key = key
        self.ground: dict[Addr, None] = {}  # ground port peers: --gcs and whoever talks to it
        # when each peer that talked (a station on the ground port or an autopilot port)
        # was last heard, wall monotonic s; the fixed outputs (--gcs) are not here: they
        # never expire
        self.heard: dict[Addr, float] = {}
        self.peer_timeout_s = peer_timeout_s
        self.peers: Counter[str] = Counter()
        self.transport: asyncio.DatagramTransport | None = None
        # each vehicle's autopilot port and its companion (set by the simulator's shell)
        self.ports: dict[int, asyncio.DatagramTransport] = {}
        self.companions: dict[int, Addr] = {}
        self._codecs: dict[tuple[int, Any], mc.Codec] = {}
        # what ground stations send to the ground port (sim-stats.json codec.ground)
        self.ground_rx = mc.Codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT, signing_key=key)
        # what other peers send to autopilot port i (counted with the port's codec in stats)
        self.port_rx = {i: mc.Codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT, signing_key=key)
                        for i in services}
        self.flown_s = 0.0  # plain autopilots: flown up to this simulation time

    def codec(self, uav: int, peer: Any) -> mc.Codec:
        c = self._codecs.get((uav, peer))
        if c is None:  # a ground station's link: its own sequence, signed in a signed fleet
            c = self._codecs[(uav, peer)] = mc.Codec(uav, ids.AUTOPILOT_COMPONENT,
                                                     signing_key=self.key)
        return c

    def target_codec(self, peer: Any) -> mc.Codec:
        """The target's codec on a ground link: its own sequence there too (one codec for
        all links would leave gaps on each); signed as the run's other records."""
        c = self._codecs.get((ids.TARGET_SYSTEM, peer))
        if c is None:
            c = self._codecs[(ids.TARGET_SYSTEM, peer)] = mc.Codec(
                ids.TARGET_SYSTEM, TARGET_COMPONENT, signing_key=self.key)
        return c

    def fly(self, dt: float, t: float) -> list[tuple[float, float]]:
        """Fly every simulated autopilot to time t (two half steps); their east/north
        positions, follower 1 first (where a range topology's links come from)."""
        out = []
        for srv in self.services.values():
            v = srv.vehicle
            v.step(dt / 2.0, t)
            v.step(dt / 2.0, t)
            out.append(v.position_m[:2])
        return out

    def fly_to(self, t: float) -> list[tuple[float, float]]:
        """Plain autopilots: fly every vehicle on from where it was flown to, to time t, in
        steps of at most MAX_STEP_S (between the simulation's steps too, so streams at up
        to 50 Hz report where the vehicle is); their east/north positions, as `fly`."""
        span = t - self.flown_s
        if span > 0:
            n = max(1, math.ceil(span / MAX_STEP_S - 1e-9))
            h = span / n
            for srv in self.services.values():
                for j in range(1, n + 1):
                    srv.vehicle.step(h, self.flown_s + j * h)
            self.flown_s = t
        return [srv.vehicle.position_m[:2] for srv in self.services.values()]

    # -- other peers of an autopilot port ----------------------------------------

    def on_autopilot(self, uav: int, data: bytes, addr: Addr, t_s: float,
                     tr: asyncio.DatagramTransport) -> list[Any]:
        """Another peer's datagram on autopilot port `uav`: answered; its messages returned."""
        srv = self.services[uav]
        msgs = self.port_rx[uav].decode(data, now_s=time.time() if self.key else None)
        if msgs:  # SITL streams to whoever talks to it (a refused packet opens no link)
            srv.link(addr)
            self.heard[addr] = time.monotonic()
        for msg in msgs:
            if self._station(msg, uav):
                replies = srv.handle(msg, t_s, addr)
                for reply in replies:
                    self._to_peer(uav, addr, reply, tr)
                self.news(uav, replies, addr)
        return msgs

    def _station(self, msg: Any, uav: int | None = None) -> bool:
        """Whether `msg` is a station's, to act on: never one with another follower's
        system id (a neighbour commands no vehicle; no follower talks to the ground port)."""
        src = msg.get_srcSystem()
        if src != uav and src in self.services:
            self.peers["refused_follower_ids"] += 1
            return False
        return True

    def autopilot_streams(self, uav: int, t_s: float, skip: Addr,
                          tr: asyncio.DatagramTransport) -> None:
        srv = self.services[uav]
        for peer in [p for p in srv.links if p != skip and p not in self.ground]:
            for msg in srv.due(peer, t_s, self.clock() if self.clock else None):
                self._to_peer(uav, peer, msg, tr)

    def autopilot_news(self, uav: int, news: list[Any], skip: Addr,
                       tr: asyncio.DatagramTransport) -> None:
        """The vehicle's news (STATUSTEXT, MISSION_ITEM_REACHED, ...) to the other peers of
        its autopilot port, as SITL sends them on every link."""
        srv = self.services[uav]
        companion = self.companions.get(uav)
        for peer in [p for p in srv.links
                     if p != skip and p != companion and p not in self.ground]:
            for msg in news:
                self._to_peer(uav, peer, msg, tr)

    def news(self, uav: int, replies: list[Any], asker: Addr) -> None:
        """The STATUSTEXT among `replies` to the link `asker`, to every other link: each
        ground link and each peer of the vehicle's autopilot port but its companion."""
        news = [m for m in replies if m.get_type() in NEWS]
        if not news:
            return
        for gcs in self.ground:
            if gcs != asker:
                for msg in news:
                    self.send(self.codec(uav, gcs), msg, gcs, self.transport, record=False)
        tr = self.ports.get(uav)
        if tr is not None:
            self.autopilot_news(uav, news, asker, tr)

    def companion_news(self, uav: int, raw: bytes, skip: Addr | None,
                       tr: asyncio.DatagramTransport) -> None:
        """A companion's STATUSTEXT (a pilot's override, a lost simulator), as it came, to
        every ground link and the other peers of its vehicle's autopilot port: a router
        forwards a component's texts to every station."""
        self.peers["companion_texts"] += 1
        if self.transport is not None:
            for gcs in self.ground:
                self.out.queue(self.transport, gcs, raw)
        for peer in [p for p in self.services[uav].links if p != skip and p not in self.ground]:
            self.out.queue(tr, peer, raw)

    def _to_peer(self, uav: int, peer: Addr, msg: Any, tr: asyncio.DatagramTransport) -> None:
        self.peers[f"sent_{msg.get_type()}"] += 1
        self.out.queue(tr, peer, self.codec(uav, peer).encode(
            msg, now_s=time.time() if self.key else None))

    # -- the ground port ------------------------------------------------------------

    def on_ground(self, data: bytes, addr: Addr, t_s: float) -> None:
        """A ground station's messages: each to the vehicle(s) it addresses, replies back."""
        msgs = self.ground_rx.decode(data, now_s=time.time() if self.key else None)
        if msgs:  # a refused packet (unsigned, in a signed fleet) opens no link
            self.ground.setdefault(addr, None)
            self.heard[addr] = time.monotonic()
        for msg in msgs:
            self.peers[f"ground_{msg.get_type()}"] += 1
            if not self._station(msg):
                continue
            for i, srv in self.services.items():
                replies = srv.handle(msg, t_s, addr)
                for reply in replies:
                    self.send(self.codec(i, addr), reply, addr, self.transport, record=False)
                self.news(i, replies, addr)

    def expire(self, now: float) -> None:
        """Forget the peers silent for `peer_timeout_s` (wall s): no more streams to an
        address that sent one packet long ago; one that talks again starts a new link."""
        gone = [a for a, t in self.heard.items() if now - t > self.peer_timeout_s]
        for addr in gone:
            del self.heard[addr]
            self.ground.pop(addr, None)
            for srv in self.services.values():
                srv.links.pop(addr, None)
            self.peers["expired"] += 1
            log.info("peer %s:%d silent for %.0f s: no more streams to it", *addr,
                     self.peer_timeout_s)

    def ground_streams(self, t_s: float) -> None:
        """The vehicles' streams due on each ground link (as each link asked)."""
        clock_s = self.clock() if self.clock else None
        for gcs in self.ground:
            for i, srv in self.services.items():
                for msg in srv.due(gcs, t_s, clock_s):
                    self.send(self.codec(i, gcs), msg, gcs, self.transport, record=False)

    def ground_tick(self, t_s: float, k: int, truth: Any, target_every: int
                    ) -> dict[int, list[Any]]:
        """The vehicles' streams (as each link asked) and the target's position; each
        vehicle's news, sent to the ground links, returned."""
        news = {i: srv.statustexts() for i, srv in self.services.items()}
        if self.heard:
            self.expire(time.monotonic())
        self.ground_streams(t_s)
        position = None
        if k % target_every == 0:
            lat, lon, a = self.home.from_enu(float(truth[0]), float(truth[1]), 0.0)
            vel = (float(truth[3]), float(truth[2]), 0.0) if len(truth) > 2 else (0.0,) * 3
            position = mc.global_position_int_msg(t_s, lat, lon, a, vel_ned_mps=vel)
        for j, gcs in enumerate(self.ground):
            for i in self.services:
                for msg in news[i]:
                    self.send(self.codec(i, gcs), msg, gcs, self.transport, record=False)
            target = self.target_codec(gcs)
            if k % 10 == 0:
                self.send(target, target_heartbeat(), gcs, self.transport, record=False)
            if position is not None:  # recorded once, the first link's copy
                self.send(target, position, gcs, self.transport, record=j == 0)
        return news


def make_services(scenario: Any, truth0: Any, home: Home, plain: bool,
                  alt_m: float = 20.0, clock_faults: tuple[tuple[float, float], ...] = ()
                  ) -> dict[int, CopterService]:
    """One simulated ArduCopter per follower, at its ring slot around the target's start:
    plain ones on the ground, disarmed (as SITL boots); lockstep ones in the air, GUIDED.
    `clock_faults`: each one's boot clock (offset s, drift ppm), follower 1 first."""
    import math

    from fleettrack.sim.streams import FAULTY_CLOCK_BOOTED_S, AutopilotClock
    from fleettrack.sim.vehicle import Vehicle
    out = {}
    n = scenario.n_uavs
    for i in range(1, n + 1):
        angle = 2.0 * math.pi * (i - 1) / n
        e = truth0[0] + scenario.radius_m * math.cos(angle)
        y = truth0[1] + scenario.radius_m * math.sin(angle)
        v = (Vehicle((e, y, 0.0), home_m=(e, y, 0.0)) if plain
             else Vehicle.flying((e, y, alt_m), home_m=(e, y, 0.0)))
        clock = None
        if clock_faults:
            offset_s, drift_ppm = clock_faults[i - 1]
            clock = AutopilotClock(offset_s, drift_ppm, FAULTY_CLOCK_BOOTED_S)
        out[i] = CopterService(i, v, home, clock=clock)
    return out


GLOBAL_POSITION_EVERY = 5
"""Lockstep: GLOBAL_POSITION_INT to the companion every 5th step, LOCAL_POSITION_NED every step."""


def lockstep_stream(k: int) -> list[str]:
    """What the lockstep companion gets from its autopilot at step k, in order."""
    every = k % GLOBAL_POSITION_EVERY == 0
    return ["HEARTBEAT"] * (k % 10 == 0) + ["GLOBAL_POSITION_INT"] * every + [
        "POSITION_TARGET_LOCAL_NED"] * every + ["LOCAL_POSITION_NED"]


def fleet_codecs(n: int, key: bytes | None) -> tuple[mc.Codec, dict[int, mc.Codec],
                                                     dict[int, mc.Codec]]:
    """The hub's codec (light estimates), and each follower's sensor and autopilot codecs."""
    fleet = ids.fleet_systems(n)

    def codec(system: int, component: int, hub: bool = False) -> mc.Codec:
        return mc.Codec(system, component, signing_key=key, allowed_systems=fleet,
                        light_estimates=hub)

    return (codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT, hub=True),
            {i: codec(i, ids.SENSOR_COMPONENT) for i in range(1, n + 1)},
            {i: codec(i, ids.AUTOPILOT_COMPONENT) for i in range(1, n + 1)})


async def resolve_companions(cfg: Any, n: int, fleet: Any = None) -> dict[int, Addr]:
    """Each companion's address, resolved once (a hostname in sendto: a lookup per datagram):
    the fleet file's (`fleet`, direct links), else --uav-host on the port plan."""
    from fleettrack.runtime import resolve_udp
    out = {}
    for i in range(1, n + 1):
        host, port = fleet.address(i) if fleet else (cfg.uav_address(i), cfg.ports.companion(i))
        try:
            out[i] = await resolve_udp(host, port, attempts=50)
        except OSError:
            raise OSError(f"cannot resolve companion host {host!r} for UAV {i}") from None
    return out
