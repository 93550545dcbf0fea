"""A MAVLink router between the fleet and ground stations.

`Routes` is the pure decision (who gets a packet); `UdpRouter` moves the bytes
on two sockets in a thread of its own, forwarding each datagram as it arrives
(no polling). The rules, as MAVLink routing has them:

- a packet never goes back to the link it came from;
- from a ground link, a packet that names a `target_system` goes to the fleet
  links where that system was seen (all of them while it is unknown); one that
  names none goes to every fleet link; ground stations do not hear each other;
- the project's own FLEET_* messages stay off the ground links (but with
  `own_messages`).

One link per station, as mavlink-router and MAVProxy keep per-link state and SITL
serves each link on its own: every station that talks to the router (on a station
port of the port plan, `fleettrack.ports.PortPlan.station`, or the listening port)
gets an upstream socket of its own towards the fleet. The simulator (as SITL) keeps
each link's stream rates, replies and sequence counters, so what reaches a station's
upstream goes to that station alone: SET_MESSAGE_INTERVAL or REQUEST_DATA_STREAM
from station A sets A's streams only, A's COMMAND_ACK, PARAM_VALUE, MISSION_* and
TIMESYNC replies reach A only, and telemetry and STATUSTEXT, which the simulator
sends on every link, reach each station once. The configured outputs (`--gcs`, which
may only listen, as QGroundControl does) share the fleet socket's link. At most
`MAX_STATION_LINKS` stations get their own link; more share the outputs' (counted,
`stations_over_limit`). A station silent for `peer_timeout_s` (wall s, 30 by default,
as the simulator's `--peer-timeout`; stations send HEARTBEAT at 1 Hz) is forgotten:
its upstream socket is closed and its per-link state freed (counted,
`stations_expired`), so the simulator's link to it expires in turn; a station that
talks again gets a fresh link. The configured outputs never expire.

The bytes are passed on unchanged, so each vehicle's sequence counter on the
ground link reaches every station intact (MAVProxy `link` shows the real loss).

With the fleet's signing key (a signed fleet: `up --signing-key`), both sides check
signatures with the codec's signing (`fleettrack.mavlink.codec`): a packet that is
unsigned (but RADIO_STATUS, as ArduPilot), badly signed or replayed is refused and
counted (`UdpRouter.stats()`; `up` writes them to router-stats.json), never passed on.
A station signs with the same key (docs/simulator.md: MAVProxy, pymavlink, MAVSDK);
signed bytes pass unchanged, so the simulator checks them again.
"""

from __future__ import annotations

import contextlib
import logging
import math
import selectors
import socket
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.runtime import enlarge_receive_buffer

log = logging.getLogger(__name__)
Addr = tuple[str, int]


MAX_STATION_LINKS = 32
"""Stations with an upstream link of their own (each one socket); more share the outputs'."""

PEER_TIMEOUT_S = 30.0
"""A station silent this long (wall s) loses its link, as at the simulator's ground port."""


@dataclass(frozen=True, slots=True)
class Link:
    side: str  # "fleet" or "ground"
    addr: Addr
    port: int = 0  # the router's own port this link is reached on (its socket)


@dataclass
class Routes:
    """Who gets a packet, and which upstream link (a local port) serves which station.

    `shared` is the fleet socket's port: the link of the outputs and of stations beyond
    `max_links`; a station paired with `pair` has an upstream port of its own. Time is an
    argument (`heard_from`, `expire`): a station silent for `peer_timeout_s` is forgotten."""

    own_messages: bool = False
    shared: int = 0
    max_links: int = MAX_STATION_LINKS
    peer_timeout_s: float = PEER_TIMEOUT_S
    systems: dict[int, set[Addr]] = field(default_factory=dict)
    fleet: dict[Addr, None] = field(default_factory=dict)
    ground: dict[Link, None] = field(default_factory=dict)
    outputs: set[Link] = field(default_factory=set)
    upstream: dict[Link, int] = field(default_factory=dict)  # station -> its upstream port
    station_at: dict[int, Link] = field(default_factory=dict)  # upstream port -> station
    heard: dict[Link, float] = field(default_factory=dict)  # station -> last heard (s)
    counters: Counter[str] = field(default_factory=Counter)

    def add(self, link: Link) -> None:
        if link.side == "fleet":
            self.fleet.setdefault(link.addr, None)
        else:
            self.ground.setdefault(link, None)

    def add_output(self, link: Link) -> None:
        """A configured output: a station that may only listen; it shares the fleet link."""
        self.add(link)
        self.outputs.add(link)

    def needs_upstream(self, link: Link) -> bool:
        """Whether station `link` should now get an upstream link of its own."""
        if link.side != "ground" or link in self.upstream or link in self.outputs:
            return False
        if len(self.upstream) >= self.max_links:
            self.counters["stations_over_limit"] += 1
            return False
        return True

    def pair(self, station: Link, port: int) -> None:
        """Station `station` talks to the fleet from local port `port` from now on."""
        self.add(station)
        self.upstream[station] = port
        self.station_at[port] = station

    def heard_from(self, station: Link, now_s: float) -> None:
        """Station `station` sent a packet that was taken at `now_s`; outputs never expire."""
        if station.side == "ground" and station not in self.outputs:
            self.heard[station] = now_s

    def expire(self, now_s: float) -> list[int]:
        """Forget the stations silent for more than `peer_timeout_s` at `now_s`: no more
        packets to them, their per-link state dropped; the upstream ports they held are
        returned (their sockets to close). One that talks again is a new station."""
        gone = [s for s, t in self.heard.items() if now_s - t > self.peer_timeout_s]
        freed: list[int] = []
        for station in gone:
            del self.heard[station]
            self.ground.pop(station, None)
            port = self.upstream.pop(station, None)
            if port is not None:
                self.station_at.pop(port, None)
                freed.append(port)
            self.counters["stations_expired"] += 1
        return freed

    def route(self, src: Link, sysid: int, name: str, target_system: int) -> list[Link]:
        """The links one packet goes to."""
        self.add(src)
        if src.side == "fleet":
            self.systems.setdefault(sysid, set()).add(src.addr)
            if name.startswith("FLEET_") and not self.own_messages:
                self.counters["own_held_back"] += 1
                return []
            station = self.station_at.get(src.port)
            if station is not None:  # that station's own link: its streams and replies
                return [station]
            return [g for g in self.ground if g not in self.upstream]
        port = self.upstream.get(src, self.shared)
        addrs = list(self.fleet)
        if target_system and (known := self.systems.get(target_system)):
            addrs = [a for a in addrs if a in known]
        return [Link("fleet", a, port) for a in addrs]


class UdpRouter:
    """The fleet side on `fleet_sock` (the simulator sends there; replies go to the sender),
    the ground on `ground_sock`, to `outputs` and to whoever sends to it, and on each of
    `station_ports` (bound here, on `host`); each station's own upstream socket is opened
    here when its first packet is taken, and closed once it is silent for `peer_timeout_s`."""

    def __init__(self, fleet_sock: socket.socket, outputs: list[Addr],
                 ground_sock: socket.socket | None = None, own_messages: bool = False,
                 listen_port: int = 0, signing_key: bytes | None = None,
                 station_ports: Sequence[int] = (), host: str = "127.0.0.1",
                 peer_timeout_s: float = PEER_TIMEOUT_S):
        self.fleet_sock = fleet_sock
        self._own_ground = ground_sock is None
        self.ground_sock = ground_sock or socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if self._own_ground:
            self.ground_sock.bind((host, listen_port))
        self._socks: dict[int, tuple[str, socket.socket]] = {}  # local port -> side, socket
        self._owned: list[socket.socket] = []  # station ports and upstreams: closed in stop()
        self._new: list[int] = []  # sockets opened since the selector last looked
        self._add_sock("fleet", fleet_sock)
        self._add_sock("ground", self.ground_sock)
        try:
            for port in station_ports:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._owned.append(s)
                s.bind((host, port))
                self._add_sock("ground", s)
        except OSError:
            self._close_owned()
            raise
        self.station_ports = [s.getsockname()[1] for s in self._owned]
        self.routes = Routes(own_messages, shared=self._port(fleet_sock),
                             peer_timeout_s=peer_timeout_s)
        for addr in outputs:
            self.routes.add_output(Link("ground", addr, self._port(self.ground_sock)))
        self.signing = signing_key is not None
        self._codec = {side: mc.Codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT,
                                      signing_key=signing_key)
                       for side in ("fleet", "ground")}
        self.sim_time_s = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @staticmethod
    def _port(sock: socket.socket) -> int:
        return int(sock.getsockname()[1])

    def _add_sock(self, side: str, sock: socket.socket) -> int:
        # every socket the router reads: one stall of its thread must not overflow it
        # (the fleet's streams arrive in bursts of a step's datagrams)
        enlarge_receive_buffer(sock)
        port = self._port(sock)
        self._socks[port] = (side, sock)
        self._new.append(port)
        return port

    def _close_owned(self) -> None:
        for s in self._owned:
            s.close()
        self._owned.clear()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="mavlink-router", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._own_ground:
            self.ground_sock.close()
        self._close_owned()

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        while not self._stop.is_set():
            while self._new:  # the sockets opened meanwhile (a new station's upstream)
                port = self._new.pop()
                side, sock = self._socks[port]
                sel.register(sock, selectors.EVENT_READ, (side, port))
            for key, _ in sel.select(timeout=0.2):
                rx: Any = key.fileobj
                with contextlib.suppress(BlockingIOError, InterruptedError):
                    try:
                        data, addr = rx.recvfrom(65536)
                    except OSError:
                        continue
                    self.on_datagram(key.data[0], data, addr, key.data[1])
            self._expire(sel, time.monotonic())
        sel.close()

    def _expire(self, sel: selectors.BaseSelector, now_s: float) -> None:
        """Close the upstream sockets of the stations silent for the peer timeout."""
        for port in self.routes.expire(now_s):
            side, sock = self._socks.pop(port)
            if port in self._new:
                self._new.remove(port)
            else:
                with contextlib.suppress(KeyError, ValueError):
                    sel.unregister(sock)
            self._owned.remove(sock)
            sock.close()
            log.info("station on port %d silent for %.0f s: its link is closed", port,
                     self.routes.peer_timeout_s)

    def stats(self) -> dict[str, Any]:
        """Routing counters, the stations with a link of their own and, per side, what the
        codec took and refused."""
        return {"signing": self.signing, "routes": dict(self.routes.counters),
                "station_links": len(self.routes.upstream),
                "codec": {side: c.counters.as_dict() for side, c in self._codec.items()}}

    def _open_upstream(self, station: Link) -> None:
        """A socket of the station's own towards the fleet (the simulator serves it as a link
        of its own); on the fleet socket's host."""
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind((self.fleet_sock.getsockname()[0], 0))
        except OSError as exc:
            s.close()
            self.routes.counters["upstream_failed"] += 1
            log.warning("no own link for station %s:%d: %s", *station.addr, exc)
            return
        self._owned.append(s)
        self.routes.pair(station, self._add_sock("fleet", s))
        log.info("station %s:%d on port %d has its own link", *station.addr, station.port)

    def on_datagram(self, side: str, data: bytes, addr: Addr, port: int | None = None) -> None:
        """One datagram from `addr` on the router's port `port` (default: the side's first
        socket)."""
        if port is None:
            port = self._port(self.fleet_sock if side == "fleet" else self.ground_sock)
        src = Link(side, addr, port)
        out: dict[Link, list[bytes]] = {}
        msg: Any
        now_s = time.time() if self.signing else None  # signing: refuse stale new streams
        msgs = self._codec[side].decode(data, now_s=now_s)
        if msgs and side == "ground":  # refused packets open no link and keep none
            self.routes.heard_from(src, time.monotonic())
        if msgs and self.routes.needs_upstream(src):
            self._open_upstream(src)
        for msg in msgs:
            name = msg.get_type()
            if side == "fleet" and name == "GLOBAL_POSITION_INT" \
                    and msg.get_srcSystem() == ids.TARGET_SYSTEM and port == self.routes.shared:
                self.sim_time_s = max(self.sim_time_s, msg.time_boot_ms / 1000.0)
            for dst in self.routes.route(src, msg.get_srcSystem(), name,
                                         getattr(msg, "target_system", 0)):
                out.setdefault(dst, []).append(bytes(msg.get_msgbuf()))
        for dst, packets in out.items():
            entry = self._socks.get(dst.port)
            if entry is None:
                continue
            with contextlib.suppress(OSError):
                entry[1].sendto(b"".join(packets), dst.addr)
            self.routes.counters[f"to_{dst.side}"] += len(packets)


def main(argv: list[str] | None = None) -> int:
    """`python -m fleettrack.router`: route between a simulator's ground output and stations."""
    import argparse
    import signal

    from fleettrack.ports import parse_udp
    p = argparse.ArgumentParser(
        prog="python -m fleettrack.router",
        description="MAVLink router between a fleet (the simulator's --gcs output) and "
        "ground stations: commands reach the vehicle they address, replies come back, "
        "nothing is echoed, the project's own messages stay off the ground link.")
    p.add_argument("--fleet-port", type=int, required=True, metavar="PORT",
                   help="UDP port the simulator sends to (its --gcs udp:127.0.0.1:PORT)")
    p.add_argument("--out", action="append", default=[], metavar="udp:HOST:PORT",
                   help="a ground station listening there (MAVProxy/QGC/MAVSDK udpin); "
                   "repeatable")
    p.add_argument("--listen", type=int, default=0, metavar="PORT",
                   help="also take ground stations that connect here (MAVSDK udpout://)")
    p.add_argument("--station", type=int, action="append", default=[], metavar="PORT",
                   help="a station port: each station that sends here gets its own link "
                   "(streams, replies) to the fleet; repeatable")
    p.add_argument("--peer-timeout", type=float, default=PEER_TIMEOUT_S, metavar="S",
                   help="a station silent this long (wall s) loses its link; one that talks "
                   "again gets a new one (default %(default)g; --out never expires)")
    p.add_argument("--own-messages", action="store_true",
                   help="pass the project's FLEET_* messages to the ground too")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="the fleet's MAVLink 2 signing key file: refuse (and count) what is "
                   "not signed with it, on both sides")
    a = p.parse_args(argv)
    from fleettrack.runtime import load_signing_key
    if not (math.isfinite(a.peer_timeout) and a.peer_timeout > 0):
        p.error(f"--peer-timeout must be a finite number > 0, got {a.peer_timeout:g}")
    try:
        outs = [parse_udp(o, "--out") for o in a.out]
        key = load_signing_key(a.signing_key)
    except ValueError as exc:
        p.error(str(exc))
    fleet = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        fleet.bind(("127.0.0.1", a.fleet_port))
    except OSError as exc:
        p.error(f"--fleet-port {a.fleet_port}: {exc.strerror}")
    try:
        router = UdpRouter(fleet, outs, own_messages=a.own_messages, listen_port=a.listen,
                           signing_key=key, station_ports=a.station,
                           peer_timeout_s=a.peer_timeout)
    except OSError as exc:
        fleet.close()
        p.error(f"--listen/--station: {exc.strerror}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s router %(message)s")
    log.info("fleet on :%d, ground on :%d, stations on %s, outputs %s", a.fleet_port,
             router.ground_sock.getsockname()[1], router.station_ports, outs)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    router.start()
    with contextlib.suppress(KeyboardInterrupt):
        done.wait()
    router.stop()
    log.info("stats %s", router.stats())
    fleet.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
