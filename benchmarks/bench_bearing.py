"""A bearing-only fleet: fused against local tracking, over the per-follower reference.

    .venv/bin/python benchmarks/bench_bearing.py              # 20 runs per rule
    .venv/bin/python benchmarks/bench_bearing.py --runs 5 --scenario scenarios/bearing.toml

The scenario (scenarios/bearing.toml: eight followers, 1 deg bearing noise, 90 deg field
of view, no range, 30 m formation radius) is flown by the per-follower core
(`evaluation.relative.score_relative`; the batch engine models position sensors only)
with only `fusion.rule` changed, same seed, same runs. Each follower holds its slot
around its own estimate with its detector aimed at it, so a follower that loses the
target from its field of view stays blind. Goals: fused RMSE <= 1.5 m, every follower's
NEES 0.7 .. 1.5; the local rule's figures say whether a follower alone holds the track.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleettrack.core.follower import FusionConfig  # noqa: E402
from fleettrack.evaluation.relative import LOST_M, score_relative  # noqa: E402
from fleettrack.scenario import load_scenario  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="scenarios/bearing.toml")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rules", default="icf,ci,local")
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    s = sc.sensor
    print(f"{sc.name}: {sc.n_uavs} followers, bearing {s.bearing_sigma_deg:g} deg, "
          f"fov {s.fov_deg:g} deg, range "
          f"{'none' if s.range_sigma_m is None else f'{s.range_sigma_m:g} m'}, "
          f"radius {sc.radius_m:g} m, {sc.duration_s:g} s scored from {sc.score_from_s:g} s, "
          f"{args.runs} runs, seed {args.seed}")
    print(f"{'rule':6} {'RMSE m':>8} {'worst m':>8} {'NEES min':>9} {'NEES max':>9} "
          f"{'in 99 %':>8} {'detected':>9} {'lost runs':>10} {'s':>6}")
    for rule in args.rules.split(","):
        t0 = time.perf_counter()
        r = score_relative(dataclasses.replace(sc, fusion=FusionConfig(rule, sc.fusion.iterations)),
                           args.runs, args.seed)
        ok = sum(1 for c in r.nees_consistent if c)
        print(f"{rule:6} {r.fleet_rmse_m:8.2f} {r.rmse_m.max():8.2f} {r.nees.min():9.2f} "
              f"{r.nees.max():9.2f} {ok:>5}/{sc.n_uavs} {r.detected.mean():9.2f} "
              f"{int(r.lost_runs.sum()):>5}/{args.runs * sc.n_uavs} "
              f"{time.perf_counter() - t0:6.1f}")
    print(f"(lost: a follower's last estimate beyond {LOST_M:g} m; detected: share of "
          f"scored steps with a detection fused)")


if __name__ == "__main__":
    main()
