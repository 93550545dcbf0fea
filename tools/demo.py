"""`fleettrack demo` (what `make demo` runs): the paper scenario flown by the real fleet."""

from __future__ import annotations

import argparse
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--speed", type=float, default=10.0, help="speed factor (default 10)")
    parser.add_argument("--out", default="runs/demo", metavar="DIR",
                        help="run directory (default runs/demo)")


def run(args: argparse.Namespace) -> int:
    from fleettrack.cli import main

    from . import console

    scenario = ROOT / "scenarios" / "paper.toml"
    console.note("demo: eight companions and the ground/target simulator fly paper.toml "
                 "(CN 3-4 and LOC on UAV-5 from 20 s) over MAVLink/UDP on loopback")
    code = main(["up", "--scenario", str(scenario), "--speed", str(args.speed),
                 "--out", args.out])
    if code != 0:
        return code
    return main(["report", args.out, "--out", str(Path(args.out) / "report")])
