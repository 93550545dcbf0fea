"""Benchmark: score, report and rerun of a 120 s eight-follower run.

    .venv/bin/python benchmarks/bench_report.py [--run-dir DIR] [--speed 20]

Without --run-dir it flies one first (`fleettrack up --scenario scenarios/paper.toml
--speed 20 --mqtt none --gcs none --out DIR`), then times:

- load_run + score_run      goal <= 2 s
- report (figures + HTML)   goal <= 10 s
- rerun (every follower)    no goal: reported
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

GOALS_S = {"load_run + score_run": 2.0, "report (figures + HTML)": 10.0}


def fly(out: Path, speed: float) -> None:
    from fleettrack.cli import main

    code = main(["up", "--scenario", str(ROOT / "scenarios" / "paper.toml"), "--speed",
                 str(speed), "--mqtt", "none", "--gcs", "none", "--out", str(out), "--quiet"])
    if code != 0:
        raise SystemExit(f"fleettrack up failed ({code}); see {out}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-dir", type=Path, help="an existing run directory (run.tlog)")
    parser.add_argument("--speed", type=float, default=20.0)
    args = parser.parse_args(argv)

    from rich.table import Table

    from fleettrack.evaluation.runlog import load_run, score_run
    from fleettrack.report import make_report
    from tools import console
    from tools.rerun import rerun

    tmp = None
    run_dir = args.run_dir
    if run_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench-report-")
        run_dir = Path(tmp.name) / "run"
        started = time.perf_counter()
        fly(run_dir, args.speed)
        console.note(f"flew the run in {time.perf_counter() - started:.1f} s")
    tlog = run_dir / "run.tlog"
    timings: dict[str, float] = {}
    cpu: dict[str, float] = {}

    def timed(name: str, fn):  # noqa: ANN001, ANN202 - a local helper
        t, c = time.perf_counter(), time.process_time()
        value = fn()
        timings[name] = time.perf_counter() - t
        cpu[name] = time.process_time() - c
        return value

    summary = timed("load_run + score_run", lambda: score_run(load_run(tlog)))
    timed("report (figures + HTML)", lambda: make_report(tlog, run_dir / "report"))
    result = timed("rerun (every follower)", lambda: rerun(tlog))

    table = Table(title=f"{summary['steps']} steps x {len(summary['uavs'])} followers "
                  f"({tlog})")
    for col in ("what", "wall s", "CPU s", "goal", ""):
        table.add_column(col, justify="right")
    for name, s in timings.items():
        goal = GOALS_S.get(name)
        ok = "" if goal is None else ("ok" if s <= goal else "SLOW")
        table.add_row(name, f"{s:.2f}", f"{cpu[name]:.2f}", "-" if goal is None else
                      f"<= {goal:g}", ok)
    worst = max(max(f.max_abs_x, f.max_abs_P) for f in result.followers)
    table.caption = (f"rerun: {'identical' if result.identical else 'DIFFERS'}, max |new - "
                     f"recorded| {worst:.3g}, rounds cut live "
                     f"{sum(f.rounds_cut_live for f in result.followers)}")
    console.out.print(table)
    console.note("wall time counts against the goals; CPU time tells a loaded machine apart")
    if tmp is not None:
        tmp.cleanup()
    slow = [n for n, g in GOALS_S.items() if timings[n] > g]
    return 1 if slow else 0


if __name__ == "__main__":
    sys.exit(main())
