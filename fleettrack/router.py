"""A MAVLink router between the fleet and ground stations.

`Routes` is the pure decision (who gets a packet); `UdpRouter` moves the bytes
on two sockets in a thread of its own, forwarding each datagram as it arrives
(no polling). The rules, as MAVLink routing has them:

- a packet never goes back to the link it came from;
- from the fleet side, a packet goes to every ground link (the project's own
  FLEET_* messages only with `own_messages`);
- from a ground link, a packet that names a `target_system` goes to the fleet
  links where that system was seen (all of them while it is unknown); one that
  names none goes to every fleet link; ground stations do not hear each other.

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
import selectors
import socket
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids

log = logging.getLogger(__name__)
Addr = tuple[str, int]


@dataclass(frozen=True, slots=True)
class Link:
    side: str  # "fleet" or "ground"
    addr: Addr


@dataclass
class Routes:
    own_messages: bool = False
    systems: dict[int, set[Link]] = field(default_factory=dict)
    fleet: dict[Link, None] = field(default_factory=dict)
    ground: dict[Link, None] = field(default_factory=dict)
    counters: Counter[str] = field(default_factory=Counter)

    def add(self, link: Link) -> None:
        (self.fleet if link.side == "fleet" else self.ground).setdefault(link, None)

    def route(self, src: Link, sysid: int, name: str, target_system: int) -> list[Link]:
        """The links one packet goes to."""
        self.add(src)
        self.systems.setdefault(sysid, set()).add(src)
        if src.side == "fleet":
            if name.startswith("FLEET_") and not self.own_messages:
                self.counters["own_held_back"] += 1
                return []
            return [g for g in self.ground if g != src]
        if target_system:
            known = [lk for lk in self.systems.get(target_system, ()) if lk.side == "fleet"]
            if known:
                return known
        return [f for f in self.fleet if f != src]


class UdpRouter:
    """The fleet side on `fleet_sock` (the simulator sends there; replies go to the sender),
    the ground on `ground_sock`, to `outputs` and to whoever sends to it."""

    def __init__(self, fleet_sock: socket.socket, outputs: list[Addr],
                 ground_sock: socket.socket | None = None, own_messages: bool = False,
                 listen_port: int = 0, signing_key: bytes | None = None):
        self.fleet_sock = fleet_sock
        self._own_ground = ground_sock is None
        self.ground_sock = ground_sock or socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if self._own_ground:
            self.ground_sock.bind(("127.0.0.1", listen_port))
        self.routes = Routes(own_messages)
        for addr in outputs:
            self.routes.add(Link("ground", addr))
        self.signing = signing_key is not None
        self._codec = {side: mc.Codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT,
                                      signing_key=signing_key)
                       for side in ("fleet", "ground")}
        self.sim_time_s = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="mavlink-router", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._own_ground:
            self.ground_sock.close()

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.fleet_sock, selectors.EVENT_READ, "fleet")
        sel.register(self.ground_sock, selectors.EVENT_READ, "ground")
        while not self._stop.is_set():
            for key, _ in sel.select(timeout=0.2):
                sock: Any = key.fileobj
                with contextlib.suppress(BlockingIOError, InterruptedError):
                    try:
                        data, addr = sock.recvfrom(65536)
                    except OSError:
                        continue
                    self.on_datagram(key.data, data, addr)
        sel.close()

    def stats(self) -> dict[str, Any]:
        """Routing counters and, per side, what the codec took and refused."""
        return {"signing": self.signing, "routes": dict(self.routes.counters),
                "codec": {side: c.counters.as_dict() for side, c in self._codec.items()}}

    def on_datagram(self, side: str, data: bytes, addr: Addr) -> None:
        src = Link(side, addr)
        out: dict[Link, list[bytes]] = {}
        msg: Any
        now_s = time.time() if self.signing else None  # signing: refuse stale new streams
        for msg in self._codec[side].decode(data, now_s=now_s):
            name = msg.get_type()
            if side == "fleet" and name == "GLOBAL_POSITION_INT" \
                    and msg.get_srcSystem() == ids.TARGET_SYSTEM:
                self.sim_time_s = max(self.sim_time_s, msg.time_boot_ms / 1000.0)
            for dst in self.routes.route(src, msg.get_srcSystem(), name,
                                         getattr(msg, "target_system", 0)):
                out.setdefault(dst, []).append(bytes(msg.get_msgbuf()))
        for dst, packets in out.items():
            sock = self.fleet_sock if dst.side == "fleet" else self.ground_sock
            with contextlib.suppress(OSError):
                sock.sendto(b"".join(packets), dst.addr)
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
    p.add_argument("--own-messages", action="store_true",
                   help="pass the project's FLEET_* messages to the ground too")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="the fleet's MAVLink 2 signing key file: refuse (and count) what is "
                   "not signed with it, on both sides")
    a = p.parse_args(argv)
    from fleettrack.runtime import load_signing_key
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
    router = UdpRouter(fleet, outs, own_messages=a.own_messages, listen_port=a.listen,
                       signing_key=key)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s router %(message)s")
    log.info("fleet on :%d, ground on :%d, outputs %s", a.fleet_port,
             router.ground_sock.getsockname()[1], outs)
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
