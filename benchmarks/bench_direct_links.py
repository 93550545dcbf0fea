"""Hub links against direct links: the same scenario and seed flown both ways.

Flies the real fleet (8 companions + the simulator, lockstep, loopback) once with
`links="hub"` and once with `links="direct"`, scores each run from its tlog and prints
the fleet's and each follower's RMSE, what the simulator forwarded, the rounds a timer
ended, and each follower's bytes per second sent (to its neighbours, to the ground,
counted by the companion's links; per simulated second).

    .venv/bin/python benchmarks/bench_direct_links.py [--scenario FILE] [--duration S]
        [--rule RULE] [--keep-cn] [--json PATH]

By default the scenario's CN faults are left out (a hub cuts those links; on direct
links the network would) and its LOC kept.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _scenario(src: Path, rule: str | None, keep_cn: bool, out: Path) -> Path:
    import tomllib

    doc = tomllib.loads(src.read_text())
    text = src.read_text()
    if not keep_cn:
        for f in doc.get("faults", []):
            if f["type"] == "cn":
                block = (f'[[faults]]\ntype = "cn"\nuavs = [{f["uavs"][0]}, {f["uavs"][1]}]\n'
                         f'start_s = {f["start_s"]}\n')
                text = text.replace(block, "")
    if rule is not None:
        text = text.replace(f'rule = "{doc["fusion"]["rule"]}"', f'rule = "{rule}"')
    path = out / "scenario.toml"
    path.write_text(text)
    return path


def fly(scenario: Path, out: Path, links: str, duration_s: float) -> dict:
    from tests.fleet_helpers import fleet_spec, fly_to_the_end, record_and_score

    sim = fly_to_the_end(fleet_spec(out, scenario=scenario, duration_s=duration_s,
                                    links=links), timeout_s=600.0)
    _, score = record_and_score(out)
    per: dict[int, dict] = {}
    cut = sim["barrier_timeouts"]
    for u in score["uavs"]:
        c = json.loads((out / f"uav{u['id']}-stats.json").read_text())["counters"]
        cut += c.get("rounds_timed_out", 0) + c.get("rounds_cut", 0)
        per[u["id"]] = {"rmse_m": u["rmse_estimate_m"],
                        "neighbour_Bps": c.get("neighbour_bytes", 0) / duration_s,
                        "ground_Bps": c.get("ground_bytes", 0) / duration_s}
    return {"links": links, "fleet_rmse_m": score["mean"]["rmse_estimate_m"],
            "forwarded": sim["forwarded"], "rounds_cut": cut, "uavs": per,
            "wall_s": sim["wall_s"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--duration", type=float, default=60.0, metavar="S")
    ap.add_argument("--rule", default=None, help="fusion rule instead of the scenario's")
    ap.add_argument("--keep-cn", action="store_true", help="keep the scenario's CN faults")
    ap.add_argument("--json", default=None, metavar="PATH")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        sc = _scenario(Path(args.scenario), args.rule, args.keep_cn, Path(tmp))
        runs = [fly(sc, Path(tmp) / links, links, args.duration) for links in ("hub", "direct")]
    hub, direct = runs
    print(f"{Path(args.scenario).name}, {args.duration:g} s, rule "
          f"{args.rule or 'the scenario’s'}")
    for r in runs:
        print(f"  {r['links']:6s}: fleet RMSE {r['fleet_rmse_m']:.4f} m, forwarded "
              f"{r['forwarded']}, rounds cut by a timer {r['rounds_cut']}, "
              f"wall {r['wall_s']:.1f} s")
    print(f"  direct/hub fleet RMSE {direct['fleet_rmse_m'] / hub['fleet_rmse_m']:.4f}")
    print("  uav  hub RMSE  direct RMSE  ratio   direct B/s to neighbours  to ground  "
          "(hub: B/s to the hub)")
    for i, h in hub["uavs"].items():
        d = direct["uavs"][i]
        print(f"  {i:3d}  {h['rmse_m']:.4f}    {d['rmse_m']:.4f}       "
              f"{d['rmse_m'] / h['rmse_m']:.4f}  {d['neighbour_Bps']:10.0f}"
              f"                {d['ground_Bps']:7.0f}    ({h['ground_Bps']:.0f})")
    if args.json:
        Path(args.json).write_text(json.dumps(runs, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
