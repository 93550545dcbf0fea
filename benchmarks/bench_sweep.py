"""Sweep benchmark on real Dask processes on loopback (`dask scheduler` + `dask worker`).

    .venv/bin/python benchmarks/bench_sweep.py                 # everything (a few minutes)
    .venv/bin/python benchmarks/bench_sweep.py --skip-big      # throughput and overhead only
    .venv/bin/python benchmarks/bench_sweep.py --repeat 3 --json bench_sweep.json

(a) throughput: the same grid (--cells of 8-follower paper variants x --runs) on
    one worker and on two, alternating --repeat times; ratio of wall times
    (first task submitted to last cell stored; cluster start-up not counted).
(b) scheduling overhead: (workers x wall - sum of the cells' evaluate() times)
    / sum of evaluate() times, per run of (a). On one worker that is pure
    scheduling, transfer and storing; on two it also holds the idle tail.
(c) the 500-cell x 20-run grid on two workers, one worker SIGKILLed at a random
    moment (seeded) while it runs a task and a fresh one started in its place:
    the time, the rows, the cells and the duplicate results dropped.
(d) bit for bit: every table of (a) against each other (cluster size), the
    default LocalCluster against the real cluster on the grid of (a), and
    --oracle cells of (c) against `evaluate()` in this process.

Every worker is one process with one thread. The machine's other load is
printed with the figures: the ratio in (a) assumes two idle cores.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from fleettrack.evaluation.montecarlo import evaluate  # noqa: E402
from fleettrack.sweep import expand, parse_sweep  # noqa: E402
from fleettrack.sweep import table as sweep_table  # noqa: E402
from fleettrack.sweep.cluster import LoopbackCluster, SweepRun, run_sweep  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "scenarios" / "paper.toml"

console = Console()
if not console.is_terminal:
    console = Console(width=120)

SMALL_AXES: dict[str, list[Any]] = {  # 80 cells
    "sensor.sigma_m": [1.0, 2.0, 3.0, 4.0, 5.0],
    "fdi.alpha": [1e-5, 1e-4, 1e-3, 1e-2],
    "links.loss_p": [0.0, 0.1],
    "fusion.iterations": [2, 3],
}
BIG_AXES: dict[str, list[Any]] = {  # 500 cells
    "sensor.sigma_m": [1.0, 2.0, 3.0, 4.0, 5.0],
    "fdi.alpha": [1e-5, 1e-4, 1e-3, 1e-2, 5e-2],
    "links.loss_p": [0.0, 0.05, 0.1, 0.2],
    "fusion.iterations": [1, 2, 3, 4, 5],
}


def spec_of(axes: Mapping[str, Sequence[Any]], runs: int, seed: int,
            limit: int | None = None) -> Any:
    spec = parse_sweep({"base": str(PAPER), "runs": runs, "seed": seed, "axes": axes})
    cells = expand(spec)
    return spec, cells[:limit] if limit else cells


def exact(rows: list[dict[str, Any]]) -> list[str]:
    return [json.dumps(r, sort_keys=True) for r in rows]


def loadavg() -> str:
    try:
        return " / ".join(f"{v:.1f}" for v in os.getloadavg())
    except OSError:  # pragma: no cover
        return "?"


def timed_run(workers: int, spec: Any, cells: list, work: Path, tag: str
              ) -> tuple[SweepRun, list[dict[str, Any]]]:
    with LoopbackCluster(workers, work / f"dask-{tag}") as cluster:
        run = run_sweep(spec, cells, work / f"out-{tag}", client=cluster.client)
    return run, sweep_table.read(work / f"out-{tag}")


def overhead(run: SweepRun) -> float:
    return (run.workers * run.wall_s - run.compute_s) / run.compute_s


def big_with_kill(spec: Any, cells: list, work: Path, rng: random.Random,
                  expected_s: float) -> dict[str, Any]:
    with LoopbackCluster(2, work / "dask-big") as cluster:
        outcome: dict[str, Any] = {}

        def sweep() -> None:
            try:
                outcome["run"] = run_sweep(spec, cells, work / "out-big", client=cluster.client)
            except BaseException as exc:  # noqa: BLE001 - reported below
                outcome["error"] = exc

        victim = rng.choice(sorted(cluster.workers))
        address = cluster.address_of(victim)
        kill_after = rng.uniform(0.15, 0.6) * expected_s
        t = threading.Thread(target=sweep)
        t0 = time.perf_counter()
        t.start()
        killed_at = None
        busy_tasks: tuple = ()
        while t.is_alive():
            now = time.perf_counter() - t0
            if killed_at is None and now >= kill_after:
                busy_tasks = tuple(cluster.client.processing(workers=[address]).get(address)
                                   or ())
                if busy_tasks:
                    cluster.kill(victim)
                    killed_at = now
                    cluster.add_worker("replacement")
            t.join(timeout=0.02)
        elapsed = time.perf_counter() - t0
    if "error" in outcome:
        raise outcome["error"]
    rows = sweep_table.read(work / "out-big")
    cell_ids = [r["cell"] for r in rows]
    return {
        "run": outcome["run"], "rows": rows, "elapsed_s": elapsed, "victim": victim,
        "killed_at_s": killed_at, "killed_task": busy_tasks[0] if busy_tasks else None,
        "unique_cells": len(set(cell_ids)), "complete": sorted(cell_ids) == list(range(
            len(cells))),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=80, help="cells of the throughput grid (<= 80)")
    ap.add_argument("--runs", type=int, default=20, help="runs per cell (default 20)")
    ap.add_argument("--repeat", type=int, default=2, help="1-worker/2-worker pairs (default 2)")
    ap.add_argument("--skip-big", action="store_true", help="skip (c) and its oracle check")
    ap.add_argument("--oracle", type=int, default=6, help="cells of (c) re-run in-process")
    ap.add_argument("--seed", type=int, default=1, help="seed of the sweeps and of the kill")
    ap.add_argument("--json", metavar="PATH", help="write the figures here")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    figures: dict[str, Any] = {"cpus": os.cpu_count(), "load_before": loadavg()}
    console.print(f"[bold]sweep benchmark[/] - {os.cpu_count()} CPUs, load {loadavg()}")

    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        work = Path(tmp)
        spec, cells = spec_of(SMALL_AXES, args.runs, args.seed, args.cells)
        # (a), (b)
        runs: dict[int, list[SweepRun]] = {1: [], 2: []}
        tables: list[list[str]] = []
        for rep in range(args.repeat):
            for n in (1, 2):
                run, rows = timed_run(n, spec, cells, work, f"{n}w-{rep}")
                runs[n].append(run)
                tables.append(exact(rows))
                console.print(f"  {len(cells)} cells on {n} worker(s): {run.wall_s:.2f} s wall, "
                              f"{run.compute_s:.2f} s compute, {run.tasks} tasks "
                              f"(load {loadavg()})")
        walls = {n: [r.wall_s for r in rs] for n, rs in runs.items()}
        ratios = [w1 / w2 for w1, w2 in zip(walls[1], walls[2], strict=True)]
        ratio_best = min(walls[1]) / min(walls[2])
        sizes_equal = all(t == tables[0] for t in tables)
        # (d) the default local cluster on the same grid
        local = run_sweep(spec, cells, work / "out-local", workers=2)
        local_equal = exact(sweep_table.read(work / "out-local")) == tables[0]
        figures.update({
            "grid_cells": len(cells), "runs": args.runs,
            "wall_s_1_worker": walls[1], "wall_s_2_workers": walls[2],
            "throughput_ratio_each": ratios, "throughput_ratio_median": statistics.median(ratios),
            "throughput_ratio_best_of": ratio_best,
            "overhead_1_worker": [overhead(r) for r in runs[1]],
            "overhead_2_workers": [overhead(r) for r in runs[2]],
            "compute_s_per_cell": statistics.median(r.compute_s / r.computed
                                                    for r in runs[1] + runs[2]),
            "tables_equal_across_cluster_sizes": sizes_equal,
            "local_cluster_equals_real_cluster": local_equal,
            "local_cluster_wall_s": local.wall_s,
        })
        if not args.skip_big:
            big_spec, big_cells = spec_of(BIG_AXES, args.runs, args.seed)
            rate_2 = len(cells) / min(walls[2])
            big = big_with_kill(big_spec, big_cells, work, rng, len(big_cells) / rate_2)
            run = big["run"]
            picks = sorted(rng.sample(range(len(big_cells)), min(args.oracle, len(big_cells))))
            oracle = [sweep_table.cell_row(c.index, c.values, big_spec.runs, big_spec.seed,
                                           evaluate(c.scenario, big_spec.runs, big_spec.seed))
                      for c in (big_cells[i] for i in picks)]
            by_cell = {r["cell"]: r for r in big["rows"]}
            oracle_equal = exact(oracle) == exact([by_cell[i] for i in picks])
            figures.update({
                "big_cells": len(big_cells), "big_wall_s": run.wall_s,
                "big_elapsed_s": big["elapsed_s"], "big_rows": len(big["rows"]),
                "big_unique_cells": big["unique_cells"], "big_complete": big["complete"],
                "big_duplicates_dropped": run.duplicates, "big_tasks": run.tasks,
                "big_overhead": overhead(run), "big_victim": big["victim"],
                "big_killed_at_s": big["killed_at_s"], "big_killed_task": big["killed_task"],
                "big_oracle_cells": picks, "big_oracle_equal": oracle_equal,
            })
    figures["load_after"] = loadavg()
    report(figures)
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2, default=str) + "\n")
    return 0


def report(f: dict[str, Any]) -> None:
    t = Table(title=f"sweep on Dask: {f['grid_cells']} cells x {f['runs']} runs, "
                    f"{f['compute_s_per_cell']:.2f} s per cell")
    t.add_column("figure")
    t.add_column("value", justify="right")
    t.add_column("goal", justify="right")
    pct = ", ".join(f"{100 * v:.1f}" for v in f["overhead_1_worker"])
    pct2 = ", ".join(f"{100 * v:.1f}" for v in f["overhead_2_workers"])
    t.add_row("throughput 2 workers / 1 (each pair)",
              ", ".join(f"{r:.2f}" for r in f["throughput_ratio_each"]), ">= 1.8")
    t.add_row("  best wall 1 worker / best wall 2", f"{f['throughput_ratio_best_of']:.2f}",
              ">= 1.8")
    t.add_row("overhead on 1 worker %", pct, "<= 5")
    t.add_row("overhead on 2 workers % (incl. idle tail)", pct2, "<= 5")
    t.add_row("tables equal across cluster sizes", str(f["tables_equal_across_cluster_sizes"]),
              "True")
    t.add_row("LocalCluster table == real cluster", str(f["local_cluster_equals_real_cluster"]),
              "True")
    if "big_cells" in f:
        t.add_row(f"{f['big_cells']}-cell grid on 2 workers, wall s", f"{f['big_wall_s']:.1f}",
                  "reported")
        t.add_row("  overhead % (2 workers, kill included)", f"{100 * f['big_overhead']:.1f}",
                  "")
        killed = (f"{f['big_victim']} at {f['big_killed_at_s']:.1f} s"
                  if f["big_killed_at_s"] is not None else "not killed (ended first)")
        t.add_row("  worker SIGKILLed mid-task", killed, "")
        t.add_row("  rows / unique cells / complete",
                  f"{f['big_rows']} / {f['big_unique_cells']} / {f['big_complete']}",
                  f"{f['big_cells']} / {f['big_cells']} / True")
        t.add_row("  duplicate results dropped", str(f["big_duplicates_dropped"]), "(not rows)")
        t.add_row(f"  {len(f['big_oracle_cells'])} cells == evaluate() in-process",
                  str(f["big_oracle_equal"]), "True")
    t.caption = f"load average before {f['load_before']}, after {f['load_after']}"
    console.print(t)


if __name__ == "__main__":
    sys.exit(main())
