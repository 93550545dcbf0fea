"""Monte Carlo engine benchmark: the vectorized engine against the per-follower core.

    .venv/bin/python benchmarks/bench_montecarlo.py                      # 200 runs of paper.toml
    .venv/bin/python benchmarks/bench_montecarlo.py --runs 50 --repeat 5
    .venv/bin/python benchmarks/bench_montecarlo.py --scenario scenarios/nominal.toml

(a) `evaluate()` end to end (world generation + batch engine + scoring), best and
    median of --repeat timings;
(b) the same work through the per-follower core (`run_reference`: N `Follower`
    objects on filterpy, fusion and FDI in plain Python), for --reference-runs
    runs, extrapolated linearly to --runs, and the ratio to (a);
(c) the per-follower core's step time: `Follower.begin_step` plus the fusion
    rounds (`advance`), per follower per step, in microseconds;
(d) with --baseline DIR (a checkout of older code, e.g. `git worktree add /tmp/old
    COMMIT`): (a) of that code in a subprocess, alternating with this code's, and the
    ratio new / old of the best times (same machine, same run).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from fleettrack.core.follower import Follower  # noqa: E402
from fleettrack.core.types import Observation  # noqa: E402
from fleettrack.evaluation.montecarlo import evaluate  # noqa: E402
from fleettrack.evaluation.reference import run_reference  # noqa: E402
from fleettrack.scenario import Scenario, load_scenario  # noqa: E402
from fleettrack.scenario.world import World, generate  # noqa: E402

console = Console()
if not console.is_terminal:
    console = Console(width=120)  # a log file or a pipe: don't wrap the table at 80 columns


def time_evaluate(scenario: Scenario, runs: int, seed: int, repeat: int) -> list[float]:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        evaluate(scenario, runs, seed)
        times.append(time.perf_counter() - t0)
    return times


def time_reference(scenario: Scenario, runs: int, seed: int) -> tuple[float, float]:
    """(seconds for `runs` reference runs incl. world generation, seconds of which generation)."""
    t0 = time.perf_counter()
    world = generate(scenario, runs, seed)
    gen = time.perf_counter() - t0
    for r in range(runs):
        run_reference(world, r)
    return time.perf_counter() - t0, gen


def core_step_us(world: World, steps: int) -> tuple[float, float, float]:
    """Mean microseconds per follower per step: (begin_step, advance rounds, total)."""
    sc = world.scenario
    N = sc.n_uavs
    x0, P0 = sc.prior()
    followers = [Follower(sc.follower_config(i + 1), x0, P0, 0.0) for i in range(N)]
    sides = [sc.graph.neighbours(i + 1) for i in range(N)]
    rounds = sc.fusion.rounds
    t_begin = t_advance = 0.0
    steps = min(steps, world.steps)
    clock = time.perf_counter
    for k in range(steps):
        t = float(world.t_s[k])
        messages = []
        for i, f in enumerate(followers):
            obs = None
            if world.delivered[0, k, i]:
                z = world.z[0, k, i]
                obs = Observation(t, (float(z[0]), float(z[1])), tuple(world.var_m2[i]))
            c0 = clock()
            start = f.begin_step(t, obs)
            t_begin += clock() - c0
            messages.append(start.message)
        for stage in range(rounds + 1):
            for i, f in enumerate(followers):
                for side, j in enumerate(sides[i]):
                    if world.link_ok[0, k, stage, i, side]:
                        f.receive(messages[j - 1])
            if stage == rounds:
                break
            new = []
            for f in followers:
                c0 = clock()
                new.append(f.advance())
                t_advance += clock() - c0
            messages = new
    n = steps * N
    return 1e6 * t_begin / n, 1e6 * t_advance / n, 1e6 * (t_begin + t_advance) / n


_TIME_EVALUATE = """
import sys, time
sys.path.insert(0, '.')
from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.scenario import load_scenario
try:  # where the command sets it (in a tree that set it inside evaluate: nothing to do)
    from fleettrack.runtime import small_pages
except ImportError:
    from contextlib import nullcontext as small_pages
sc = load_scenario(sys.argv[1])
with small_pages():
    evaluate(sc, 5, int(sys.argv[3]))
    t0 = time.perf_counter()
    evaluate(sc, int(sys.argv[2]), int(sys.argv[3]))
    print(time.perf_counter() - t0)
"""


def time_tree(tree: Path, scenario: str, runs: int, seed: int) -> float:
    """Seconds of one `evaluate()` of `runs` runs by the code in `tree` (a fresh process)."""
    import subprocess

    out = subprocess.run([sys.executable, "-c", _TIME_EVALUATE, scenario, str(runs), str(seed)],
                         cwd=tree, check=True, capture_output=True, text=True)
    return float(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200, help="Monte Carlo runs (default 200)")
    parser.add_argument("--scenario", default="scenarios/paper.toml", help="scenario TOML file")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=3, help="timings of (a) (default 3)")
    parser.add_argument("--reference-runs", type=int, default=2,
                        help="runs of the per-follower core to extrapolate from (default 2)")
    parser.add_argument("--core-steps", type=int, default=400,
                        help="steps of the core step-time measurement (default 400)")
    parser.add_argument("--baseline", type=Path, default=None, metavar="DIR",
                        help="also time (a) with the code checked out in DIR, alternating")
    args = parser.parse_args(argv)
    scenario = load_scenario(args.scenario)

    coretype = os.environ.get("OPENBLAS_CORETYPE")
    console.print(f"OPENBLAS_CORETYPE: {coretype if coretype else 'not set'}")
    console.print(f"python {platform.python_version()}, numpy {np.__version__}, "
                  f"{os.cpu_count()} CPUs, {platform.machine()}; load average "
                  f"{', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    console.print(f"scenario {scenario.name}: {scenario.n_uavs} UAVs x {scenario.steps} steps, "
                  f"fusion {scenario.fusion.rule} ({scenario.fusion.rounds} rounds)")

    evaluate(scenario, min(args.runs, 5), args.seed)  # warm-up: imports, caches
    batch = time_evaluate(scenario, args.runs, args.seed, args.repeat)
    best, median = min(batch), statistics.median(batch)

    ref_s, ref_gen = time_reference(scenario, args.reference_runs, args.seed)
    ref_total = ref_s * args.runs / args.reference_runs

    world = generate(scenario, 1, args.seed)
    begin_us, advance_us, step_us = core_step_us(world, args.core_steps)

    node_steps = args.runs * scenario.n_uavs * scenario.steps
    table = Table(title=f"Monte Carlo: {args.runs} runs of {Path(args.scenario).name}")
    table.add_column("what")
    table.add_column("seconds", justify="right")
    table.add_column("us / node-step", justify="right")
    table.add_column("note")
    table.add_row("(a) evaluate(), best", f"{best:.2f}", f"{1e6 * best / node_steps:.2f}",
                  f"of {args.repeat}: " + ", ".join(f"{t:.2f}" for t in batch))
    table.add_row("(a) evaluate(), median", f"{median:.2f}", f"{1e6 * median / node_steps:.2f}",
                  "world + batch engine + scoring")
    table.add_row("(b) per-follower core", f"{ref_total:.1f}",
                  f"{1e6 * ref_total / node_steps:.1f}",
                  f"run_reference x {args.reference_runs} ({ref_s:.2f} s, generation "
                  f"{ref_gen:.2f} s) extrapolated")
    table.add_row("(b) / (a) best", f"{ref_total / best:.0f}x", "", "speed-up of the batch engine")
    table.add_row("(c) Follower.begin_step", "", f"{begin_us:.1f}",
                  f"mean over {min(args.core_steps, world.steps)} steps x {scenario.n_uavs}")
    table.add_row("(c) Follower.advance rounds", "", f"{advance_us:.1f}",
                  f"{scenario.fusion.rounds} round(s) per step")
    table.add_row("(c) core step total", "", f"{step_us:.1f}",
                  f"budget at {1 / scenario.dt_s:g} Hz: {1e6 * scenario.dt_s:.0f} us")
    console.print(table)
    if args.baseline is not None:
        here = Path(__file__).resolve().parents[1]
        old: list[float] = []
        new: list[float] = []

        def scen(tree: Path) -> str:  # each tree its own copy (its parser, its fields)
            p = Path(args.scenario)
            return str(p if p.is_absolute() else (tree / p).resolve())

        for _ in range(args.repeat):
            old.append(time_tree(args.baseline, scen(args.baseline), args.runs, args.seed))
            new.append(time_tree(here, scen(here), args.runs, args.seed))
        console.print(f"(d) evaluate() of {args.runs} runs, fresh processes, alternating: "
                      f"baseline {args.baseline} best {min(old):.2f} s "
                      f"({', '.join(f'{t:.2f}' for t in old)}), this code best {min(new):.2f} s "
                      f"({', '.join(f'{t:.2f}' for t in new)}): ratio new / old "
                      f"{min(new) / min(old):.2f}")
    return 0


if __name__ == "__main__":
    from fleettrack.runtime import small_pages

    with small_pages():  # a study's tuning, as `fleettrack montecarlo` runs it
        sys.exit(main())
