"""A fleet with no shared clock: free-running companions, with and without clock faults.

Flies scenarios/paper.toml twice with the same seed: eight `python -m companion --clock
free` processes against `python -m sim --plain` (real processes, real UDP on loopback),
once with every autopilot's boot clock right and once with `--clock-faults` (offsets of
+-200 ms and drifts of +-100 ppm, listed below). Each companion steps on GPS time from
its own autopilot (SYSTEM_TIME + TIMESYNC). Prints, for each flight: the fleet's mean
estimate RMSE and every follower's over the first DURATION_S, the ratio of the two
flights (the goal: within 5 %), the neighbour messages fused at a wrong step (the core's
`messages_wrong_step`: must be 0), those too late or early, and each companion's
time-base error: its run time minus the simulator's at the same monotonic instant
(both processes read CLOCK_MONOTONIC), its fitted boot-clock drift against the
injected one.

    .venv/bin/python benchmarks/bench_clocks.py [--duration 60] [--seed N]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fleettrack.evaluation.runlog import load_run, score_run  # noqa: E402
from fleettrack.launcher import Fleet, FleetSpec, free_base_port  # noqa: E402
from fleettrack.mavlink import codec as mc  # noqa: E402
from fleettrack.scenario import load_scenario  # noqa: E402
from fleettrack.tlog import TlogWriter, read_tlog  # noqa: E402

PAPER = ROOT / "scenarios" / "paper.toml"
FAULTS = "200/100,-200/-100,150/-100,-150/100,100/50,-100/-50,200/-100,-200/100"
"""Each autopilot's boot clock: offset ms / drift ppm, UAV 1 first."""
MARGIN_S = 5.0


def first(tlog: Path, until_s: float, path: Path) -> Path:
    """The run's tlog up to its step at `until_s` (the flight before the shutdown)."""
    with TlogWriter(path) as out:
        for r in read_tlog(tlog, dialect=mc.dialect).records:
            msg = r.msg
            if not r.ok or msg is None:
                continue
            if msg.get_type() == "FLEET_TRUTH" and mc.truth_from_msg(msg).t_s > until_s + 1e-6:
                break
            out.write(r.t_us, r.raw, framed=True)
    return path


def flight(out: Path, duration_s: float, seed: int, faults: str | None) -> dict:
    sim_args = ("--plain",) + (("--clock-faults", faults) if faults else ())
    spec = FleetSpec(scenario=PAPER, n=8, out_dir=out, speed=1.0, seed=seed,
                     duration_s=duration_s + MARGIN_S, base_port=free_base_port(8), gcs=None,
                     mqtt_url=None, lockstep=False, extra_sim_args=sim_args,
                     extra_companion_args=("--clock", "free", "--land-timeout", "1"))
    fleet = Fleet(spec)
    try:
        fleet.start()
        fleet.wait(timeout_s=duration_s + 120)
    finally:
        fleet.stop(grace_s=10.0)
    score = score_run(load_run(first(out / "run.tlog", duration_s, out / "scored.tlog")))
    sim = json.loads((out / "sim-stats.json").read_text())
    stats = {i: json.loads((out / f"uav{i}-stats.json").read_text()) for i in range(1, 9)}
    return {"score": score, "sim": sim, "stats": stats}


def timebase_rows(f: dict) -> list[str]:
    sim = f["sim"]
    t0 = sim["start_monotonic_s"]
    faults = sim["clock_faults"] or [{"offset_ms": 0.0, "drift_ppm": 0.0}] * 8
    rows = []
    for i, s in f["stats"].items():
        tb = s["timebase"]
        c, core = s["counters"], s["core"]
        err = (tb["run_s"] - (tb["monotonic_s"] - t0)) * 1e3 if "run_s" in tb else float("nan")
        drift_err = tb.get("boot_drift_ppm", float("nan")) - faults[i - 1]["drift_ppm"]
        rows.append(
            f"  uav{i}: rmse {f['score']['uavs'][i - 1]['rmse_estimate_m']:.3f} m | run time "
            f"err {err:+.2f} ms | boot drift {tb.get('boot_drift_ppm', float('nan')):+7.1f} ppm "
            f"(err {drift_err:+.1f}) | rtt {tb['median_rtt_ms'] or float('nan'):.2f} ms, "
            f"timesync used/rejected {tb['timesync_used']}/{tb['timesync_rejected']} | "
            f"wrong_step {core['messages_wrong_step']} late {c.get('late_neighbour', 0)} "
            f"early {c.get('held_early', 0)} rounds_timed_out "
            f"{c.get('rounds_timed_out', 0)}")
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0, help="scored seconds (default 60)")
    p.add_argument("--seed", type=int, default=None, help="scenario seed (default its own)")
    a = p.parse_args()
    score_from = load_scenario(PAPER).score_from_s
    if a.duration <= score_from + 5.0:
        p.error(f"--duration must exceed {score_from + 5.0:g} s: the scenario is scored "
                f"from {score_from:g} s")
    with tempfile.TemporaryDirectory(prefix="bench-clocks-") as tmp:
        runs = {}
        for name, faults in (("right clocks", None), ("clock faults", FAULTS)):
            out = Path(tmp) / name.replace(" ", "-")
            out.mkdir()
            runs[name] = f = flight(out, a.duration, a.seed, faults)
            print(f"{name} ({faults or 'none'}): fleet rmse "
                  f"{f['score']['mean']['rmse_estimate_m']:.3f} m")
            for row in timebase_rows(f):
                print(row)
        ok, bad = (runs[k]["score"] for k in ("right clocks", "clock faults"))
        ratio = bad["mean"]["rmse_estimate_m"] / ok["mean"]["rmse_estimate_m"]
        per = [b["rmse_estimate_m"] / o["rmse_estimate_m"]
               for o, b in zip(ok["uavs"], bad["uavs"], strict=True)]
        print(f"fleet rmse ratio (faults / none): {ratio:.3f} (goal <= 1.05)")
        print("per follower:", " ".join(f"{r:.3f}" for r in per))
        wrong = sum(s["core"]["messages_wrong_step"] for f in runs.values()
                    for s in f["stats"].values())
        print(f"messages fused at a wrong step, both flights: {wrong} (goal 0)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
