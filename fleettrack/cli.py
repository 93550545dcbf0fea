"""The `fleettrack` command: one entry point, one subcommand per tool.

The library names no command module: an installed distribution registers a table
of commands under the ``fleettrack.commands`` entry-point group, ``{name: (module,
one-line help)}`` (the repository's `tools/`, installed as `fleettrack_tools`, is
one). Each command module exposes `add_arguments(parser)` and `run(args) -> int`,
and only the chosen one is imported, so that `fleettrack --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Mapping, Sequence
from importlib.metadata import entry_points

COMMAND_GROUP = "fleettrack.commands"


def commands() -> dict[str, tuple[str, str]]:
    """Every registered subcommand: name -> (module to import, one-line help)."""
    out: dict[str, tuple[str, str]] = {}
    for ep in sorted(entry_points(group=COMMAND_GROUP), key=lambda e: e.name):
        table: Mapping[str, tuple[str, str]] = ep.load()
        for name, entry in table.items():
            out.setdefault(name, entry)
    return out


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """The parser; only the subcommand named in `argv` (if any) has its module imported,
    so that `fleettrack --help` and every command pay for nothing but what they use."""
    parser = argparse.ArgumentParser(
        prog="fleettrack",
        description="Decentralized, fault-tolerant target tracking for UAV fleets over MAVLink.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = next((a for a in argv if not a.startswith("-")), None)
    table = commands()
    if not table:
        parser.epilog = (f"no subcommands are installed (entry-point group {COMMAND_GROUP!r}): "
                         "install the project, e.g. `pip install -e .` in its checkout")
    for name, (module_name, help_text) in table.items():
        cmd = sub.add_parser(name, help=help_text, description=help_text)
        if name != chosen:
            continue
        module = importlib.import_module(module_name)
        module.add_arguments(cmd)
        cmd.set_defaults(handler=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    handler = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 2
    try:
        return int(handler(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
