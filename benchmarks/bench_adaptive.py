"""The adaptive motion model against hand-tuned constant velocity, on real and manoeuvring targets.

    .venv/bin/python benchmarks/bench_adaptive.py                 # 50 runs per setting
    .venv/bin/python benchmarks/bench_adaptive.py --runs 20 --json A.json

For each target (the ArduSub capture flown by scenarios/real-flight.toml, the public copter
capture tests/data/dronekit_copter_flight.tlog and any --capture by the same file over
their whole length, and the manoeuvre, turns and gaps paths by their own files), the
scenario is flown by `evaluate()` (what `fleettrack montecarlo` runs) with only its
`target.model` (and `q_a`) changed, same seed, same runs:
(a) CV at each `q_a` of the scan (0.001 .. 10, half decades): the fleet's mean follower
    RMSE; the best of them is the hand-tuned yardstick (and CV at 1e-4 .. 1e-6, below
    the scan, where the adaptive model's lowest levels are);
(b) the adaptive model: its mean RMSE and the ratio to (a)'s best (goal <= 1.05), every
    follower's NEES (goal 0.7 .. 1.5), lost-track runs (goal 0), the centralized RMSE;
(c) the Monte Carlo time of the adaptive model against CV at the scenario's own `q_a`
    (best of --repeat, same run; goal <= 3x), and the paper's 200-run Monte Carlo
    (scenarios/paper.toml, which names its model) for comparison with bench_montecarlo.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleettrack.evaluation.montecarlo import evaluate  # noqa: E402
from fleettrack.scenario import Scenario, load_scenario  # noqa: E402
from fleettrack.targets import capture_truth  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
SCAN = tuple(10.0 ** (e / 2.0) for e in range(-6, 3))
LOW = (1e-4, 1e-5, 1e-6)  # below the goal's scan: what CV gains where the adaptive model goes
TARGETS = {
    "ardusub (real-flight.toml)": ("real-flight", DATA / "ardusub_small.tlog"),
    "copter (real-flight.toml)": ("real-flight",
                                  ROOT / "tests" / "data" / "dronekit_copter_flight.tlog"),
    "manoeuvre": ("manoeuvre", None),
    "turns": ("turns", None),
    "gaps": ("gaps", None),
}


def with_model(sc: Scenario, model: str, q_a: float | None = None) -> Scenario:
    t = dataclasses.replace(sc.target, model=model)
    if q_a is not None:
        t = dataclasses.replace(t, q_a=q_a)
    return dataclasses.replace(sc, target=t)


def fly(sc: Scenario, runs: int, seed: int, truth: object, gaps: object) -> tuple[dict, float]:
    t0 = time.perf_counter()
    s = evaluate(sc, runs, seed, truth=truth, truth_gaps_s=gaps)  # type: ignore[arg-type]
    return s, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=3, help="timings: best of this many")
    ap.add_argument("--paper-runs", type=int, default=200)
    ap.add_argument("--only", default=None, help="one target name of the table")
    ap.add_argument("--json", default=None, metavar="PATH")
    ap.add_argument("--capture", action="append", default=[], metavar="TLOG",
                    help="another capture to fly with real-flight.toml (repeatable)")
    args = ap.parse_args()
    rows = []
    targets = dict(TARGETS)
    targets.update({f"{Path(c).stem} (real-flight.toml)": ("real-flight", Path(c))
                    for c in args.capture})
    for name, (stem, capture) in targets.items():
        if args.only and args.only != name:
            continue
        base = load_scenario(ROOT / "scenarios" / f"{stem}.toml")
        truth = None
        gaps: tuple[tuple[float, float], ...] = ()
        if capture is not None:
            if not capture.exists():
                print(f"{name}: {capture} not found, skipped")
                continue
            cap = capture_truth(str(capture), base, None)
            if abs(cap.capture_s - base.duration_s) > 1.0:  # the whole capture, as the file's
                base = dataclasses.replace(base, duration_s=float(int(cap.capture_s)))
                cap = capture_truth(str(capture), base, None)
            truth, gaps = cap.truth, cap.gaps_s
        scan = {}
        for q in SCAN:
            s, _ = fly(with_model(base, "cv", q), args.runs, args.seed, truth, gaps)
            scan[q] = s["mean"]["rmse_estimate_m"]
        best_q = min(scan, key=lambda q: scan[q])
        low = {q: fly(with_model(base, "cv", q), args.runs, args.seed, truth, gaps)[0]["mean"]
               ["rmse_estimate_m"] for q in LOW}
        ad, _ = fly(with_model(base, "adaptive"), args.runs, args.seed, truth, gaps)
        nees = [u["nees"] for u in ad["uavs"]]
        t_cv = min(fly(with_model(base, "cv"), args.runs, args.seed, truth, gaps)[1]
                   for _ in range(args.repeat))
        t_ad = min(fly(with_model(base, "adaptive"), args.runs, args.seed, truth, gaps)[1]
                   for _ in range(args.repeat))
        row = {
            "target": name, "scenario": stem, "duration_s": base.duration_s,
            "cv_scan_rmse_m": {f"{q:.4g}": r for q, r in scan.items()},
            "cv_below_scan_rmse_m": {f"{q:.4g}": r for q, r in low.items()},
            "best_q_a": best_q, "best_cv_rmse_m": scan[best_q],
            "adaptive_rmse_m": ad["mean"]["rmse_estimate_m"],
            "ratio_to_best_cv": ad["mean"]["rmse_estimate_m"] / scan[best_q],
            "adaptive_nees_min": min(nees), "adaptive_nees_max": max(nees),
            "adaptive_nees": nees,
            "adaptive_centralized_rmse_m": ad["centralized"]["rmse_m"],
            "lost_track_runs": ad["tracking"]["lost_track_runs"],
            "mc_seconds_cv": t_cv, "mc_seconds_adaptive": t_ad, "time_ratio": t_ad / t_cv,
        }
        rows.append(row)
        print(f"{name:28s} best CV q_a {best_q:<7.4g} {scan[best_q]:.3f} m | adaptive "
              f"{row['adaptive_rmse_m']:.3f} m (x{row['ratio_to_best_cv']:.3f}) NEES "
              f"{min(nees):.2f}..{max(nees):.2f} lost runs {row['lost_track_runs']} | "
              f"central {row['adaptive_centralized_rmse_m']:.3f} m | MC {t_cv:.2f} s CV, "
              f"{t_ad:.2f} s adaptive (x{row['time_ratio']:.2f})", flush=True)
        print("    CV scan: " + "  ".join(f"{q:.4g}: {r:.3f}" for q, r in scan.items())
              + " | below it: " + "  ".join(f"{q:.0e}: {r:.3f}" for q, r in low.items()),
              flush=True)
    paper = load_scenario(ROOT / "scenarios" / "paper.toml")
    t_paper = min(fly(paper, args.paper_runs, args.seed, None, ())[1]
                  for _ in range(args.repeat))
    print(f"paper.toml ({paper.model()!r}) {args.paper_runs} runs: {t_paper:.2f} s (best of "
          f"{args.repeat})")
    if args.json:
        Path(args.json).write_text(json.dumps({"runs": args.runs, "seed": args.seed,
                                               "rows": rows, "paper_seconds": t_paper,
                                               "paper_runs": args.paper_runs}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
