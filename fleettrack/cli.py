"""The `fleettrack` command: one entry point, one subcommand per tool.

Each tool lives in its own module under `tools/` and exposes
`add_arguments(parser)` and `run(args) -> int`; modules are imported lazily
so that `fleettrack --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

# subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "montecarlo": ("tools.montecarlo", "evaluate a scenario offline over N seeded runs"),
    "up": ("tools.up", "start the nine-process fleet on loopback and score the run"),
    "score": ("tools.score", "score a run from its tlog alone"),
    "tlog": ("tools.tlog_info", "inspect a tlog capture (fleettrack tlog info FILE)"),
    "replay": ("tools.replay", "play a tlog capture over UDP at its recorded timing"),
    "rerun": ("tools.rerun", "feed a recorded run back through the core and diff"),
    "report": ("tools.report", "render the paper's figures from a run"),
    "inject": ("tools.inject", "send a live fault command to a running fleet"),
    "watch": ("tools.watch", "live terminal dashboard of a running fleet"),
    "web": ("tools.web", "live view of a running fleet (or a replayed tlog) in a browser"),
    "keygen": ("tools.keygen", "write a new MAVLink 2 signing key file for a fleet"),
    "demo": ("tools.demo", "the main job: run paper.toml and print the summary"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fleettrack",
        description="Decentralized, fault-tolerant target tracking for UAV fleets over MAVLink.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            continue
        cmd = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(cmd)
        cmd.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
