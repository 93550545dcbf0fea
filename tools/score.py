"""`fleettrack score TLOG`: score a run from its tlog alone."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("tlog", metavar="TLOG", help="the run's tlog (or its run directory)")
    parser.add_argument("--json", metavar="PATH", help="write the figures as JSON here")
    parser.add_argument("--scenario", metavar="FILE",
                        help="score against this scenario instead of the one recorded in the tlog")


def resolve_tlog(path: str) -> Path:
    p = Path(path)
    return p / "run.tlog" if p.is_dir() else p


def run(args: argparse.Namespace) -> int:
    from fleettrack.evaluation.mtrun import recorded_scenario
    from fleettrack.evaluation.runlog import RunLogError, load_run, score_run
    from fleettrack.scenario import ScenarioError, load_scenario

    from . import console

    path = resolve_tlog(args.tlog)
    if not path.exists():
        console.error(f"{path}: no such file")
        return 2
    from fleettrack.tlog.runs import check_one_run

    try:
        check_one_run(path, command="score")  # not a tlog, or several runs: say so
        scenario = load_scenario(args.scenario) if args.scenario else None
        if (scenario or recorded_scenario(path)).targets is not None:
            return _many_targets(path, scenario, args)
        run = load_run(path, scenario)
        summary = score_run(run)  # `tracking` included: error against the target itself
    except (RunLogError, ValueError, ScenarioError) as exc:
        console.error(str(exc))
        return 2
    console.print_summary(summary)
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
        console.note(f"wrote {args.json}")
    return 0


def _many_targets(path: Path, scenario: object, args: argparse.Namespace) -> int:
    """A `[targets]` run: GOSPA and its parts, id switches and agreement per follower."""
    from fleettrack.evaluation.mtrun import load_targets_run, score_targets_run

    from . import console

    summary = score_targets_run(load_targets_run(path, scenario))  # type: ignore[arg-type]
    console.print_targets_run(summary)
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
        console.note(f"wrote {args.json}")
    return 0
