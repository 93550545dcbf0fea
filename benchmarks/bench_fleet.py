"""Live fleet benchmark: accuracy, speed and latency of the nine-process fleet.

For each speed factor it flies scenarios/paper.toml with `fleettrack up`'s
launcher (lockstep, no MQTT, no ground station) and prints: the achieved speed,
total CPU seconds of all nine processes per simulated second, every follower's
estimate RMSE against the Monte Carlo mean for the same scenario (the goal:
within 20 %), UAV-5 against the centralized bound, the formation error, and the
companions' observation-in to estimate-out latency (p50 / p99).

    .venv/bin/python benchmarks/bench_fleet.py [--speeds 1,5,10,20,50] [--duration 120]
        [--realtime auto|off|PRIO]
"""

from __future__ import annotations

import argparse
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

from fleettrack.evaluation.montecarlo import evaluate  # noqa: E402
from fleettrack.evaluation.runlog import load_run, score_run  # noqa: E402
from fleettrack.launcher import Fleet, FleetSpec, free_base_port  # noqa: E402
from fleettrack.scenario import load_scenario  # noqa: E402
from tools.up import realtime_priority  # noqa: E402


def children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def fly(scenario: Path, speed: float, duration: float, out: Path, realtime: int = 0) -> dict:
    sc = load_scenario(scenario)
    spec = FleetSpec(scenario=scenario, n=sc.n_uavs, out_dir=out, speed=speed,
                     duration_s=duration, base_port=free_base_port(sc.n_uavs), gcs=None,
                     realtime=realtime)
    cpu0 = children_cpu_s()
    t0 = time.monotonic()
    fleet = Fleet(spec)
    try:
        fleet.start()
        fleet.wait(timeout_s=duration / speed * 5 + 120)
    finally:
        fleet.stop()
    wall = time.monotonic() - t0
    cpu = children_cpu_s() - cpu0
    score = score_run(load_run(out / "run.tlog"))
    sim = json.loads((out / "sim-stats.json").read_text())
    lat: dict[str, tuple[list, list]] = {"latency_ms": ([], []), "local_latency_ms": ([], [])}
    for i in range(1, sc.n_uavs + 1):
        stats = json.loads((out / f"uav{i}-stats.json").read_text())
        for key, (p50, p99) in lat.items():
            st = stats[key]
            if st["samples"]:
                p50.append(st["p50"])
                p99.append(st["p99"])
    flying = sim.get("cpu_flying_s", 0.0)
    flying_uav = 0.0
    for i in range(1, sc.n_uavs + 1):
        flying_uav += json.loads((out / f"uav{i}-stats.json").read_text()).get("cpu_flying_s", 0.0)
    res = {"speed": speed, "wall_s": wall, "cpu_s": cpu, "score": score, "sim": sim,
           "cpu_flying_sim_s": flying, "cpu_flying_companions_s": flying_uav}
    for key, (p50, p99) in lat.items():
        res[key.replace("_ms", "") + "_p50_ms"] = float(np.median(p50)) if p50 else None
        res[key.replace("_ms", "") + "_p99_ms"] = float(np.max(p99)) if p99 else None
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--speeds", default="1,5,10,20,50")
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--mc-runs", type=int, default=200)
    ap.add_argument("--realtime", default="auto", metavar="PRIO|auto|off",
                    help="as `fleettrack up --realtime` (default auto)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    realtime = realtime_priority(args.realtime)
    print(f"scheduling: {f'SCHED_FIFO {realtime}' if realtime else 'normal'}; "
          f"{os.cpu_count()} cores")
    scenario = Path(args.scenario)
    sc = load_scenario(scenario)
    from dataclasses import replace

    mc = evaluate(replace(sc, duration_s=args.duration), args.mc_runs, sc.seed)
    mc_rmse = {u["id"]: u["rmse_estimate_m"] for u in mc["uavs"]}
    print(f"Monte Carlo ({args.mc_runs} runs): mean RMSE {mc['mean']['rmse_estimate_m']:.3f} m, "
          f"centralized {mc['centralized']['rmse_m']:.3f} m")
    rows = []
    for speed in [float(s) for s in args.speeds.split(",")]:
        with tempfile.TemporaryDirectory() as tmp:
            r = fly(scenario, speed, args.duration, Path(tmp), realtime)
        sim_s = r["sim"]["steps_run"] * sc.dt_s
        s = r["score"]
        central = s["centralized"]["rmse_m"]
        worst = max(abs(u["rmse_estimate_m"] / mc_rmse[u["id"]] - 1.0) for u in s["uavs"])
        uav5 = next(u for u in s["uavs"] if u["id"] == 5)["rmse_estimate_m"]
        form = max(u["formation_median_m"] or 0.0 for u in s["uavs"])
        ok = worst <= 0.20 and uav5 <= 1.3 * central and form <= 2.0
        rows.append({
            "speed": speed, "achieved": r["sim"]["speed_achieved"], "wall_s": r["wall_s"],
            "cpu_per_sim_s": r["cpu_s"] / sim_s,
            "flying_cpu_per_sim_s": (r["cpu_flying_sim_s"] + r["cpu_flying_companions_s"]) / sim_s,
            "flying_cpu_sim_share": r["cpu_flying_sim_s"] / max(
                1e-9, r["cpu_flying_sim_s"] + r["cpu_flying_companions_s"]),
            "mean_rmse_m": s["mean"]["rmse_estimate_m"],
            "worst_vs_mc": worst, "uav5_vs_central": uav5 / central,
            "formation_median_max_m": form, "latency_p50_ms": r["latency_p50_ms"],
            "latency_p99_ms": r["latency_p99_ms"],
            "local_latency_p50_ms": r["local_latency_p50_ms"],
            "local_latency_p99_ms": r["local_latency_p99_ms"], "meets_accuracy_goal": ok,
            "scheduling": r["sim"].get("scheduling", "normal"),
        })
        x = rows[-1]
        print(f"x{speed:<5g} achieved x{x['achieved']:.1f}  wall {x['wall_s']:.1f} s  "
              f"CPU {x['cpu_per_sim_s']:.2f} s/sim-s (flying {x['flying_cpu_per_sim_s']:.2f}, "
              f"sim {100 * x['flying_cpu_sim_share']:.0f} %)  RMSE {x['mean_rmse_m']:.3f} m  "
              f"worst vs MC {100 * x['worst_vs_mc']:.1f} %  UAV-5 x{x['uav5_vs_central']:.2f} "
              f"central  slot {x['formation_median_max_m']:.2f} m  obs->fused estimate p50 "
              f"{x['latency_p50_ms']:.2f} / p99 {x['latency_p99_ms']:.2f} ms  obs->own estimate "
              f"p50 {x['local_latency_p50_ms']:.2f} / p99 {x['local_latency_p99_ms']:.2f} ms  "
              f"{'OK' if ok else 'MISSES GOAL'}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"monte_carlo": mc, "runs": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
