"""`fleettrack montecarlo`: evaluate a scenario offline over N seeded runs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, metavar="FILE", help="scenario TOML file")
    parser.add_argument("--runs", type=int, default=200, help="number of runs (default 200)")
    parser.add_argument("--seed", type=int, default=1, help="master seed (default 1)")
    parser.add_argument("--json", metavar="PATH", help="write the full figures as JSON here")
    parser.add_argument("--target-from", metavar="TLOG",
                        help="use a real capture's position stream as the target's truth")
    parser.add_argument("--target-sysid", type=int, default=None,
                        help="system id of the position stream in --target-from")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from fleettrack.evaluation.montecarlo import evaluate
    from fleettrack.scenario import ScenarioError, load_scenario

    from . import console

    if args.runs < 1:
        console.error("--runs must be at least 1")
        return 2
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        console.error(str(exc))
        return 2
    truth = None
    if args.target_from:
        from fleettrack.targets import truth_from_tlog

        try:
            truth = truth_from_tlog(args.target_from, scenario, args.target_sysid)
        except ValueError as exc:  # no usable position stream: the message names the file
            console.error(str(exc))
            return 2
    with console.progress(f"montecarlo {scenario.name}", quiet=args.quiet) as bar:
        summary = evaluate(scenario, args.runs, args.seed, progress=bar.update, truth=truth)
    console.print_summary(summary)
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
        console.note(f"wrote {args.json}")
    return 0
