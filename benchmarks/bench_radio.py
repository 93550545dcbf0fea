"""Bytes on the radio for every rule, and each rule on a 250 kbit/s shared channel.

    .venv/bin/python benchmarks/bench_radio.py                  # both tables, 20 runs
    .venv/bin/python benchmarks/bench_radio.py --runs 200 --sizes 8 16 32 64
    .venv/bin/python benchmarks/bench_radio.py --bytes-only     # the bytes table alone

The bytes table: every shipped rule (`FUSION_RULES`) flies `--scenario` (default
nominal.toml) with fleet.uavs = N on radius 4N m (as bench_scale) behind an ideal radio
(`[radio] capacity_bps = 1e10` per link: nothing dropped, every message counted) for `--bytes-s`
seconds; columns: the bytes of the frames each follower sends per step (rounds and final,
from the wire layout: `fleettrack.mavlink.wiresize`), over the last half of the run (a
relay message grows until its window is full), and the same per second.

The channel table: N = 8 at 10 Hz on a 250 kbit/s channel shared by the whole fleet
(`share = "fleet"`: each follower a TDM eighth) and by each follower's neighbourhood
(`share = "neighbours"`: a third on the ring), queue bounded at a step; the Monte Carlo's
ratio to centralized, NEES, and every message the radio dropped (queue) or delivered late.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from fleettrack.core.rules import FUSION_RULES  # noqa: E402
from fleettrack.evaluation.montecarlo import evaluate  # noqa: E402
from fleettrack.scenario.files import read_toml  # noqa: E402
from fleettrack.scenario.spec import parse_scenario  # noqa: E402

out = Console(width=150)

IDEAL = {"capacity_bps": 1e10, "channel": "link"}


def scenario_for(base: dict[str, Any], n: int, rule: str, radio: dict[str, Any],
                 duration_s: float | None = None) -> Any:
    data = copy.deepcopy(base)
    fleet = data.setdefault("fleet", {})
    fleet["uavs"], fleet["radius_m"] = n, 4.0 * n
    data.setdefault("fusion", {})["rule"] = rule
    if rule in ("relay", "local"):
        data.setdefault("fdi", {})["sensor_test"] = "prediction"
    if duration_s is not None:
        data.setdefault("run", {})["duration_s"] = duration_s
        data["run"]["score_from_s"] = min(data["run"].get("score_from_s", 20.0),
                                          duration_s / 2)
    data["radio"] = radio
    return parse_scenario(data, name=f"{data.get('name', 'scenario')}-{n}-{rule}")


def bytes_table(base: dict[str, Any], sizes: list[int], duration_s: float, runs: int) -> None:
    table = Table(title=f"bytes per follower (ideal radio, {duration_s:g} s, last half)")
    for col in ("rule", "N", "B/step", "kB/s", "kbit/s", "fleet Mbit/s", "s"):
        table.add_column(col, justify="right")
    for rule in FUSION_RULES:
        for n in sizes:
            started = time.perf_counter()
            full = scenario_for(base, n, rule, IDEAL, duration_s)
            half = scenario_for(base, n, rule, IDEAL, duration_s / 2)
            a = evaluate(full, runs, 1)["radio"]
            b = evaluate(half, runs, 1)["radio"]
            steps = full.steps - half.steps  # the last half: the difference of the two
            per_step = (a["bytes_per_follower_per_step"] * full.steps
                        - b["bytes_per_follower_per_step"] * half.steps) / steps
            per_s = per_step / full.dt_s
            table.add_row(rule, str(n), f"{per_step:.0f}", f"{per_s / 1e3:.2f}",
                          f"{per_s * 8 / 1e3:.1f}", f"{per_s * 8 * n / 1e6:.2f}",
                          f"{time.perf_counter() - started:.1f}")
    out.print(table)


def channel_table(base: dict[str, Any], runs: int) -> None:
    table = Table(title=f"N = 8, 10 Hz, 250 kbit/s shared channel ({runs} runs)")
    for col in ("rule", "share", "x central", "NEES", "msgs", "queue", "late", "lost",
                "kB/s offered", "s"):
        table.add_column(col, justify="right")
    for share in ("fleet", "neighbours"):
        for rule in FUSION_RULES:
            started = time.perf_counter()
            sc = scenario_for(base, 8, rule, {"capacity_bps": 250_000, "share": share})
            s = evaluate(sc, runs, 1)
            r = s["radio"]
            table.add_row(rule, share, f"{s['mean']['ratio_to_centralized']:.3f}",
                          f"{s['mean']['nees']:.2f}", str(r["messages"]),
                          str(r["queue_drops"]), str(r["late"]), str(r["link_lost"]),
                          f"{r['bytes_per_s_per_follower']['mean'] / 1e3:.2f}",
                          f"{time.perf_counter() - started:.1f}")
    out.print(table)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "nominal.toml"))
    ap.add_argument("--runs", type=int, default=20, help="Monte Carlo runs (default 20)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[8, 16, 32, 64])
    ap.add_argument("--bytes-s", type=float, default=20.0,
                    help="seconds flown for the bytes table (default 20)")
    ap.add_argument("--bytes-runs", type=int, default=2,
                    help="runs for the bytes table (default 2)")
    ap.add_argument("--bytes-only", action="store_true")
    args = ap.parse_args()
    base = read_toml(Path(args.scenario), "scenario", ValueError)
    bytes_table(base, args.sizes, args.bytes_s, args.bytes_runs)
    if not args.bytes_only:
        channel_table(base, args.runs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
