"""`fleettrack montecarlo`: evaluate a scenario offline over N seeded runs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

from .options import add_scenario_argument, scenario_path

if TYPE_CHECKING:
    from fleettrack.scenario import Scenario


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_scenario_argument(parser)
    parser.add_argument("--runs", type=int, default=200, help="number of runs (default 200)")
    parser.add_argument("--seed", type=int, default=1, help="master seed (default 1)")
    parser.add_argument("--json", metavar="PATH", help="write the full figures as JSON here")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="seconds to fly (default: the scenario's run.duration_s)")
    parser.add_argument("--target-from", metavar="TLOG",
                        help="use a real capture's position stream as the target's truth "
                             "(default: the scenario's target.from_tlog, if it has one)")
    parser.add_argument("--target-sysid", type=int, default=None,
                        help="system id of the position stream in --target-from")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from fleettrack.evaluation.batch import unsupported
    from fleettrack.evaluation.montecarlo import evaluate
    from fleettrack.runtime import small_pages
    from fleettrack.scenario import ScenarioError, load_scenario
    from fleettrack.scenario.checks import with_duration

    from . import console

    if args.runs < 1:
        console.error("--runs must be at least 1")
        return 2
    try:
        scenario = load_scenario(scenario_path(args, "montecarlo"))
    except (ScenarioError, ValueError) as exc:
        console.error(str(exc))
        return 2
    try:
        scenario = with_duration(scenario, args.duration, args.runs)
    except ScenarioError as exc:
        console.error(str(exc))
        return 2
    if scenario.targets is not None:
        return _many_targets(scenario, args)
    why = unsupported(scenario)
    if why is not None:
        console.error(why)
        return 2
    truth = None
    gaps: tuple[tuple[float, float], ...] = ()
    source = args.target_from or scenario.target.from_tlog
    if source:
        from fleettrack.targets import capture_truth

        try:
            capture = capture_truth(source, scenario, args.target_sysid
                                    or scenario.target.tlog_sysid)
        except ValueError as exc:  # no usable position stream: the message names the file
            console.error(str(exc))
            return 2
        truth, gaps = capture.truth, capture.gaps_s
        console.note(f"target path from {capture.describe(source)}")
    from fleettrack.evaluation.consistency import scale_warning

    scale = scale_warning(scenario.fusion.rule, scenario.n_uavs)
    if scale is not None:
        console.warn(scale)
    console.budget_line(scenario)
    with small_pages(), console.progress(f"montecarlo {scenario.name}",
                                         quiet=args.quiet) as bar:
        summary = evaluate(scenario, args.runs, args.seed, progress=bar.update, truth=truth,
                           truth_gaps_s=gaps)
    summary["target_from"] = source
    console.print_summary(summary)
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
        console.note(f"wrote {args.json}")
    return 0


def _many_targets(scenario: Scenario, args: argparse.Namespace) -> int:
    """A `[targets]` scenario: every follower's tracker, the centralized one and the
    fleet's (fusion.rule: "relay" relays scans, "icf" / "ci" fuse tracks), GOSPA."""
    from fleettrack.evaluation.mtfleet import check_rule, fleet_rule
    from fleettrack.evaluation.mtt import evaluate

    from . import console

    if args.target_from:
        console.error("--target-from: a scenario with a targets section draws its own "
                      "paths (leave --target-from out)")
        return 2
    try:
        check_rule(scenario.fusion.rule)
    except ValueError as exc:
        console.error(f"fusion.rule: {exc}")
        return 2
    with console.progress(f"montecarlo {scenario.name}", quiet=args.quiet) as bar:
        summary = evaluate(scenario, args.runs, args.seed, rule=fleet_rule(),
                           progress=bar.update)
    console.print_mtt_summary(summary)
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
        console.note(f"wrote {args.json}")
    return 0
