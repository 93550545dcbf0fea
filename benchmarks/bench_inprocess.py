"""The fleet's own CPU cost per step, without the kernel: all nine in one process.

The simulator and the eight companions run on one event loop, the same classes
as the real processes, with their UDP sockets replaced by an in-memory network
that hands each datagram to its receiver on the next loop turn. What it prints
is the Python work per simulation step (simulator and companions apart), so a
change to the codec, the core or the shells can be judged without the noise of
nine processes sharing two cores. `--profile FILE` leaves a cProfile of it.

    .venv/bin/python benchmarks/bench_inprocess.py [--scenario FILE] [--duration S] [--repeat N]
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import functools
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, cast

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.config import CompanionConfig  # noqa: E402
from companion.node import CompanionNode, _Socket  # noqa: E402
from fleettrack.ports import PortPlan  # noqa: E402
from fleettrack.scenario import load_scenario  # noqa: E402
from fleettrack.scenario.world import generate  # noqa: E402
from fleettrack.tlog.writer import TlogWriter  # noqa: E402
from sim.config import SimConfig  # noqa: E402
from sim.ground import Ground, _Endpoint  # noqa: E402

HOST = "127.0.0.1"


class MemoryNet:
    """Datagrams between endpoints of one loop, delivered in order on the next loop turn.

    Each endpoint is bound with a role ("sim" or "companion"); the CPU time its
    datagrams take to handle is summed per role (`cpu_s`)."""

    def __init__(self) -> None:
        self.endpoints: dict[tuple[str, int], Any] = {}
        self.datagrams = 0
        self.cpu_s: dict[str, float] = {"sim": 0.0, "companion": 0.0}

    def bind(self, port: int, protocol: Any, role: str = "sim") -> MemoryTransport:
        receive = protocol.datagram_received
        cpu_s = self.cpu_s

        def timed(data: bytes, addr: tuple[str, int]) -> None:
            c0 = time.process_time()
            receive(data, addr)
            cpu_s[role] += time.process_time() - c0

        self.endpoints[(HOST, port)] = timed
        return MemoryTransport(self, (HOST, port))


class MemoryTransport:
    def __init__(self, net: MemoryNet, local: tuple[str, int]):
        self.net = net
        self.local = local

    def sendto(self, data: bytes, addr: tuple[str, int]) -> None:
        protocol = self.net.endpoints.get(addr)
        if protocol is not None:
            self.net.datagrams += 1
            asyncio.get_running_loop().call_soon(protocol, bytes(data), self.local)

    def close(self) -> None:
        pass


class MemoryGround(Ground):
    net: MemoryNet

    async def open(self) -> None:
        for i in range(1, self.n + 1):
            self._addr[i] = (HOST, self.cfg.ports.companion(i))
        self._gcs_addr = None
        self._hub = cast(asyncio.DatagramTransport,
                         self.net.bind(self.cfg.ports.hub, _Endpoint(self._on_hub)))
        for i in range(1, self.n + 1):
            endpoint = _Endpoint(functools.partial(self._on_autopilot, i))
            self._ap[i] = cast(asyncio.DatagramTransport,
                               self.net.bind(self.cfg.ports.autopilot(i), endpoint))

    def _tick(self, k: int) -> None:
        c0 = time.process_time()
        super()._tick(k)
        self.net.cpu_s["sim"] += time.process_time() - c0


class MemoryCompanion(CompanionNode):
    net: MemoryNet

    async def open(self) -> None:
        self._transport = cast(asyncio.DatagramTransport, self.net.bind(
            self.cfg.ports.companion(self.uav), _Socket(self), "companion"))
        await self.links.open(self.sendto)  # the hub's address, on the in-memory network
        await self.link.open()


def fly(scenario_path: Path, duration_s: float, out: Path) -> dict:
    sc = load_scenario(scenario_path)
    sc = replace(sc, duration_s=duration_s, score_from_s=min(sc.score_from_s, duration_s))
    ports = PortPlan(15000)
    net = MemoryNet()
    sim_cfg = SimConfig(scenario_path=str(scenario_path), speed=1e6, ports=ports, gcs=None,
                        out_dir=out, wait_followers_s=5.0)
    world = generate(sc, 1, sc.seed, first_run=0)
    ground = MemoryGround(sim_cfg, sc, world, TlogWriter(out / "run.tlog", flush_interval_s=0.5))
    ground.net = net
    nodes = []
    for i in range(1, sc.n_uavs + 1):
        node = MemoryCompanion(CompanionConfig(uav=i, scenario_path=str(scenario_path),
                                               ports=ports), sc)
        node.net = net
        nodes.append(node)

    async def main() -> None:
        tasks = [asyncio.create_task(n.run()) for n in nodes]
        await asyncio.sleep(0)
        await ground.run()
        for n in nodes:
            n.stop.set()
        await asyncio.gather(*tasks)

    from fleettrack.runtime import run_async

    run_async(main())
    steps = ground.step + 1
    return {"steps": steps, "datagrams": net.datagrams, "records": ground.records,
            "companions": sc.n_uavs, "cpu_s": net.cpu_s}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds (default 60)")
    ap.add_argument("--repeat", type=int, default=3, help="runs; the best is reported")
    ap.add_argument("--profile", default=None, metavar="FILE", help="cProfile one more run here")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    best = None
    for r in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            c0 = time.process_time()
            res = fly(Path(args.scenario), args.duration, Path(tmp))
            cpu = time.process_time() - c0
        per_step_ms = cpu / res["steps"] * 1e3
        companion_ms = res["cpu_s"]["companion"] / res["steps"] / res["companions"] * 1e3
        sim_ms = res["cpu_s"]["sim"] / res["steps"] * 1e3
        print(f"run {r + 1}: {res['steps']} steps, {res['datagrams']} datagrams, "
              f"{per_step_ms:.2f} ms CPU per step (all {res['companions'] + 1}); datagrams "
              f"handled per step: {companion_ms:.3f} ms each companion, {sim_ms:.3f} ms the "
              f"simulator's with its ticks (start-up and the loop: the rest)")
        if best is None or per_step_ms < best["per_step_ms"]:
            best = {"per_step_ms": per_step_ms, "steps": res["steps"],
                    "datagrams_per_step": res["datagrams"] / res["steps"],
                    "records_per_step": res["records"] / res["steps"],
                    "companion_ms": companion_ms, "sim_datagrams_ms": sim_ms}
    assert best is not None
    sim_s = 0.1 * best["steps"]
    print(f"best: {best['per_step_ms']:.2f} ms of Python per step for the whole fleet; "
          f"{best['per_step_ms'] * best['steps'] / sim_s / 1e3:.3f} CPU s per simulated second; "
          f"{best['datagrams_per_step']:.1f} datagrams per step; per step, a companion's "
          f"datagrams {best['companion_ms']:.3f} ms, the simulator's "
          f"{best['sim_datagrams_ms']:.3f} ms")
    if args.profile:
        with tempfile.TemporaryDirectory() as tmp:
            prof = cProfile.Profile()
            prof.runcall(fly, Path(args.scenario), args.duration, Path(tmp))
            prof.dump_stats(args.profile)
        print(f"profile: {args.profile}")
    if args.json:
        Path(args.json).write_text(json.dumps(best, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
