"""One companion's Python per step, on a recorded input: the live fleet's biggest cost.

A 16-follower fleet spends about 80 % of its CPU in its companions. This records,
once, every datagram follower `--uav` receives in a lockstep flight of the fleet in
one process (`bench_inprocess.py`'s in-memory network), then feeds them to fresh
`CompanionNode`s, in order, with no network and no other process: what is timed is
the companion's own handling of a step's datagrams (decode, the core step, three
consensus rounds, encode). Its outputs are hashed, so two trees that should send the
same bytes can be checked to (`--digest`), and `--baseline REV` runs the same input
through another revision of the tree (`git archive`), alternately, for a ratio.

    .venv/bin/python benchmarks/bench_companion.py [--scenario FILE] [--duration S]
        [--repeat N] [--baseline REV]
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import pickle
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def record(scenario: str, duration_s: float, uav: int, out: Path) -> None:
    """The datagrams to follower `uav` in an in-process flight, pickled into `out`."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_inprocess as b

    got: list[bytes] = []
    port = b.PortPlan(15000).companion(uav)
    send = b.MemoryTransport.sendto

    def sendto(self: Any, data: bytes, addr: tuple[str, int]) -> None:
        if addr == (b.HOST, port):
            got.append(bytes(data))
        send(self, data, addr)

    b.MemoryTransport.sendto = sendto  # type: ignore[method-assign]
    with tempfile.TemporaryDirectory() as tmp:
        b.fly(Path(scenario), duration_s, Path(tmp))
    out.write_bytes(pickle.dumps({"scenario": scenario, "uav": uav, "datagrams": got}))


class _Transport:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def sendto(self, data: bytes, addr: Any) -> None:
        self.sent.append(data)

    def close(self) -> None:
        pass


def replay(path: Path, repeat: int) -> dict:
    """Feed the recording to `repeat` fresh companions of this tree; CPU per step."""
    import logging

    logging.disable(logging.WARNING)
    from companion.bringup import Phase
    from companion.config import CompanionConfig
    from companion.node import CompanionNode
    from fleettrack.ports import PortPlan
    from fleettrack.runtime import run_async
    from fleettrack.scenario import load_scenario

    rec = pickle.loads(path.read_bytes())
    sc = load_scenario(rec["scenario"])
    ports = PortPlan(15000)
    addr = ("127.0.0.1", ports.hub)
    times, digest, steps = [], "", 0

    async def run(node: CompanionNode) -> float:
        on_datagram = node.on_datagram
        c0 = time.process_time()
        for data in rec["datagrams"]:
            on_datagram(data, addr)
        return time.process_time() - c0

    for _ in range(repeat):
        node = CompanionNode(CompanionConfig(uav=rec["uav"], scenario_path=rec["scenario"],
                                             ports=ports), sc)
        tr = _Transport()
        node._transport = tr  # type: ignore[assignment]
        sendto = getattr(node, "sendto", None) or getattr(node, "_sendto", None)
        if hasattr(node, "links") and sendto is not None:  # to the hub at `addr`, through
            run_async(node.links.open(sendto))             # the companion's links
        else:  # a baseline from before the links were a collaborator
            node._hub = addr  # type: ignore[attr-defined]
        autopilot = ("127.0.0.1", ports.autopilot(rec["uav"]))
        if hasattr(node, "link"):  # the autopilot's link a collaborator: udpout to it
            node.link.peer = autopilot  # type: ignore[attr-defined]
        else:  # a baseline from before
            node._autopilot = autopilot  # type: ignore[attr-defined]
        node.bringup.phase = Phase.FLY  # setpoints from the first estimate on
        times.append(run_async(run(node)))
        digest = hashlib.sha256(b"".join(tr.sent)).hexdigest()[:16]
        steps = node.follower.counters.steps
    return {"per_step_us": [t / steps * 1e6 for t in times], "steps": steps, "digest": digest,
            "sent": len(tr.sent)}


def _child(tree: Path, path: Path, repeat: int) -> dict:
    out = subprocess.run([sys.executable, str(tree / "benchmarks" / "bench_companion.py"),
                          "--replay", str(path), "--repeat", str(repeat)], cwd=tree,
                         env=dict(os.environ, PYTHONPATH=str(tree)), check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="scenarios/nominal-16.toml")
    ap.add_argument("--duration", type=float, default=60.0, help="simulated s (default 60)")
    ap.add_argument("--uav", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=5, help="companions fed, per round")
    ap.add_argument("--rounds", type=int, default=3, help="alternations with --baseline")
    ap.add_argument("--baseline", default=None, help="git revision to compare")
    ap.add_argument("--replay", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--record", default=None, metavar="FILE",
                    help="only record the input into FILE (to profile a replay of it)")
    ap.add_argument("--input", default=None, metavar="FILE", help="a recording (--record) to use")
    args = ap.parse_args()
    if args.replay:  # a child: this tree on a recording
        print(json.dumps(replay(Path(args.replay), args.repeat)))
        return 0
    if args.record:
        record(args.scenario, args.duration, args.uav, Path(args.record))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(args.input) if args.input else Path(tmp) / "input.pickle"
        if not args.input:
            record(args.scenario, args.duration, args.uav, path)
        trees = {"new": ROOT}
        if args.baseline:
            old = Path(tmp) / "baseline"
            old.mkdir()
            archive = subprocess.run(["git", "archive", args.baseline], cwd=ROOT, check=True,
                                     capture_output=True).stdout
            with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
                tar.extractall(old, filter="data")
            # the baseline may predate this script: it runs this one on its tree
            (old / "benchmarks" / "bench_companion.py").write_bytes(Path(__file__).read_bytes())
            trees = {"old": old, "new": ROOT}
        results: dict[str, list[dict]] = {name: [] for name in trees}
        for _ in range(args.rounds if args.baseline else 1):
            for name, tree in trees.items():
                res = _child(tree, path, args.repeat)
                results[name].append(res)
                print(f"  {name}: {res['steps']} steps, {min(res['per_step_us']):.1f} us per "
                      f"step (best of {args.repeat}; median "
                      f"{statistics.median(res['per_step_us']):.1f}), {res['sent']} datagrams "
                      f"out, digest {res['digest']} (load average {os.getloadavg()[0]:.1f})",
                      flush=True)
    best = {name: min(min(r["per_step_us"]) for r in rs) for name, rs in results.items()}
    line = f"companion {args.uav} of {args.scenario}: best {best['new']:.1f} us per step"
    if "old" in best:
        same = {r["digest"] for rs in results.values() for r in rs}
        line += (f" (old {best['old']:.1f} us, new/old {best['new'] / best['old']:.3f}; "
                 f"outputs {'identical' if len(same) == 1 else 'DIFFERENT'})")
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
