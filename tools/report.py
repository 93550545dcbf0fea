"""`fleettrack report RUN.tlog|RUN_DIR|STUDY.json|STUDY.csv`: the paper's figures and an HTML
page for one run, the ratio-against-N figure of a scale study, or the accuracy-against-bytes
figure and table of a radio-budget sweep (its results.csv)."""

from __future__ import annotations

import argparse
from pathlib import Path

STUDY_SUFFIXES = (".json", ".csv")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", metavar="RUN",
                        help="the run's tlog or its run directory; or a scale study (.json or "
                             ".csv from benchmarks/bench_scale.py --out): the figure of the "
                             "decentralized/centralized ratio against N, with the bound; or a "
                             "sweep's results.csv of a scenario with [radio]: accuracy "
                             "against bytes/s per follower, one panel per N")
    parser.add_argument("--out", metavar="DIR",
                        help="where to write the PNGs and report.html (default RUN_DIR/report; "
                             "for a study, STUDY-report/ beside it)")


def run(args: argparse.Namespace) -> int:
    import time

    from fleettrack.evaluation.runlog import RunLogError
    from fleettrack.report import make_report

    from . import console

    p = Path(args.run)
    if p.suffix.lower() in STUDY_SUFFIXES and not p.is_dir():
        return study(p, args.out)
    tlog = p / "run.tlog" if p.is_dir() else p
    if not tlog.exists():
        console.error(f"{tlog}: no such file")
        return 2
    started = time.perf_counter()
    from fleettrack.tlog.runs import check_one_run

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


def study(path: Path, out: str | None) -> int:
    from fleettrack.report.budget import BudgetStudyError, budget_report, is_budget_table
    from fleettrack.report.study import StudyError, study_report

    from . import console

    if not path.exists():
        console.error(f"{path}: no such file")
        return 2
    try:
        if path.suffix.lower() == ".csv" and is_budget_table(path):
            figures = budget_report(path, out)
        else:
            figures = study_report(path, out)
    except (StudyError, BudgetStudyError) as exc:
        console.error(str(exc))
        return 2
    for written in figures.values():
        console.note(f"wrote {written}")
    return 0
