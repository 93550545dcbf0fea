"""`fleettrack report RUN.tlog|RUN_DIR`: the paper's figures and an HTML page for one run."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", metavar="RUN", help="the run's tlog or its run directory")
    parser.add_argument("--out", metavar="DIR",
                        help="where to write the PNGs and report.html (default RUN_DIR/report)")


def run(args: argparse.Namespace) -> int:
    import time

    from fleettrack.evaluation.runlog import RunLogError
    from fleettrack.report import make_report

    from . import console

    p = Path(args.run)
    tlog = p / "run.tlog" if p.is_dir() else p
    if not tlog.exists():
        console.error(f"{tlog}: no such file")
        return 2
    started = time.perf_counter()
    from fleettrack.tlog.reader import check_one_run

    try:
        check_one_run(tlog, command="report")  # not a tlog, or several runs: say so
        report = make_report(tlog, args.out)
    except (RunLogError, ValueError) as exc:
        console.error(str(exc))
        return 2
    for path in report.figures.values():
        console.note(f"wrote {path}")
    console.note(f"wrote {report.html}  ({time.perf_counter() - started:.1f} s)")
    return 0
