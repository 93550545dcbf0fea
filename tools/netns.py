"""`fleettrack netns ...`: the network namespaces of `fleettrack up --netns` runs.

Each run's namespaces share a prefix ``ft<pid>x<hex>`` (the launcher's pid, printed at
its start). `list` shows every run's prefix, how many namespaces it holds and whether
its launcher still runs; `cut`, `restore`, `loss` and `rate` make a running fleet's
faults as network events (docs/netns.md); `cleanup PREFIX ...` kills the processes
inside a run's namespaces and deletes them (their veths, bridge, iptables rules and
qdiscs go with them), `cleanup --stale` every run whose launcher is gone. Root only.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    sub.add_parser("list", help="every run's prefix, its namespaces, running or stale")
    for name, what in (("cut", "follower I off the air (its veth down), or the link I-J"),
                       ("restore", "undo `cut` of I (or of I-J)")):
        p = sub.add_parser(name, help=what)
        p.add_argument("prefix", metavar="PREFIX", help="the run (ft<pid>x<hex>)")
        p.add_argument("i", type=int, metavar="I", help="a follower")
        p.add_argument("j", type=int, nargs="?", default=None, metavar="J",
                       help="its neighbour: the one link I-J only")
    p = sub.add_parser("loss", help="random loss P on what follower I receives over the air")
    p.add_argument("prefix", metavar="PREFIX")
    p.add_argument("i", type=int, metavar="I")
    p.add_argument("p", type=float, metavar="P", help="probability in (0, 1]; 0: no loss")
    p = sub.add_parser("rate", help="limit what follower I sends into the air (tc tbf)")
    p.add_argument("prefix", metavar="PREFIX")
    p.add_argument("i", type=int, metavar="I")
    p.add_argument("rate", metavar="BIT_S", help="bits per second (>= 8000), or 'none'")
    p = sub.add_parser("cleanup", help="remove runs' namespaces and what is in them")
    p.add_argument("prefixes", nargs="*", metavar="PREFIX", help="the runs to remove")
    p.add_argument("--stale", action="store_true",
                   help="every run whose launcher is gone")


def run(args: argparse.Namespace) -> int:
    from fleettrack import netns

    from . import console

    why = netns.unavailable()
    if why is not None:
        console.error(why)
        return 2
    try:
        if args.action == "list":
            runs = netns.runs()
            stale = set(netns.stale_prefixes([f"{p}-air" for p in runs]))
            for prefix, n in sorted(runs.items()):
                console.note(f"{prefix}  {n} companions  "
                             f"{'stale (launcher gone)' if prefix in stale else 'running'}")
            if not runs:
                console.note("no fleettrack namespaces")
            return 0
        if args.action == "cleanup":
            if bool(args.prefixes) == args.stale:
                raise ValueError("cleanup takes PREFIX ... or --stale (one of them)")
            for p in args.prefixes:
                netns.check_prefix(p)
            gone = netns.cleanup_stale() if args.stale else [
                ns for p in args.prefixes for ns in netns.cleanup(p)]
            console.note(f"removed {len(gone)} namespaces"
                         + (f": {', '.join(gone)}" if gone else ""))
            return 0
        plan = netns.running_plan(args.prefix)
        if args.action in ("cut", "restore"):
            up = args.action == "restore"
            cmds = plan.link(args.i, up) if args.j is None else plan.pair(args.i, args.j,
                                                                          cut=not up)
            netns.apply(cmds, undo=up)
        elif args.action == "loss":
            netns.lift_loss(plan, args.i)
            if args.p:
                netns.apply(plan.loss(args.i, args.p, on=True))
        else:
            rate = None if args.rate.lower() == "none" else _bits(args.rate)
            netns.apply(plan.rate(args.i, rate), undo=rate is None)
    except (ValueError, netns.NetnsError) as exc:
        console.error(str(exc))
        return 2
    return 0


def _bits(text: str) -> int:
    if not text.isdigit():
        raise ValueError(f"BIT_S must be a whole number of bits per second or 'none', got "
                         f"{text!r}")
    return int(text)
