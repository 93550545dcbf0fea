"""Scale study: decentralized / centralized RMSE and NEES against the fleet size, per fusion
rule and topology, through `montecarlo`'s `evaluate` (the batch engine).

    .venv/bin/python benchmarks/bench_scale.py                                 # 20 runs
    .venv/bin/python benchmarks/bench_scale.py --runs 200 --sizes 8 16 32 64
    .venv/bin/python benchmarks/bench_scale.py --rules icf --topologies ring ring-k:2

The fleet of N flies nominal.toml (or --scenario) with `fleet.uavs` = N and the issue's
radius 4N m. Prints, per (rule, topology, N): ratio, NEES, mean RMSE, the wall time
and the peak resident memory of this process so far; with --messages, the messages and
floats each follower sends per step (counted on the per-follower core); --json writes
the rows.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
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


def wire_floats(message: object) -> int:
    """Numbers a round message carries: a relay message its own count, a Contribution its
    values, an Estimate x and P's upper triangle."""
    floats = getattr(message, "floats", None)
    if floats is not None:
        return int(floats)
    values = getattr(message, "values", None)
    if values is not None:
        return len(values)
    n = message.x.shape[0]  # type: ignore[attr-defined]
    return n + n * (n + 1) // 2


def message_cost(sc: Scenario, steps: int = 40) -> tuple[float, float]:
    """(messages, floats) per follower per step: the per-follower core over a short run
    (every round message plus the final estimate each follower broadcasts)."""
    from fleettrack.core.follower import Follower
    from fleettrack.core.types import Observation
    from fleettrack.evaluation.world import generate

    short = dataclasses.replace(sc, duration_s=steps * sc.dt_s)
    world = generate(short, 1, 1)
    x0, P0 = sc.prior()
    fs = [Follower(sc.follower_config(i + 1), x0, P0, 0.0) for i in range(sc.n_uavs)]
    nb = [sc.graph.neighbours(i + 1) for i in range(sc.n_uavs)]
    count = floats = 0
    for k in range(world.steps):
        t = float(world.t_s[k])
        msgs = []
        for i, f in enumerate(fs):
            z = world.z[0, k, i]
            msgs.append(f.begin_step(t, Observation(t, (float(z[0]), float(z[1])),
                                                    tuple(world.var_m2[i]))).message)
        for _ in range(sc.fusion.rounds):
            count += len(msgs)
            floats += sum(wire_floats(m) for m in msgs)
            for i, f in enumerate(fs):
                for j in nb[i]:
                    f.receive(msgs[j - 1])
            msgs = [f.advance() for f in fs]
        count += len(msgs)  # the final estimates
        floats += sum(wire_floats(m) for m in msgs)
    per = sc.n_uavs * world.steps
    return count / per, floats / per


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
    ap.add_argument("--messages", action="store_true",
                    help="also count messages and floats per follower per step (per-follower "
                         "core, 40 steps; slow at N = 64)")
    args = ap.parse_args()
    base = load_scenario(args.scenario)
    console = Console(width=150)
    table = Table(title=f"{base.name}: {args.runs} runs, seed {args.seed}, radius 4N m")
    for col in ("rule", "topology", "N", "dec/cen", "NEES", "mean RMSE m", "central m",
                "seconds", "peak MB", "msgs/step", "floats/step"):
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
                       "seconds": secs, "peak_mb": peak_mb,
                       "worst_ratio": m["worst_ratio_to_centralized"],
                       "uav_rmse_m": [u["rmse_estimate_m"] for u in out["uavs"]]}
                msgs, floats = message_cost(sc) if args.messages else (math.nan, math.nan)
                row["messages_per_step"], row["floats_per_step"] = msgs, floats
                rows.append(row)
                table.add_row(rule, topo.describe(), str(n), f"{row['ratio']:.3f}",
                              f"{row['nees']:.2f}", f"{row['rmse_m']:.3f}",
                              f"{row['central_m']:.3f}", f"{secs:.1f}", f"{peak_mb:.0f}",
                              f"{msgs:.0f}", f"{floats:.0f}")
                console.print(f"{rule} {topo.describe()} N={n}: ratio {row['ratio']:.3f} "
                              f"(worst follower {row['worst_ratio']:.3f}) "
                              f"NEES {row['nees']:.2f} RMSE {row['rmse_m']:.3f} m "
                              f"({secs:.1f} s, peak {peak_mb:.0f} MB)")
    console.print(table)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
