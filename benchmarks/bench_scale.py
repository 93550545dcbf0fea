"""Scale study: decentralized / centralized RMSE and NEES against the fleet size, per fusion
rule and topology, through `montecarlo`'s `evaluate` (the batch engine).

    .venv/bin/python benchmarks/bench_scale.py                                 # 20 runs
    .venv/bin/python benchmarks/bench_scale.py --runs 200 --sizes 8 16 32 64
    .venv/bin/python benchmarks/bench_scale.py --rules icf --topologies ring ring-k:2

The fleet of N flies nominal.toml (or --scenario) with `fleet.uavs` = N and the issue's
radius 4N m. Prints, per (rule, topology, N): ratio, NEES, mean RMSE, the wall time
and the peak resident memory of this process so far; --json writes the rows.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from fleettrack.core.follower import FusionConfig  # noqa: E402
from fleettrack.core.topology import TopologySpec  # noqa: E402
from fleettrack.evaluation.montecarlo import evaluate  # noqa: E402
from fleettrack.scenario import Scenario, load_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def topology(text: str) -> TopologySpec:
    kind, _, k = text.partition(":")
    return TopologySpec(kind, int(k)) if k else TopologySpec(kind, 2 if kind == "ring-k" else 1)


def at_size(sc: Scenario, n: int, rule: str, topo: TopologySpec, iterations: int) -> Scenario:
    fusion = FusionConfig(rule=rule, iterations=iterations)  # type: ignore[arg-type]
    return dataclasses.replace(sc, n_uavs=n, radius_m=4.0 * n, topology=topo, fusion=fusion,
                               name=f"{sc.name} N={n} {rule} {topo.describe()}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "nominal.toml"))
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--sizes", type=int, nargs="+", default=[8, 16, 32, 64])
    ap.add_argument("--rules", nargs="+", default=["icf"])
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--topologies", nargs="+", default=["ring", "ring-k:2"])
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    base = load_scenario(args.scenario)
    console = Console()
    table = Table(title=f"{base.name}: {args.runs} runs, seed {args.seed}, radius 4N m")
    for col in ("rule", "topology", "N", "dec/cen", "NEES", "mean RMSE m", "central m",
                "seconds", "peak MB"):
        table.add_column(col, justify="right")
    rows = []
    for rule in args.rules:
        for tname in args.topologies:
            topo = topology(tname)
            for n in args.sizes:
                sc = at_size(base, n, rule, topo, args.iterations)
                t0 = time.perf_counter()
                out = evaluate(sc, args.runs, args.seed)
                secs = time.perf_counter() - t0
                peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
                m = out["mean"]
                row = {"rule": rule, "topology": topo.describe(), "n": n, "runs": args.runs,
                       "ratio": m["ratio_to_centralized"], "nees": m["nees"],
                       "rmse_m": m["rmse_estimate_m"], "central_m": out["centralized"]["rmse_m"],
                       "seconds": secs, "peak_mb": peak_mb}
                rows.append(row)
                table.add_row(rule, topo.describe(), str(n), f"{row['ratio']:.3f}",
                              f"{row['nees']:.2f}", f"{row['rmse_m']:.3f}",
                              f"{row['central_m']:.3f}", f"{secs:.1f}", f"{peak_mb:.0f}")
                console.print(f"{rule} {topo.describe()} N={n}: ratio {row['ratio']:.3f} "
                              f"NEES {row['nees']:.2f} RMSE {row['rmse_m']:.3f} m "
                              f"({secs:.1f} s)")
    console.print(table)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
