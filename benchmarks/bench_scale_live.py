"""The live scale goals: `fleettrack up` flies N = 16 at 10x and N = 32 at 2x (17 and 33
processes), and every follower's RMSE is within 20 % of its Monte Carlo figure.

    .venv/bin/python benchmarks/bench_scale_live.py                  # both cases, 200 runs
    .venv/bin/python benchmarks/bench_scale_live.py --case 16:10 --mqtt none --repeat 3

Each case runs `fleettrack up` as a user would (embedded broker unless --mqtt none,
real-time scheduling where permitted), then prints the speed the simulator reached
(sim-stats.json), its lag resets, the wall time from start to score, and per follower
the live RMSE (score.json) over the Monte Carlo mean of `--runs` runs, and over the
Monte Carlo's run 0 of the same seed (the same truth and noise: the oracle). The
machine's load average is printed beside each run: it is shared.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fleettrack.evaluation.montecarlo import evaluate  # noqa: E402
from fleettrack.scenario import load_scenario  # noqa: E402

GOALS = {16: 10.0, 32: 2.0}
TOLERANCE = 0.20


def parse_case(text: str) -> tuple[int, float]:
    n, _, speed = text.partition(":")
    return int(n), float(speed)


def fly(scenario: Path, speed: float, duration: float | None, mqtt: str | None,
        out: Path) -> dict:
    cmd = [sys.executable, "-m", "fleettrack", "up", "--scenario", str(scenario), "--speed",
           str(speed), "--out", str(out), "--gcs", "none", "--quiet"]
    if duration is not None:
        cmd += ["--duration", str(duration)]
    if mqtt is not None:
        cmd += ["--mqtt", mqtt]
    started = time.monotonic()
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, timeout=1800)
    sim = json.loads((out / "sim-stats.json").read_text())
    score = json.loads((out / "score.json").read_text())
    return {"wall_s": time.monotonic() - started, "sim": sim, "score": score}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", type=parse_case, nargs="+", default=[(16, 10.0), (32, 2.0)],
                    metavar="N:SPEED", help="fleet size and speed (default 16:10 32:2)")
    ap.add_argument("--runs", type=int, default=200, help="Monte Carlo runs (default 200)")
    ap.add_argument("--duration", type=float, default=None,
                    help="simulated seconds (default: the scenario's, 120)")
    ap.add_argument("--mqtt", default=None, help="'none', or a broker URL (default: embedded)")
    ap.add_argument("--repeat", type=int, default=1, help="flights per case")
    args = ap.parse_args()
    for n, speed in args.case:
        path = ROOT / "scenarios" / f"nominal-{n}.toml"
        sc = load_scenario(path)
        if args.duration is not None:
            sc = dataclasses.replace(sc, duration_s=args.duration,
                                     score_from_s=min(sc.score_from_s, args.duration / 2))
        t0 = time.perf_counter()
        mc = {u["id"]: u["rmse_estimate_m"] for u in evaluate(sc, args.runs, sc.seed)["uavs"]}
        run0 = {u["id"]: u["rmse_estimate_m"] for u in evaluate(sc, 1, sc.seed)["uavs"]}
        mc_s = time.perf_counter() - t0
        print(f"N = {n} ({n + 1} processes) at {speed:g}x asked; Monte Carlo {args.runs} runs "
              f"in {mc_s:.1f} s")
        for r in range(args.repeat):
            load = os.getloadavg()[0]
            with tempfile.TemporaryDirectory() as tmp:
                res = fly(path, speed, args.duration, args.mqtt, Path(tmp) / "run")
            sim, score = res["sim"], res["score"]
            live = {u["id"]: u["rmse_estimate_m"] for u in score["uavs"]}
            to_mc = {i: live[i] / mc[i] for i in mc}
            to_run0 = {i: live[i] / run0[i] for i in run0}
            worst = max(to_mc.items(), key=lambda kv: abs(kv[1] - 1.0))
            # the asked speed is the clock's ceiling: 1.999x of 2x asked is the goal held
            ok_speed = sim["speed_achieved"] >= 0.995 * GOALS.get(n, speed)
            ok_rmse = len(live) == n and all(abs(v - 1) <= TOLERANCE for v in to_mc.values())
            print(f"  flight {r + 1}: reached {sim['speed_achieved']:.2f}x "
                  f"({'met' if ok_speed else 'NOT met'}: goal {GOALS.get(n, speed):g}x), "
                  f"{sim['pace_resets']} lag resets, {sim['barrier_timeouts']} barrier "
                  f"timeouts, {res['wall_s']:.1f} s wall in all, load average {load:.1f} -> "
                  f"{os.getloadavg()[0]:.1f}")
            print(f"    live / Monte Carlo: {min(to_mc.values()):.3f} .. "
                  f"{max(to_mc.values()):.3f}, worst UAV-{worst[0]} {100 * (worst[1] - 1):+.1f} % "
                  f"({'met' if ok_rmse else 'NOT met'}: within {100 * TOLERANCE:.0f} %); "
                  f"live / its Monte Carlo run 0: {min(to_run0.values()):.4f} .. "
                  f"{max(to_run0.values()):.4f}; joined by {max(score['joined'].values()):g} s, "
                  f"missing {score['missing']}")
    return 0


if __name__ == "__main__":
    from fleettrack.runtime import small_pages

    with small_pages():  # a study's tuning, as `fleettrack montecarlo` runs it
        sys.exit(main())
