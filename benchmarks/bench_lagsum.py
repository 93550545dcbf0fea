"""lagsum against the delayed-information bound, relay and icf: the Monte Carlo's ratio to
the bound, NEES and the bytes each follower sends per step, at N = 8, 16, 32 and 64 on the
ring and ring-k (k = 2), and how long the Monte Carlo took.

    .venv/bin/python benchmarks/bench_lagsum.py                     # 200 runs, three rules
    .venv/bin/python benchmarks/bench_lagsum.py --runs 50 --sizes 64 --rules lagsum
    .venv/bin/python benchmarks/bench_lagsum.py --rules lagsum --lags 4    # capped window

The fleet flies `--scenario` (default nominal.toml) with fleet.uavs = N, radius 4N m, and
the scenario's rounds (`--lags L`: lagsum's window capped at L steps, `fusion.lags`;
the bound column is then still the uncapped bound). Columns: bound x (the bound over the
centralized filter), MC x (the Monte Carlo's fleet-mean ratio), MC/bound, NEES (goal
0.7-1.3), B/step (wire bytes a follower sends per step in steady state, from the layouts:
its round messages and its FLEET_ESTIMATE final), x icf (those bytes over icf's), cpu s
and wall s (the Monte Carlo's process CPU time and wall time: the machine may be shared,
CPU time is the steadier).

Bytes per step from the wire layouts (MAVLink 2, unsigned, trailing zeros dropped):
  - icf: rounds + 1 FLEET_ESTIMATE frames;
  - relay: rounds FLEET_RELAY messages of the steady-state window (follower i knows j's
    observations of the D - delay_ij + 1 newest steps) and the final;
  - lagsum: rounds FLEET_LAGSUM messages of D + 1 entries (L + 1 when capped) in the
    graph's data layout (`lagsum_wire.entries_bytes`, `graph_layout`) and the final.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_scale import scenario_for  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from fleettrack.evaluation.bound import delayed_information_bound, delays  # noqa: E402
from fleettrack.evaluation.montecarlo import evaluate  # noqa: E402
from fleettrack.mavlink import framing  # noqa: E402
from fleettrack.rules.lagsum import wire as lagsum_wire  # noqa: E402
from fleettrack.rules.lagsum.core import window  # noqa: E402
from fleettrack.rules.relay.core import max_delay  # noqa: E402
from fleettrack.scenario import ScenarioError  # noqa: E402
from fleettrack.scenario.files import read_toml  # noqa: E402

out = Console(width=150)
ESTIMATE_BYTES = framing.LAYOUTS[framing.MSG_FLEET_ESTIMATE].size + lagsum_wire.FRAME_OVERHEAD


def frame_bytes(payloads: list[bytes]) -> int:
    return sum(lagsum_wire.FRAME_OVERHEAD + len(p.rstrip(b"\x00") or p[:1]) for p in payloads)


def bytes_per_step(rule: str, sc: Any) -> int:
    """Steady-state wire bytes one follower (UAV-1) sends per step."""
    rounds = sc.fusion.rounds
    hops = sc.graph.hops()
    D = max_delay(hops, rounds)
    if rule == "icf":
        return (rounds + 1) * ESTIMATE_BYTES
    if rule == "lagsum":
        W = window(hops, rounds, sc.fusion.lags)
        return rounds * lagsum_wire.entries_bytes(
            W + 1, layout=lagsum_wire.graph_layout(hops)) + ESTIMATE_BYTES
    if rule == "relay":
        lag = delays(hops, rounds)[0]
        records = [(d, j + 1, 1.0, 1.0, 9.0, 9.0) for j in range(sc.n_uavs)
                   for d in range(0, D - int(lag[j]) + 1)]
        known = bytes([int(v) for v in lag])
        return rounds * frame_bytes(framing.relay_payloads(1, 1, 0, known, records)) + \
            ESTIMATE_BYTES
    raise ValueError(f"no byte model for rule {rule!r}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "nominal.toml"))
    ap.add_argument("--sizes", type=int, nargs="+", default=[8, 16, 32, 64])
    ap.add_argument("--rules", nargs="+", default=["lagsum", "relay", "icf"])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--lags", type=int, default=0,
                    help="lagsum's window cap (fusion.lags; default 0: none)")
    args = ap.parse_args()
    base = read_toml(Path(args.scenario), "scenario file", ScenarioError)
    bases = {rule: base for rule in args.rules}
    if args.lags and "lagsum" in bases:
        capped = dict(base)
        capped["fusion"] = {**base.get("fusion", {}), "lags": args.lags}
        bases["lagsum"] = capped
    table = Table(title=f"{Path(args.scenario).stem}: lagsum against the delayed-information "
                  f"bound ({args.runs} runs, seed {args.seed})")
    for col in ("topology", "N", "rule", "D", "bound x", "MC x", "MC/bound", "NEES",
                "B/step", "x icf", "cpu s", "wall s"):
        table.add_column(col, justify="left" if col in ("topology", "rule") else "right")
    for topology in (("ring", 1), ("ring-k", 2)):
        name = "ring" if topology[0] == "ring" else "ring-k (k=2)"
        for n in args.sizes:
            icf_bytes = bytes_per_step("icf", scenario_for(base, n, "icf", topology))
            for rule in args.rules:
                sc = scenario_for(bases[rule], n, rule, topology)
                b = delayed_information_bound(sc.graph, sc.fusion.rounds,
                                              sc.model(), sc.dt_s, sc.sensor.sigma_m**2)
                cpu0, wall0 = time.process_time(), time.perf_counter()
                mc = evaluate(sc, args.runs, args.seed)
                cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
                ratio = mc["mean"]["ratio_to_centralized"]
                nbytes = bytes_per_step(rule, sc)
                D = max_delay(sc.graph.hops(), sc.fusion.rounds)
                if rule == "lagsum" and sc.fusion.lags:
                    rule = f"lagsum L={sc.fusion.lags}"
                table.add_row(name, str(n), rule, str(D),
                              f"{b.mean_ratio:.3f}", f"{ratio:.3f}",
                              f"{ratio / b.mean_ratio:.4f}", f"{mc['mean']['nees']:.3f}",
                              str(nbytes), f"{nbytes / icf_bytes:.2f}", f"{cpu:.1f}",
                              f"{wall:.1f}")
                out.print(f"{name} N={n} {rule}: {ratio:.4f} x centralized, "
                          f"{ratio / b.mean_ratio:.4f} x bound, NEES {mc['mean']['nees']:.3f}, "
                          f"{nbytes} B/step, {cpu:.1f} s cpu", highlight=False)
    out.print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
