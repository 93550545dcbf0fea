"""GOSPA and OSPA per call: fleettrack.evaluation.multitarget against Stone Soup's.

    .venv/bin/python benchmarks/bench_gospa.py                 # K = 4 and K = 10
    .venv/bin/python benchmarks/bench_gospa.py --sets 500 --repeat 7 --k 4 10 20

Both sides get the same seeded sets, in the same run: K truths in a 400 x 400 m
square; each detected with probability 0.9 as an estimate with 2 m of noise, plus
Poisson(1) false estimates anywhere. Stone Soup's `State` objects are built before
the clock starts, so only the metric call is timed (`GOSPAMetric.compute_gospa_metric`,
`OSPAMetric.compute_OSPA_distance`, both with its default Euclidean measure). c = 10,
p = 2. Each figure is the mean over --sets pairs of each pair's best time of
--repeat calls, in microseconds; every pair's GOSPA is checked equal to Stone Soup's (1e-9) first.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import stonesoup  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402
from stonesoup.metricgenerator.ospametric import GOSPAMetric, OSPAMetric  # noqa: E402
from stonesoup.types.array import StateVector  # noqa: E402
from stonesoup.types.state import State  # noqa: E402

from fleettrack.evaluation.multitarget import gospa, ospa  # noqa: E402

console = Console()
if not console.is_terminal:
    console = Console(width=120)

C_M, P = 10.0, 2.0
T0 = datetime.datetime(2026, 1, 1)


def make_sets(k: int, count: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        X = rng.uniform(0.0, 400.0, size=(k, 2))
        seen = X[rng.random(k) < 0.9]
        false = rng.uniform(0.0, 400.0, size=(rng.poisson(1.0), 2))
        Y = np.concatenate([seen + rng.normal(0.0, 2.0, size=seen.shape), false])
        out.append((X, rng.permutation(Y)))
    return out


def states(points: np.ndarray) -> list[State]:
    return [State(StateVector(list(row)), timestamp=T0) for row in points]


def best_us(calls: list[Callable[[], object]], repeat: int) -> float:
    """Mean over the calls of each call's best time in --repeat passes, in microseconds:
    a call the scheduler preempted (2 shared cores) counts at its unpreempted time."""
    clock = time.perf_counter
    best = np.full(len(calls), np.inf)
    for _ in range(repeat):
        for i, call in enumerate(calls):
            t0 = clock()
            call()
            best[i] = min(best[i], clock() - t0)
    return float(np.mean(best)) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, nargs="+", default=[4, 10], help="targets per set")
    ap.add_argument("--sets", type=int, default=300, help="set pairs per K")
    ap.add_argument("--repeat", type=int, default=5, help="passes; the best is kept")
    ap.add_argument("--seed", type=int, default=28)
    args = ap.parse_args()

    console.print(f"python {platform.python_version()}, numpy {np.__version__}, "
                  f"stonesoup {stonesoup.__version__}; c = {C_M} m, p = {P}, alpha = 2")
    g_ref, o_ref = GOSPAMetric(c=C_M, p=P), OSPAMetric(c=C_M, p=P)
    table = Table("K", "sets", "GOSPA ours (us)", "GOSPA Stone Soup (us)", "ratio",
                  "OSPA ours (us)", "OSPA Stone Soup (us)", "ratio")
    for k in args.k:
        sets = make_sets(k, args.sets, args.seed + k)
        ss = [(states(Y), states(X)) for X, Y in sets]  # (measured, truth)
        for (X, Y), (meas, truth) in zip(sets, ss, strict=True):
            theirs = g_ref.compute_gospa_metric(meas, truth)[0].value
            ours = gospa(X, Y, c=C_M, p=P)
            for part in ("distance", "localisation", "missed", "false"):
                assert abs(getattr(ours, part) - float(theirs[part])) <= 1e-9 * max(
                    1.0, abs(float(theirs[part]))), (k, part)
        g_ours = best_us([functools.partial(gospa, X, Y, c=C_M, p=P) for X, Y in sets],
                         args.repeat)
        g_ss = best_us([functools.partial(g_ref.compute_gospa_metric, m, t) for m, t in ss],
                       args.repeat)
        o_ours = best_us([functools.partial(ospa, X, Y, c=C_M, p=P) for X, Y in sets],
                         args.repeat)
        o_ss = best_us([functools.partial(o_ref.compute_OSPA_distance, m, t) for m, t in ss],
                       args.repeat)
        table.add_row(str(k), str(len(sets)), f"{g_ours:.1f}", f"{g_ss:.1f}",
                      f"{g_ss / g_ours:.0f} x", f"{o_ours:.1f}", f"{o_ss:.1f}",
                      f"{o_ss / o_ours:.0f} x")
    console.print(table)


if __name__ == "__main__":
    main()
