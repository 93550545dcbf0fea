"""Memory per record of the tools that read captures, against the record's own size.

    .venv/bin/python benchmarks/bench_tlog_memory.py [--mb 44] [--run-tlog RUN.tlog]
        [--baseline REV] [--tools info,score,report,rerun]

Two captures: the real ArduSub capture (`../shared/data`) repeated to `--mb` MB (for
`tlog info`, the tool for any capture), and a fleettrack run's tlog (`--run-tlog`, or a
60 s flight of scenarios/paper.toml made here) for `score`, `report` and `rerun`, which
read runs only. Each tool runs in a process of its own, through its command module's
`run(args)`, once on the capture's first tenth (imports and caches: paid once), then
traced on the whole capture: the figure is the
tool's peak of traced allocations (Python objects and numpy buffers; a memory map of
the file is not an allocation) divided by the capture's records, beside the record's
mean size in the file. The goal is at most 10 x the record's size.

`--baseline REV` measures the same tools at another revision (a temporary git worktree)
in the same run, for a before/after table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data" / "ardusub_small.tlog"
TOOLS = ("info", "score", "report", "rerun")
GOAL = 10.0

_CHILD = r"""
import argparse, contextlib, importlib, io, json, os, sys, tracemalloc
root, tool, path, warm, out = sys.argv[1:6]
sys.path.insert(0, root)
os.chdir(root)
import numpy  # noqa
from fleettrack.tlog import reader, runs
importlib.import_module(reader.DEFAULT_DIALECT)
importlib.import_module(runs.RUN_DIALECT)
import fleettrack.evaluation.runlog  # noqa
module = importlib.import_module({"info": "tools.tlog_info", "score": "tools.score",
                                  "report": "tools.report", "rerun": "tools.rerun"}[tool])
if tool == "report":
    import matplotlib; matplotlib.use("Agg"); import matplotlib.pyplot  # noqa
    import fleettrack.report  # noqa
if tool == "rerun":
    import fleettrack.core.follower  # noqa
parser = argparse.ArgumentParser()
module.add_arguments(parser)
def args_of(p):
    return parser.parse_args({"info": ["info", p, "--json"], "score": [p],
                              "report": [p, "--out", out], "rerun": [p]}[tool])
with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
    module.run(args_of(warm))  # what is paid once (lazy imports, caches), not per record
    tracemalloc.start()
    code = module.run(args_of(path))
peak = tracemalloc.get_traced_memory()[1]
print(json.dumps({"code": code, "peak": peak}))
"""


def count_records(path: Path) -> int:
    sys.path.insert(0, str(REPO))
    from fleettrack.mavlink import framing
    from fleettrack.tlog.reader import TlogCounters, iter_tlog

    counters = TlogCounters()
    for _ in iter_tlog(path, dialect=framing.DIALECT_MODULE, counters=counters):
        pass
    return counters.records


def repeated_capture(mb: float, out: Path) -> Path:
    """The real capture's records, its whole file repeated to `mb` MB (times shifted on, so
    the copies follow each other as one longer capture would)."""
    data = DATA.read_bytes()
    sys.path.insert(0, str(REPO))
    from fleettrack.tlog.reader import read_tlog

    recs = read_tlog(data).records
    span_us = recs[-1].t_us - recs[0].t_us + 1_000_000
    target = int(mb * 2**20)
    with out.open("wb") as fh:
        written = k = 0
        while written < target:
            for r in recs:
                chunk = (r.t_us + k * span_us).to_bytes(8, "big") + r.raw
                fh.write(chunk)
                written += len(chunk)
            k += 1
    return out


def fly(out: Path) -> Path:
    subprocess.run([sys.executable, "-m", "fleettrack", "up", "scenarios/paper.toml",
                    "--duration", "60", "--speed", "20", "--mqtt", "none", "--gcs", "none",
                    "--out", str(out), "--quiet"], cwd=REPO, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return out / "run.tlog"


def prefix(path: Path, share: float, out: Path) -> Path:
    """The first `share` of a capture's records (a run cut short is still a run): the warm-up
    that pays the tools' one-off costs before the measured read."""
    sys.path.insert(0, str(REPO))
    from fleettrack.mavlink import framing

    data = path.read_bytes()
    recs = framing.scan_tlog(data).records
    end = recs[max(1, int(len(recs) * share)) - 1][1]
    out.write_bytes(data[:end])
    return out


def measure(root: Path, tool: str, path: Path, warm: Path, scratch: Path) -> dict:
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(root), tool, str(path),
                           str(warm), str(scratch / f"report-{tool}")],
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{tool} at {root}: {proc.stderr.strip().splitlines()[-1:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mb", type=float, default=44.0,
                        help="size of the repeated real capture (default 44 MB)")
    parser.add_argument("--run-tlog", type=Path, default=None,
                        help="a fleettrack run's tlog (default: fly 60 s of paper.toml)")
    parser.add_argument("--baseline", default=None, metavar="REV",
                        help="also measure this revision (a temporary git worktree)")
    parser.add_argument("--tools", default=",".join(TOOLS))
    args = parser.parse_args()
    tools = [t for t in args.tools.split(",") if t]
    with tempfile.TemporaryDirectory(prefix="bench-tlog-mem-") as tmp:
        scratch = Path(tmp)
        captures = {}
        if "info" in tools:
            captures["info"] = repeated_capture(args.mb, scratch / "capture.tlog")
        if set(tools) - {"info"}:
            run_tlog = args.run_tlog or fly(scratch / "run")
            for t in set(tools) - {"info"}:
                captures[t] = run_tlog
        sizes = {p: (p.stat().st_size, count_records(p)) for p in set(captures.values())}
        warms = {p: prefix(p, 0.1, scratch / f"warm-{k}.tlog")
                 for k, p in enumerate(set(captures.values()))}
        roots = {"now": REPO}
        if args.baseline:
            base = scratch / "baseline"
            subprocess.run(["git", "worktree", "add", "--detach", "-q", str(base),
                            args.baseline], cwd=REPO, check=True)
            roots = {f"at {args.baseline}": base, "now": REPO}
        try:
            print(f"{'tool':<8} {'capture':>10} {'records':>9} {'B/record':>9}  "
                  + "  ".join(f"{label + ' B/rec':>16} {'x size':>7}" for label in roots))
            for tool in tools:
                path = captures[tool]
                size, records = sizes[path]
                rec_b = size / records
                cols = []
                for _label, root in roots.items():
                    m = measure(root, tool, path, warms[path], scratch)
                    per = m["peak"] / records
                    cols.append(f"{per:>16,.0f} {per / rec_b:>6.1f}x")
                print(f"{tool:<8} {size / 2**20:>8.1f}MB {records:>9,} {rec_b:>9.1f}  "
                      + "  ".join(cols), flush=True)
            print(f"goal: at most {GOAL:g} x the record's size")
        finally:
            if args.baseline:
                subprocess.run(["git", "worktree", "remove", "--force", str(scratch / "baseline")],
                               cwd=REPO, check=False)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    sys.exit(main())
