"""The whole fuzz corpus through every command that reads a capture, and `up`'s refusals.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_corpus.py [--captures 1000]
        [--run-tlog RUN.tlog] [--up-every 50] [--json PATH]

Part 1: `tests/fuzz_corpus.py`'s seeded corpus (ArduSub capture slices, and the start
of a fleet run's tlog when one is given or found in runs/), each capture through
`tlog info` (text, JSON), `replay` at x1000, `score`, `report`, `rerun`,
`montecarlo --target-from` and, for every N-th, the real `up --target-from`.
Reported: tracebacks, hangs, exits that were neither 0 nor a one-line error, the
implausible timestamps injected and reported, and the time per command.

Part 2: `fleettrack up` given bad input (each a real command): the wall time to its
one-line refusal, and whether any process of a fleet had started (a run directory
with a simulator or companion log).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tests import fuzz_corpus as fc  # noqa: E402

BAD_UP_INPUTS = {
    "--duration 0": ["--duration", "0"],
    "--duration -5": ["--duration", "-5"],
    "--duration nan": ["--duration", "nan"],
    "--speed inf": ["--speed", "inf"],
    "--base-port 5": ["--base-port", "5"],
    "--signing-key missing": ["--signing-key", "/nonexistent/key"],
    "--mqtt http://x": ["--mqtt", "http://x"],
    "--target-from missing": ["--target-from", "/nonexistent.tlog"],
    "--target-from 0xFE file": ["--target-from", "{fe}"],
    "--target-from zero fixes only": ["--target-from",
                                      str(fc.DATA / "ardusub_pymavlink_bug_2023-04-18_11-03-34"
                                          ".tlog")],
    "--target-sysid 7 (no such stream)": ["--target-from", str(fc.ARDUSUB),
                                          "--target-sysid", "7"],
    "--target-sysid 300": ["--target-sysid", "300"],
}


def refusals(tmp: Path) -> dict:
    fe = tmp / "fe.tlog"
    fe.write_bytes(b"\xfe" * 200_000)
    out: dict[str, Any] = {}
    for name, extra in BAD_UP_INPUTS.items():
        run_dir = tmp / f"up-{len(out)}"
        argv = [sys.executable, "-m", "fleettrack", "up", "--scenario",
                str(REPO / "scenarios" / "nominal.toml"), "--out", str(run_dir), "--quiet",
                *[a.replace("{fe}", str(fe)) for a in extra]]
        started = time.perf_counter()
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=120)
        wall = time.perf_counter() - started
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
        started_any = run_dir.exists() and any(run_dir.glob("*.log"))
        out[name] = {"exit": proc.returncode, "wall_s": round(wall, 3), "cpu_s": round(cpu, 3),
                     "error_lines": len(lines), "processes_started": started_any,
                     "message": lines[0][:160] if lines else proc.stderr[-300:]}
    return out


def _find_run_tlog() -> Path | None:
    runs = sorted((REPO / "runs").glob("*/run.tlog"), key=lambda p: p.stat().st_mtime)
    return runs[-1] if runs else None


def _fly(tmp: Path) -> Path:
    from tests.fleet_helpers import fleet_spec, fly

    out = tmp / "base-run"
    fly(fleet_spec(out, duration_s=10.0))
    return out / "run.tlog"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--captures", type=int, default=1000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--run-tlog", type=Path, default=None,
                   help="a fleet run's tlog to mutate (default: the newest runs/*/run.tlog, "
                   "else a 10 s flight made here)")
    p.add_argument("--up-every", type=int, default=50)
    p.add_argument("--report-every", type=int, default=1)
    p.add_argument("--skip-corpus", action="store_true")
    p.add_argument("--bound", type=float, default=120.0, help="seconds a command may take")
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args()
    figures: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench-corpus-") as tmp_name:
        tmp = Path(tmp_name)
        figures["up_refusals"] = refusals(tmp)
        figures["up_refusal_max_wall_s"] = max(v["wall_s"] for v in figures["up_refusals"].values())
        figures["up_refusal_max_cpu_s"] = max(v["cpu_s"] for v in figures["up_refusals"].values())
        figures["load_average"] = os.getloadavg()
        figures["up_refusals_all_one_line_before_any_process"] = all(
            v["exit"] == 2 and v["error_lines"] == 1 and not v["processes_started"]
            for v in figures["up_refusals"].values())
        print(json.dumps(figures, indent=2), flush=True)
        if not a.skip_corpus:
            run_tlog = a.run_tlog or _find_run_tlog() or _fly(tmp)
            bases = {"ardusub": fc.ardusub_base(), "run": fc.run_base(run_tlog)}
            corpus = fc.make_corpus(bases, a.captures, a.seed)
            started = time.perf_counter()
            totals = fc.Totals()

            def progress(i: int, n: int) -> None:
                print(f"corpus {i}/{n}: {totals.tracebacks} tracebacks, {totals.hangs} hangs, "
                      f"{totals.bad_exits} bad exits, implausible stamps "
                      f"{totals.reported_implausible}/{totals.injected_implausible} reported, "
                      f"{time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)

            fc.check_corpus(corpus, tmp / "corpus", up_every=a.up_every,
                            report_every=a.report_every, bound_s=a.bound, progress=progress,
                            totals=totals)
            print(file=sys.stderr)
            figures["corpus"] = {
                "captures": totals.captures, "command_runs": totals.runs,
                "tracebacks": totals.tracebacks, "hangs": totals.hangs,
                "bad_exits": totals.bad_exits,
                "injected_implausible_stamps": totals.injected_implausible,
                "reported_implausible_stamps": totals.reported_implausible,
                "wall_s": round(time.perf_counter() - started, 1),
                "seconds_by_command": {k: round(v, 1)
                                       for k, v in totals.seconds_by_command.items()},
                "max_s_by_command": {k: round(v, 2) for k, v in totals.max_s_by_command.items()},
                "failures": totals.failures[:50],
            }
            print(json.dumps(figures["corpus"], indent=2))
    if a.json is not None:
        a.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
