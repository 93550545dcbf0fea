"""A `[targets]` scenario flown live (lockstep, real processes on loopback UDP): how fast,
at what CPU cost, how many bytes, and its GOSPA against the in-process fleet of the same
draws (run 0 of the scenario's seed) and, with --runs R, the fleet's Monte Carlo mean.

    .venv/bin/python benchmarks/bench_mtlive.py scenarios/spread10.toml --speed 20
    .venv/bin/python benchmarks/bench_mtlive.py scenarios/williams15.toml --runs 20

Prints one JSON object: wall_s of the simulator's stepping, x real time, the simulator's
and the companions' CPU seconds while flying, FLEET_TRACK bytes per follower per step,
barrier timeouts, the live RMS GOSPA (fleet, worst follower), the in-process run's and the
ratio, id switches and agreement.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fleettrack.evaluation import mtt  # noqa: E402
from fleettrack.evaluation.mtfleet import fleet_rule  # noqa: E402
from fleettrack.evaluation.mtrun import load_targets_run, score_targets_run  # noqa: E402
from fleettrack.launcher import Fleet, FleetSpec, free_base_port  # noqa: E402
from fleettrack.scenario import load_scenario  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", type=Path)
    ap.add_argument("--speed", type=float, default=20.0, help="simulated s per wall s asked")
    ap.add_argument("--duration", type=float, default=None, help="simulated seconds")
    ap.add_argument("--runs", type=int, default=0, help="also the fleet's Monte Carlo mean")
    ap.add_argument("--out", type=Path, default=None, help="run directory (default: a temp)")
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    out = args.out or Path(tempfile.mkdtemp(prefix="bench-mtlive-"))
    spec = FleetSpec(scenario=args.scenario, n=sc.n_uavs, out_dir=out, speed=args.speed,
                     duration_s=args.duration, base_port=free_base_port(sc.n_uavs), gcs=None,
                     mqtt_url=None)
    fleet = Fleet(spec)
    t0 = time.perf_counter()
    try:
        fleet.start()
        code = fleet.wait(timeout_s=600.0)
    finally:
        fleet.stop()
    if code != 0:
        print(f"the fleet failed ({code}); see {out}/sim.log", file=sys.stderr)
        return 1
    wall_all = time.perf_counter() - t0
    sim = json.loads((out / "sim-stats.json").read_text())
    comp = [json.loads((out / f"uav{i}-stats.json").read_text())
            for i in range(1, sc.n_uavs + 1)]
    run = load_targets_run(out / "run.tlog")
    flown = run.scenario
    live = score_targets_run(run)
    steps = live["steps"]
    inproc = mtt.evaluate(flown, 1, flown.seed, rule=fleet_rule())["fleet"]
    res = {
        "scenario": flown.name, "followers": flown.n_uavs, "targets": live["targets"],
        "steps": steps, "speed_asked": args.speed,
        "wall_s": sim["wall_s"], "x_real_time": steps * flown.dt_s / sim["wall_s"],
        "wall_s_with_start_and_stop": wall_all,
        "sim_cpu_s": sim.get("cpu_s"),
        "companions_cpu_flying_s": sum(c["cpu_flying_s"] for c in comp),
        "barrier_timeouts": sim.get("barrier_timeouts"),
        "track_bytes_per_follower_step": sum(run.bytes_sent.values()) / flown.n_uavs / steps,
        "live_rms_gospa": live["rms_gospa"], "live_worst": live["worst_rms_gospa"],
        "in_process_rms_gospa": inproc["rms_gospa"],
        "live_over_in_process": live["rms_gospa"] / inproc["rms_gospa"],
        "id_switches_per_follower": sum(f["id_switches"] for f in live["per_follower"])
        / flown.n_uavs,
        "id_agreement": live["id_agreement"],
        "out": str(out),
    }
    if args.runs:
        t1, c1 = time.perf_counter(), time.process_time()
        many = mtt.evaluate(flown, args.runs, flown.seed, rule=fleet_rule())["fleet"]
        res.update({"mc_runs": args.runs, "mc_rms_gospa": many["rms_gospa"],
                    "live_over_mc": live["rms_gospa"] / many["rms_gospa"],
                    "mc_wall_s": time.perf_counter() - t1,
                    "mc_cpu_s": time.process_time() - c1})
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
