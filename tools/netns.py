"""`fleettrack netns list|cleanup`: the network namespaces of `fleettrack up --netns` runs.

Each run's namespaces share a prefix ``ft<pid>x<hex>`` (the launcher's pid). `list`
shows every run's prefix, how many namespaces it holds and whether its launcher still
runs; `cleanup PREFIX ...` kills the processes inside those namespaces and deletes
them (their veths, bridge, iptables rules and qdiscs go with them), `cleanup --stale`
does so for every run whose launcher is gone. Root only, like the runs themselves.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=("list", "cleanup"),
                        help="list the runs' namespaces, or remove them")
    parser.add_argument("prefix", nargs="*", metavar="PREFIX",
                        help="cleanup: the runs to remove (ft<pid>x<hex>, from `list` or the "
                        "run's start line)")
    parser.add_argument("--stale", action="store_true",
                        help="cleanup: every run whose launcher is gone")


def run(args: argparse.Namespace) -> int:
    from fleettrack import netns

    from . import console

    why = netns.unavailable()
    if why is not None:
        console.error(why)
        return 2
    if args.action == "list":
        if args.prefix or args.stale:
            console.error("list takes no PREFIX or --stale")
            return 2
        runs: dict[str, int] = {}
        for name in netns.namespaces():
            prefix = name.rpartition("-")[0]
            if netns.is_prefix(prefix):
                runs[prefix] = runs.get(prefix, 0) + 1
        stale = set(netns.stale_prefixes([f"{p}-x" for p in runs]))
        for prefix, count in sorted(runs.items()):
            console.note(f"{prefix}  {count} namespaces  "
                  f"{'stale (launcher gone)' if prefix in stale else 'running'}")
        if not runs:
            console.note("no fleettrack namespaces")
        return 0
    if bool(args.prefix) == args.stale:
        console.error("cleanup takes PREFIX ... or --stale (one of them)")
        return 2
    bad = [p for p in args.prefix if not netns.is_prefix(p)]
    if bad:
        console.error(f"{bad[0]!r} is not a run's prefix (ft<pid>x<hex>; see "
                      "`fleettrack netns list`)")
        return 2
    gone = netns.cleanup_stale() if args.stale else [
        ns for p in args.prefix for ns in netns.cleanup(p)]
    console.note(f"removed {len(gone)} namespaces" + (f": {', '.join(gone)}" if gone else ""))
    return 0
