"""The real fleet on mosquitto: telemetry latency and loss, and tracking with a broker restart.

    .venv/bin/python benchmarks/bench_fleet_mqtt.py                  # 120 s simulated at x10
    .venv/bin/python benchmarks/bench_fleet_mqtt.py --speed 5 --duration 60
    .venv/bin/python benchmarks/bench_fleet_mqtt.py --no-restart     # only the clean run

Two real ``fleettrack up`` runs (8 companions + simulator as processes) publish
through one mosquitto on loopback; a ground subscriber (QoS 1) receives every
follower's state (10 Hz of simulation time, QoS 1) and events. Latency is
receive wall time minus the payload's ``sent_unix_s``, stamped when the
companion handed the state to the bus (so it includes the bridge and the
client's queue). Loss is per follower: sequence numbers never received out of
those published (0..last seq seen, plus states the run should have published
after it). The second run stops mosquitto mid-run and starts it again on the
same port; its per-follower estimate RMSE is compared with the clean run's.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleettrack.telemetry.broker import MosquittoProcess, child_env  # noqa: E402
from fleettrack.telemetry.mqtt import Received, TelemetryClient  # noqa: E402
from fleettrack.telemetry.topics import Topics, parse_topic  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
T = Topics("default")


def _percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, max(0, round(q * (len(s) - 1))))]


class Ground:
    def __init__(self, url: str) -> None:
        # reconnects faster than the companions (5 s backoff cap), so after a broker restart it is
        # subscribed again before they flush what they queued while it was down
        self.client = TelemetryClient(url, "bench-ground", on_message=self.on, queue_size=16,
                                      backoff_initial_s=0.02, backoff_max_s=0.1)
        self.client.subscribe(f"{T.base}/uav/+/state", qos=1)
        self.client.subscribe(f"{T.base}/uav/+/event", qos=1)
        self.client.subscribe(T.sim_truth, qos=0)
        self.latency_s: dict[str, list[float]] = {"state": [], "event": []}
        self.seqs: dict[int, set[int]] = {}
        self.duplicates = 0
        self.events = 0
        self.truth_t_s = -1.0

    def on(self, m: Received) -> None:
        now = time.time()
        ref = parse_topic(T, m.topic)
        if ref is None:
            return
        obj = json.loads(m.payload)
        if ref.message == "truth":
            self.truth_t_s = obj["t_s"]
            return
        if ref.message == "event":
            self.events += 1
        elif ref.message == "state":
            seen = self.seqs.setdefault(obj["uav"], set())
            if obj["seq"] in seen:
                self.duplicates += 1
                return
            seen.add(obj["seq"])
        else:
            return
        self.latency_s[ref.message].append(now - obj["sent_unix_s"])


async def fly(url: str, out: Path, args: argparse.Namespace,
              broker: MosquittoProcess | None) -> dict[str, Any]:
    ground = Ground(url)
    outage: dict[str, float] = {}
    async with asyncio.TaskGroup() as tg:
        task = tg.create_task(ground.client.run(), name="ground")
        async with asyncio.timeout(10):
            await ground.client.wait_connected()
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "fleettrack", "up", "--scenario", str(args.scenario),
            "--speed", str(args.speed), "--duration", str(args.duration), "--out", str(out),
            "--mqtt", url, "--gcs", "none", "--quiet", cwd=str(ROOT), env=child_env(),
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        if broker is not None:
            while ground.truth_t_s < args.duration / 2 and proc.returncode is None:
                await asyncio.sleep(0.02)
            outage["down_at_s"] = ground.truth_t_s
            t0 = time.monotonic()
            await asyncio.to_thread(broker.stop)
            await asyncio.sleep(args.outage)
            await asyncio.to_thread(broker.start)
            outage["down_wall_s"] = time.monotonic() - t0
        await proc.wait()
        await asyncio.sleep(1.0)  # the last messages in flight
        task.cancel()
    score = json.loads((out / "score.json").read_text())
    steps = int(score["steps"])
    published = {u: max(steps, max(s) + 1 if s else 0) for u, s in ground.seqs.items()}
    lost = {u: published[u] - len(ground.seqs.get(u, ())) for u in published}
    return {"ground": ground, "score": score, "lost": lost, "published": published,
            "outage": outage, "sim": json.loads((out / "sim-stats.json").read_text())}


def _rmse(score: dict[str, Any]) -> list[float]:
    return [u["rmse_estimate_m"] for u in score["uavs"]]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper.toml"))
    p.add_argument("--duration", type=float, default=120.0, help="simulated seconds (120)")
    p.add_argument("--speed", type=float, default=10.0, help="simulation speed (10)")
    p.add_argument("--outage", type=float, default=2.0, help="wall seconds the broker is down")
    p.add_argument("--no-restart", action="store_true", help="skip the broker-restart run")
    args = p.parse_args()
    from rich.console import Console
    from rich.table import Table

    console = Console(width=130)
    runs: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-fleet-mqtt-") as tmp, MosquittoProcess() as m:
        for name in ("clean", *(() if args.no_restart else ("restart",))):
            console.print(f"[dim]{name}: fleettrack up, {args.duration:g} s at x{args.speed:g}, "
                          f"{m.url}[/dim]")
            runs[name] = asyncio.run(fly(m.url, Path(tmp) / name, args,
                                         m if name == "restart" else None))

    table = Table(title=f"fleet telemetry through mosquitto: 8 followers, state at 10 Hz "
                        f"(sim time), {args.duration:g} s at x{args.speed:g}")
    for col in ("run", "states rx", "lost", "dup", "events", "state p50 ms", "state p99 ms",
                "event p99 ms", "sim speed", "mean RMSE m"):
        table.add_column(col, justify="right")
    for name, r in runs.items():
        g: Ground = r["ground"]
        lat = [x * 1e3 for x in g.latency_s["state"]]
        ev = [x * 1e3 for x in g.latency_s["event"]]
        rm = _rmse(r["score"])
        table.add_row(name, str(sum(len(s) for s in g.seqs.values())), str(sum(r["lost"].values())),
                      str(g.duplicates), str(g.events), f"{_percentile(lat, 0.5):.1f}",
                      f"{_percentile(lat, 0.99):.1f}", f"{_percentile(ev, 0.99):.1f}",
                      f"{r['sim'].get('speed_achieved') or 0:.1f}", f"{sum(rm) / len(rm):.4f}")
    console.print(table)
    if "restart" in runs:
        a, b = _rmse(runs["clean"]["score"]), _rmse(runs["restart"]["score"])
        rt = Table(title="per-follower estimate RMSE: clean run vs broker restart mid-run "
                         f"(down at t={runs['restart']['outage'].get('down_at_s', 0):.1f} s for "
                         f"{runs['restart']['outage'].get('down_wall_s', 0):.1f} s wall)")
        for col in ("UAV", "clean m", "restart m", "change %"):
            rt.add_column(col, justify="right")
        for i, (x, y) in enumerate(zip(a, b, strict=True), start=1):
            rt.add_row(str(i), f"{x:.4f}", f"{y:.4f}", f"{100 * (y / x - 1):+.2f}")
        console.print(rt)
        worst = max(abs(y / x - 1) for x, y in zip(a, b, strict=True))
        console.print(f"largest RMSE change with the broker restart: {100 * worst:.2f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
