"""Scale figures against the limit: each rule's decentralized/centralized ratio and NEES
(`montecarlo`'s evaluator) beside the delayed-information bound for the same graph and
rounds (`fleettrack.evaluation.bound`), at N = 8, 16, 32, 64, with the messages per
follower per step and how long each figure took.

    .venv/bin/python benchmarks/bench_scale.py                       # 20 runs, every rule
    .venv/bin/python benchmarks/bench_scale.py --runs 200 --rules icf ci --sizes 8 64
    .venv/bin/python benchmarks/bench_scale.py --bound-only          # the bound table alone
    .venv/bin/python benchmarks/bench_scale.py --out study.json      # and keep the study
    .venv/bin/fleettrack report study.json                           # its ratio-vs-N figure

The fleet of N flies `--scenario` (default nominal.toml) with fleet.uavs = N and the
issue's radius 4N m. The rules are the scenario's registry (`FUSION_RULES` where the
core has one, else the scenario's choices) or `--rules`. Topologies: `ring`,
`ring-k:K` and `range:R` (links within R metres of the formation: on radius 4N m,
R = 55 gives two neighbours on each side at every N >= 8); where the scenario has no
`[fleet] topology` field, only the ring can be flown (the bound is still printed for the
others).

Columns: bound x (the bound's fleet-mean RMSE over its centralized one, with the
rule's rounds per step), MC x (the Monte Carlo's), MC/bound, worst x (the worst
follower's ratio), NEES (goal 0.7-1.3), mean RMSE, msgs (messages each follower sends
per step: its round messages and its final estimate), deliv (what it receives: the
same times its neighbours), the seconds each figure took and the process's peak
resident memory so far.

`--out FILE` writes the study (`fleettrack.report.study`: JSON, or CSV when FILE ends in
.csv; one row per topology x N x rule: ratio, NEES, bound, messages, ...), which
`fleettrack report FILE` draws as the ratio against N with the bound as the reference.
"""

from __future__ import annotations

import argparse
import copy
import resource
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from fleettrack.evaluation.bound import (  # noqa: E402
    adjacency,
    delayed_information_bound,
    ring,
    ring_k,
)
from fleettrack.evaluation.montecarlo import evaluate  # noqa: E402
from fleettrack.report.study import Study, StudyRow, write_study  # noqa: E402
from fleettrack.scenario import ScenarioError  # noqa: E402
from fleettrack.scenario.files import read_toml  # noqa: E402
from fleettrack.scenario.spec import parse_scenario  # noqa: E402

out = Console(width=170)


def registered_rules() -> list[str]:
    """The fusion rules a scenario may name, without "local" (it fuses nothing)."""
    try:
        from fleettrack.core.rules import FUSION_RULES  # type: ignore[import-not-found]

        names = list(FUSION_RULES)
    except ImportError:
        names = ["icf", "ci", "local"]
    return [r for r in names if r != "local"]


Topo = tuple[str, float]  # ("ring", 1), ("ring-k", K) or ("range", R metres)


def parse_topology(text: str) -> Topo:
    if text == "ring":
        return "ring", 1
    kind, _, v = text.partition(":")
    if kind == "ring-k" and v.isdigit() and int(v) >= 1:
        return "ring-k", int(v)
    if kind == "range":
        try:
            r = float(v)
        except ValueError:
            r = 0.0
        if r > 0:
            return "range", r
    raise argparse.ArgumentTypeError(f"topology must be ring, ring-k:K (K >= 1) or range:R "
                                     f"(R > 0 metres), got {text!r}")


def describe(topology: Topo) -> str:
    if topology[0] == "ring":
        return "ring"
    if topology[0] == "range":
        return f"range ({topology[1]:g} m)"
    return f"ring-k (k={topology[1]})"


def scenario_for(base: dict[str, Any], n: int, rule: str, topology: Topo) -> Any:
    """The base scenario with n followers on radius 4n m, `rule`, and the topology; None when
    this tree's scenarios cannot name the topology."""
    data = copy.deepcopy(base)
    fleet = data.setdefault("fleet", {})
    fleet["uavs"], fleet["radius_m"] = n, 4.0 * n
    data.setdefault("fusion", {})["rule"] = rule
    if topology[0] != "ring":
        fleet["topology"] = topology[0]
        fleet["range_m" if topology[0] == "range" else "k"] = topology[1]
    try:
        return parse_scenario(data, name=f"{data.get('name', 'scenario')}-{n}")
    except ScenarioError as exc:
        if "topology" in str(exc) or "fleet.k" in str(exc) or "fleet.range_m" in str(exc):
            return None
        raise


def graph_of(n: int, topology: Topo) -> np.ndarray:
    if topology[0] == "range":  # the formation's range graph (the scenario's own)
        from fleettrack.core.topology import TopologySpec, build

        return adjacency(build(TopologySpec("range", range_m=float(topology[1])), n, 4.0 * n))
    return ring(n) if topology[0] == "ring" else ring_k(n, int(topology[1]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "nominal.toml"))
    ap.add_argument("--sizes", type=int, nargs="+", default=[8, 16, 32, 64])
    ap.add_argument("--topologies", type=parse_topology, nargs="+",
                    default=[("ring", 1), ("ring-k", 2)], metavar="ring|ring-k:K|range:R")
    ap.add_argument("--rules", nargs="+", default=None,
                    help="fusion rules (default: every registered rule but local)")
    ap.add_argument("--runs", type=int, default=20, help="Monte Carlo runs (default 20)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--bound-only", action="store_true", help="the bound table, no Monte Carlo")
    ap.add_argument("--out", "--json", dest="out", default=None, metavar="FILE",
                    help="write the study here (JSON, or CSV for a .csv name), for "
                         "`fleettrack report FILE`")
    args = ap.parse_args()
    base = read_toml(Path(args.scenario), "scenario file", ScenarioError)
    rules = args.rules or registered_rules()
    rows: list[dict[str, Any]] = []
    bounds: dict[tuple[Any, ...], tuple[Any, float]] = {}
    table = Table(title=f"{Path(args.scenario).stem}: decentralized / centralized RMSE against "
                  f"the delayed-information bound ({args.runs} runs, seed {args.seed})")
    for col in ("topology", "N", "rule", "rounds", "bound x", "MC x", "MC/bound", "worst x",
                "NEES", "mean RMSE m", "msgs", "deliv", "bound s", "MC s", "peak MB"):
        table.add_column(col, justify="left" if col in ("topology", "rule") else "right")
    started = time.perf_counter()
    for topology in args.topologies:
        for n in args.sizes:
            for rule in rules:
                sc = scenario_for(base, n, rule, ("ring", 1))  # the model, noise and rounds
                rounds = sc.fusion.rounds
                key = (topology, n, rounds)
                if key not in bounds:
                    t0 = time.perf_counter()
                    b = delayed_information_bound(graph_of(n, topology), max(rounds, 1),
                                                  sc.model(), sc.dt_s, sc.sensor.sigma_m**2)
                    bounds[key] = (b, time.perf_counter() - t0)
                b, bound_s = bounds[key]
                degree = int(adjacency(graph_of(n, topology)).sum(axis=1).max())
                msgs = rounds + 1
                row: dict[str, Any] = {
                    "topology": describe(topology), "n": n, "rule": rule, "rounds": rounds,
                    "bound_ratio": b.mean_ratio, "bound_rmse_m": b.mean_m,
                    "bound_centralized_m": b.centralized_m, "bound_s": bound_s,
                    "messages_sent": msgs, "messages_received": msgs * degree,
                }
                flown = None if args.bound_only else scenario_for(base, n, rule, topology)
                if flown is not None:
                    t0 = time.perf_counter()
                    mc = evaluate(flown, args.runs, args.seed)
                    row.update(mc_s=time.perf_counter() - t0,
                               mc_ratio=mc["mean"]["ratio_to_centralized"],
                               nees=mc["mean"]["nees"], mc_rmse_m=mc["mean"]["rmse_estimate_m"],
                               mc_worst=mc["mean"]["worst_ratio_to_centralized"],
                               peak_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                               mc_centralized_m=mc["centralized"]["rmse_m"])
                    row["mc_over_bound"] = row["mc_ratio"] / b.mean_ratio
                rows.append(row)

                def f(key: str, fmt: str = ".3f", r: dict[str, Any] = row) -> str:
                    return "-" if key not in r else format(r[key], fmt)

                table.add_row(row["topology"], str(n), rule, str(rounds),
                              f("bound_ratio"), f("mc_ratio"), f("mc_over_bound"), f("mc_worst"),
                              f("nees", ".2f"), f("mc_rmse_m"), str(msgs), str(msgs * degree),
                              f("bound_s", ".2f"), f("mc_s", ".1f"), f("peak_mb", ".0f"))
                if flown is None and not args.bound_only:
                    row["note"] = "no [fleet] topology in this tree: bound only"
    out.print(table)
    for topology in args.topologies:  # the bound's absolute gain with the fleet's size
        for rounds in sorted({r for (_, _, r) in bounds}):
            by_n = {n: bounds[(t, n, r)][0] for (t, n, r) in bounds
                    if (t, r) == (topology, rounds)}
            if 8 in by_n and 64 in by_n:
                out.print(f"{describe(topology)}, {rounds} round(s): the bound's mean RMSE at "
                          f"N = 8 over N = 64: {by_n[8].mean_m / by_n[64].mean_m:.2f} x")
    if any("note" in r for r in rows):
        out.print("topologies other than the ring: bound only (this tree's scenarios have no "
                  "[fleet] topology)", markup=False)
    out.print(f"total {time.perf_counter() - started:.1f} s")
    if args.out:
        path = write_study(study_of(rows, Path(args.scenario).stem, args.runs, args.seed),
                           args.out)
        out.print(f"wrote {path}")
    return 0


def study_of(rows: list[dict[str, Any]], scenario: str, runs: int, seed: int) -> Study:
    """The table's rows as a study file's (`fleettrack.report.study`)."""
    return Study(tuple(StudyRow(
        topology=r["topology"], n=r["n"], rule=r["rule"], rounds=r["rounds"],
        bound=r["bound_ratio"], ratio=r.get("mc_ratio"), nees=r.get("nees"),
        messages_sent=r["messages_sent"], messages_received=r["messages_received"],
        rmse_m=r.get("mc_rmse_m"), bound_rmse_m=r["bound_rmse_m"],
        centralized_m=r.get("mc_centralized_m"),
        worst_ratio=r.get("mc_worst"), seconds=r.get("mc_s")) for r in rows),
        scenario, runs, seed)


if __name__ == "__main__":
    from fleettrack.runtime import small_pages

    with small_pages():  # a study's tuning, as `fleettrack montecarlo` runs it
        sys.exit(main())
