"""Start-up benchmark: whole commands as a user runs them, measured in one run.

    .venv/bin/python benchmarks/bench_startup.py              # 7 rounds
    .venv/bin/python benchmarks/bench_startup.py --rounds 15
    .venv/bin/python benchmarks/bench_startup.py --against DIR   # DIR: another checkout

Each round runs, interleaved so that machine load hits all alike:
(a) a bare ``python -c "import numpy"`` (the yardstick);
(b) ``fleettrack --help`` (goal: at most 2 x (a));
(c) ``fleettrack montecarlo --scenario scenarios/paper.toml --runs 200 --quiet``,
    the paper's 200-run Monte Carlo as a whole command (goal: at most 2.0 s);
(d) ``python -c "import fleettrack.core.follower"``, what every process pays first;
(e) the same 200 runs timed inside one process (`evaluate` alone, no start-up),
    so that (c) - (e) is what start-up, parsing and printing cost.
With ``--against DIR`` (a checkout of other code, e.g. ``git archive REV | tar -x
-C DIR``) each round also runs (b) and (c) from DIR (``PYTHONPATH=DIR``), and the
ratios of the medians are printed: a before/after that machine load cancels in.
It prints the best and median wall time of each, the ratio (b)/(a) of the medians
and of the bests, and says whether each goal is met. ``python -X importtime`` on
any of the commands shows where the rest goes.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
CLI = [PY, "-m", "fleettrack"]

COMMANDS: dict[str, list[str]] = {
    "import numpy": [PY, "-c", "import numpy"],
    "fleettrack --help": [*CLI, "--help"],
    "montecarlo 200 runs": [*CLI, "montecarlo", "--scenario", str(ROOT / "scenarios/paper.toml"),
                            "--runs", "200", "--quiet"],
    "import core.follower": [PY, "-c", "import fleettrack.core.follower"],
}


EVALUATE_ONLY = (
    "import sys, time; from fleettrack.scenario import load_scenario; "
    "from fleettrack.evaluation.montecarlo import evaluate; "
    f"sc = load_scenario({str(ROOT / 'scenarios/paper.toml')!r}); "
    "t0 = time.perf_counter(); evaluate(sc, 200, 1); print(time.perf_counter() - t0)"
)


def wall_s(cmd: list[str], code: Path | None = None) -> float:
    env = dict(os.environ)
    if code is not None:
        env["PYTHONPATH"] = str(code)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, cwd=code or ROOT, env=env)
    return time.perf_counter() - t0


def evaluate_only_s() -> float:
    out = subprocess.run([PY, "-c", EVALUATE_ONLY], check=True, capture_output=True, text=True,
                         cwd=ROOT).stdout
    return float(out.strip())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7, help="rounds of every command")
    parser.add_argument("--against", type=Path, metavar="DIR",
                        help="also time --help and the Monte Carlo from this other checkout")
    args = parser.parse_args(argv)
    other = {f"{name} [other]": cmd for name, cmd in COMMANDS.items()
             if args.against and name in ("fleettrack --help", "montecarlo 200 runs")}
    print(f"python {platform.python_version()}, {os.cpu_count()} CPUs, {platform.machine()}, "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for cmd in COMMANDS.values():  # warm the page cache and the bytecode once
        wall_s(cmd)
    times: dict[str, list[float]] = {name: [] for name in [*COMMANDS, "evaluate() alone",
                                                             *other]}
    for _ in range(args.rounds):
        for name, cmd in COMMANDS.items():
            times[name].append(wall_s(cmd))
        times["evaluate() alone"].append(evaluate_only_s())
        for name, cmd in other.items():
            times[name].append(wall_s(cmd, args.against))
    print(f"{'command':24} {'best s':>8} {'median s':>9}")
    for name, ts in times.items():
        print(f"{name:24} {min(ts):8.3f} {statistics.median(ts):9.3f}")
    med = {name: statistics.median(ts) for name, ts in times.items()}
    best = {name: min(ts) for name, ts in times.items()}
    ratio_med = med["fleettrack --help"] / med["import numpy"]
    ratio_best = best["fleettrack --help"] / best["import numpy"]
    mc = med["montecarlo 200 runs"]
    print(f"fleettrack --help / import numpy: {ratio_med:.2f} x (medians), "
          f"{ratio_best:.2f} x (bests); goal <= 2 x: {'met' if ratio_med <= 2 else 'NOT met'}")
    print(f"montecarlo 200 runs, whole command: {mc:.2f} s (median); goal <= 2.0 s: "
          f"{'met' if mc <= 2.0 else 'NOT met'}")
    print(f"of which outside evaluate() (start-up, parsing, printing): "
          f"{mc - med['evaluate() alone']:.2f} s (medians)")
    for name in other:
        mine = name.removesuffix(" [other]")
        print(f"{mine}: this code / the other: {med[mine] / med[name]:.2f} (medians)")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
