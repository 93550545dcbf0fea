"""Ground-link benchmark: the router's latency, and what a station sees of the fleet.

Starts `python -m sim --plain` (8 SITL-like vehicles, paper.toml) with its ground
output into a `fleettrack.router.UdpRouter` running in this process, and a ground
station socket on one router output. For every datagram it takes the time it reached
the router's fleet socket and the time the station received it (one clock, one
process): the router's added latency, p50 / p99 / max. The simulator-to-router hop is
one loopback sendto (tens of microseconds) on top. It also counts what the station got:
vehicles seen, the target's component, FLEET_* messages (should be none), and loss by
sequence numbers per (system, component).

    .venv/bin/python benchmarks/bench_ground.py [--seconds 20]
"""

from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fleettrack.launcher import free_base_port  # noqa: E402
from fleettrack.mavlink import codec as mc  # noqa: E402
from fleettrack.router import UdpRouter  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    station = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    station.bind(("127.0.0.1", 0))
    station.settimeout(0.5)
    fleet_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fleet_sock.bind(("127.0.0.1", 0))
    router = UdpRouter(fleet_sock, [station.getsockname()])
    arrived: dict[bytes, float] = {}
    on_datagram = router.on_datagram

    def timed(side: str, data: bytes, addr: tuple[str, int], port: int | None = None) -> None:
        if side == "fleet":
            arrived[data] = time.perf_counter()
        on_datagram(side, data, addr, port)

    router.on_datagram = timed  # type: ignore[method-assign]
    router.start()
    out = Path(tempfile.mkdtemp(prefix="bench-ground-"))
    sim = subprocess.Popen(
        [sys.executable, "-m", "sim", "--plain", "--scenario", str(ROOT / "scenarios/paper.toml"),
         "--duration", str(args.seconds + 30), "--base-port", str(free_base_port(8)),
         "--wait-followers", "0", "--gcs", f"udp:127.0.0.1:{fleet_sock.getsockname()[1]}",
         "--out", str(out)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    lat_ms: list[float] = []
    codec = mc.Codec(254, 190)
    last_seq: dict[tuple[int, int], int] = {}
    lost = received = own = datagrams = 0
    per_type: dict[str, int] = defaultdict(int)
    t_end = time.monotonic() + args.seconds
    try:
        while time.monotonic() < t_end:
            try:
                data = station.recv(65536)
            except TimeoutError:
                continue
            now = time.perf_counter()
            datagrams += 1
            t0 = arrived.pop(data, None)
            if t0 is not None:
                lat_ms.append((now - t0) * 1e3)
            for msg in codec.decode(data):
                received += 1
                key = (msg.get_srcSystem(), msg.get_srcComponent())
                seq = msg.get_seq()
                if key in last_seq:
                    lost += (seq - last_seq[key] - 1) % 256
                last_seq[key] = seq
                per_type[msg.get_type()] += 1
                own += msg.get_type().startswith("FLEET_")
    finally:
        sim.send_signal(signal.SIGTERM)
        sim.wait(timeout=10)
        router.stop()
        fleet_sock.close()
        station.close()
    lat = np.array(lat_ms)
    print(f"router latency over {lat.size} of {datagrams} datagrams: "
          f"p50 {np.percentile(lat, 50):.3f} ms, p99 {np.percentile(lat, 99):.3f} ms, "
          f"max {lat.max():.3f} ms")
    print(f"station got {received} messages from {sorted(last_seq)}; lost by sequence: {lost} "
          f"({100.0 * lost / max(1, received + lost):.2f} %); FLEET_* messages: {own}")
    print("per type:", dict(sorted(per_type.items())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
