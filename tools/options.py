"""Arguments several commands share, declared once."""

from __future__ import annotations

import argparse


def add_scenario_argument(parser: argparse.ArgumentParser) -> None:
    """The scenario file, as `fleettrack CMD SCENARIO.toml` or `--scenario FILE`."""
    parser.add_argument("scenario", nargs="?", default=None, metavar="SCENARIO",
                        help="scenario TOML file (or --scenario FILE)")
    parser.add_argument("--scenario", dest="scenario_option", default=None, metavar="FILE",
                        help=argparse.SUPPRESS)


def scenario_path(args: argparse.Namespace, command: str) -> str:
    """The one scenario file given; ValueError saying what to pass otherwise."""
    given = [v for v in (args.scenario, args.scenario_option) if v is not None]
    if not given:
        raise ValueError(f"name a scenario: fleettrack {command} SCENARIO.toml "
                         "(e.g. scenarios/paper.toml)")
    if len(given) == 2 and given[0] != given[1]:
        raise ValueError(f"two scenarios given ({given[0]} and --scenario {given[1]}); "
                         "pass one")
    return given[0]
