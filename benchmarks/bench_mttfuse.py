"""The fleet's fusion of tracks in the multi-target Monte Carlo: accuracy and faults.

    .venv/bin/python benchmarks/bench_mttfuse.py                       # both scenarios
    .venv/bin/python benchmarks/bench_mttfuse.py --runs 20 --faults-runs 10 --rule icf --rounds 6

Accuracy: `evaluation.mtt.evaluate` on scenarios/williams15.toml (K = 4, converging) and
scenarios/spread10.toml (K = 10 spread), p_D 0.9, lambda 10, N = 8 on the ring, with the
fleet rule `evaluation.mtfleet.fleet_rule` (--rule, default the scenario's: "relay" relays
scans, "icf" / "ci" fuse tracks; --rounds rounds, default the scenario's): every
follower's RMS GOSPA (c 10, p 2, alpha 2) for local, centralized and fleet, on the same
runs, and the goals' ratios (worst follower / centralized; fleet / the same follower's
local). Faults: `evaluation.mtfleet.fault_study` from t = 20 s on, LOC of follower 3, CN
of the link 1-2, follower 5's sensor reporting only clutter: the share of runs in which
every watcher flagged the fault within 1 s, and the fleet's RMS GOSPA over fault-free.
Speed (--only speed): the fleet alone on spread10 (its world drawn beforehand, 20 runs
at a time, outside the clock), --runs runs x 8 followers: wall and CPU seconds, and the
tracker steps the fleet's shared `StepCache` computed per run against the 8 x 81 its
followers asked for; --no-share: each follower computes its own (a follower's cost).
Each line prints the wall and the process's CPU seconds it took.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fleettrack.core.multitarget.scanrelay import ScanRelayFleet  # noqa: E402
from fleettrack.core.multitarget.tracker import Tracker  # noqa: E402
from fleettrack.evaluation.mtfleet import TrackFaults, fault_studies, fleet_rule  # noqa: E402
from fleettrack.evaluation.mtt import CHUNK_RUNS, FOLLOWER_ID_SPAN, evaluate  # noqa: E402
from fleettrack.evaluation.mtworld import generate, truth  # noqa: E402
from fleettrack.scenario import load_scenario  # noqa: E402

FAULTS = {
    "LOC": TrackFaults(20.0, loc=(3,)),
    "CN": TrackFaults(20.0, cn=((1, 2),)),
    "clutter-only": TrackFaults(20.0, clutter_only=(5,)),
}


def accuracy(path: Path, runs: int, rule: str | None, rounds: int | None,
             seed: int) -> dict[str, object]:
    scenario = load_scenario(str(path))
    cpu = time.process_time()
    s = evaluate(scenario, runs, seed, rule=fleet_rule(rule, rounds))
    local = s["local"]["rms_gospa_per_follower"]
    fleet = s["fleet"]["rms_gospa_per_follower"]
    centre = s["central"]["rms_gospa"]
    return {
        "scenario": scenario.name, "runs": runs, "seed": seed,
        "rule": rule or scenario.fusion.rule, "rounds": rounds or scenario.fusion.iterations,
        "central": centre, "local": local, "fleet": fleet,
        "worst_fleet_over_central": max(fleet) / centre,
        "worst_fleet_over_own_local": max(f / lo for f, lo in zip(fleet, local, strict=True)),
        "fleet_id_switches_per_run": s["fleet"]["id_switches_per_run"],
        "central_id_switches_per_run": s["central"]["id_switches_per_run"],
        "seconds": s["seconds"], "cpu_seconds": time.process_time() - cpu,
    }


def speed(path: Path, runs: int, rule: str | None, rounds: int | None,
          seed: int, share: bool = True) -> dict[str, object]:
    scenario = load_scenario(str(path))
    paths = truth(scenario)
    wall = cpu = 0.0
    computed = asked = 0
    for first in range(0, runs, CHUNK_RUNS):
        n = min(CHUNK_RUNS, runs - first)
        world = generate(scenario, n, seed, first_run=first, paths=paths)
        scans = [[world.scans(r, k) for k in range(scenario.steps)] for r in range(n)]
        started, cpu0 = time.perf_counter(), time.process_time()
        for r in range(n):
            trackers = [Tracker(scenario.targets.tracker_config(  # type: ignore[union-attr]
                first_id=(i + 1) * FOLLOWER_ID_SPAN)) for i in range(scenario.n_uavs)]
            fleet = fleet_rule(rule, rounds, share=share)(scenario, trackers)
            for k in range(scenario.steps):
                fleet.step(float(paths.t_s[k]), scans[r][k])
            if isinstance(fleet, ScanRelayFleet):
                computed += sum({id(n.cache): n.cache.steps_computed
                                 for n in fleet.nodes.values()}.values())
                asked += scenario.n_uavs * scenario.steps
        wall += time.perf_counter() - started
        cpu += time.process_time() - cpu0
    return {"scenario": scenario.name, "runs": runs, "followers": scenario.n_uavs,
            "rule": rule or scenario.fusion.rule, "shared_cache": share,
            "seconds": wall, "cpu_seconds": cpu,
            "cpu_ms_per_follower_step": 1e3 * cpu / (runs * scenario.n_uavs * scenario.steps),
            "tracker_steps_computed_per_run": computed / runs if asked else None,
            "tracker_steps_asked_per_run": asked / runs if asked else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50, help="accuracy runs per scenario")
    ap.add_argument("--faults-runs", type=int, default=20, help="runs per fault")
    ap.add_argument("--rule", choices=("relay", "icf", "ci"), default=None,
                    help="the fleet's rule (default: the scenario's fusion.rule)")
    ap.add_argument("--rounds", type=int, default=None,
                    help="rounds per step (default: the scenario's fusion.iterations)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-share", action="store_true",
                    help="speed: every follower computes its own tracker steps")
    ap.add_argument("--only", choices=("accuracy", "faults", "speed"), default=None)
    args = ap.parse_args()
    scenarios = [ROOT / "scenarios" / "williams15.toml", ROOT / "scenarios" / "spread10.toml"]
    if args.only == "speed":
        print(json.dumps({"speed": speed(scenarios[1], args.runs, args.rule, args.rounds,
                                         args.seed, not args.no_share)}), flush=True)
        return
    if args.only != "faults":
        for path in scenarios:
            print(json.dumps({"accuracy": accuracy(path, args.runs, args.rule, args.rounds,
                                                   args.seed)}), flush=True)
    if args.only != "accuracy":
        for path in scenarios:
            scenario = load_scenario(str(path))
            started, cpu = time.perf_counter(), time.process_time()
            studies = fault_studies(scenario, args.faults_runs, args.seed, FAULTS,
                                    rule=args.rule, rounds=args.rounds)
            for name, out in studies.items():
                out.pop("rms_gospa_per_follower")
                out.update(scenario=scenario.name, fault=name)
                print(json.dumps({"fault": out}), flush=True)
            print(json.dumps({"faults_seconds": {
                "scenario": scenario.name, "seconds": time.perf_counter() - started,
                "cpu_seconds": time.process_time() - cpu}}), flush=True)

if __name__ == "__main__":
    main()
