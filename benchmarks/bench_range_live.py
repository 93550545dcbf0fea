"""A live range flight against Monte Carlo: speed reached, per-follower RMSE, links changed.

    .venv/bin/python benchmarks/bench_range_live.py                      # range-16, 55 m
    .venv/bin/python benchmarks/bench_range_live.py --range 49 --duration 60

Flies `scenarios/range-16.toml` (or `--scenario`) with `fleettrack up`'s launcher
(lockstep, `--speed` 10, no broker, no ground output) in a temporary directory, then
prints: the speed reached, barrier timeouts, the hub's link counters and out-of-range
drops, the CPU of the fleet's processes (user + sys, start-up included); per follower
its live RMSE against Monte Carlo run 0 of the same seed and the `--runs` run mean;
and how far the live estimates are from the Monte Carlo engine run on the formation
(run 0) and run on the autopilots' recorded positions. Wall figures on a shared
machine are noisy: say the load beside them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    from fleettrack.evaluation.batch import run_batch
    from fleettrack.evaluation.montecarlo import evaluate
    from fleettrack.evaluation.runlog import load_run, score_run
    from fleettrack.launcher import Fleet, FleetSpec, free_base_port
    from fleettrack.scenario import load_scenario
    from fleettrack.scenario.world import generate

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "range-16.toml")
    ap.add_argument("--range", type=float, default=None, help="range_m (default: the file's)")
    ap.add_argument("--duration", type=float, default=None, help="seconds (default: the file's)")
    ap.add_argument("--speed", type=float, default=10.0)
    ap.add_argument("--runs", type=int, default=200)
    args = ap.parse_args()

    sc = load_scenario(args.scenario)
    if args.range is not None:
        sc = dataclasses.replace(sc, topology=dataclasses.replace(sc.topology,
                                                                  range_m=args.range))
    if args.duration is not None:
        sc = dataclasses.replace(sc, duration_s=args.duration)
    text = args.scenario.read_text()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / args.scenario.name
        lines = []
        for line in text.splitlines():  # the file with this run's range and duration
            key = line.split("=")[0].strip()
            if key == "range_m":
                line = f"range_m = {sc.topology.range_m}"
            elif key == "duration_s":
                line = f"duration_s = {sc.duration_s}"
            lines.append(line)
        path.write_text("\n".join(lines) + "\n")
        out = Path(tmp) / "run"
        spec = FleetSpec(scenario=path, n=sc.n_uavs, out_dir=out, speed=args.speed,
                         base_port=free_base_port(sc.n_uavs), gcs=None, mqtt_url=None)
        fleet = Fleet(spec)
        t0 = time.monotonic()
        try:
            fleet.start()
            code = fleet.wait(timeout_s=sc.duration_s / args.speed * 30 + 180)
        finally:
            fleet.stop()
        wall = time.monotonic() - t0
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        if code != 0:
            print((out / "sim.log").read_text()[-3000:])
            return 1
        sim = json.loads((out / "sim-stats.json").read_text())
        run = load_run(out / "run.tlog")
        score = score_run(run)
    print(f"{sc.name}: {sc.topology.describe()}, {sc.duration_s:g} s, --speed {args.speed:g}, "
          f"load {os.getloadavg()[0]:.1f}")
    print(f"speed reached {sim['speed_achieved']:.2f}x (wall {wall:.0f} s with start-up), "
          f"barrier timeouts {sim['barrier_timeouts']}, fleet CPU "
          f"{ru.ru_utime + ru.ru_stime:.1f} s, simulator CPU flying {sim['cpu_flying_s']:.1f} s")
    print(f"links {sim['links']}, drops {sim['drops']}, forwarded {sim['forwarded']}")
    K = run.est_x.shape[0]
    one = evaluate(sc, 1, sc.seed)
    many = evaluate(sc, args.runs, sc.seed)
    live = {u["id"]: u["rmse_estimate_m"] for u in score["uavs"]}
    print(f"{'uav':>4} {'live':>8} {'run 0':>8} {'mean':>8} {'vs run 0':>9} {'vs mean':>9}")
    for a, b in zip(one["uavs"], many["uavs"], strict=True):
        x = live[a["id"]]
        print(f"{a['id']:>4} {x:8.4f} {a['rmse_estimate_m']:8.4f} {b['rmse_estimate_m']:8.4f} "
              f"{x / a['rmse_estimate_m'] - 1:+9.2%} {x / b['rmse_estimate_m'] - 1:+9.2%}")
    for name, world in (("the formation (run 0)", generate(sc, 1, sc.seed)),
                        ("the recorded positions", generate(
                            sc, 1, sc.seed, positions=run.uav_pos[:K].astype(np.float64)))):
        x = run_batch(world, record=True).x
        assert x is not None
        d = np.abs(run.est_x[..., :2] - x[:K, 0, :, :2]).max(axis=(1, 2))
        print(f"live vs Monte Carlo on {name}: max {d.max():.4f} m, "
              f"{int((d > 0.01).sum())} of {K} steps more than 1 cm off")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
