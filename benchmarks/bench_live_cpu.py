"""CPU per simulated step of a live fleet, per process kind: this tree against a baseline.

    .venv/bin/python benchmarks/bench_live_cpu.py                       # vs main, nominal-16
    .venv/bin/python benchmarks/bench_live_cpu.py --baseline HEAD~3 --repeat 4 --mqtt none
    .venv/bin/python benchmarks/bench_live_cpu.py --scenario scenarios/relay-16.toml \
        --baseline-scenario scenarios/nominal-16.toml     # relay vs ICF, this tree
    .venv/bin/python benchmarks/bench_live_cpu.py --new HEAD                # a commit, not the tree

Wall speed on a shared machine says little about a change: it moves with the other
work on the cores. CPU seconds per step move much less, so this flies `fleettrack up`
(`--speed` 10, the embedded broker unless `--mqtt none`, `--gcs none`) from this tree
and from the baseline revision (`git archive` into a temporary directory), alternately,
`--repeat` times each. The simulator and each companion count their own CPU from their first step
to their exit (`cpu_flying_s` in their stats files), divided here by the steps run; the
broker's and `up`'s are read from /proc while the simulator runs (from its log's end and
sim-stats.json's wall time; sampled by this process, which a busy machine may starve:
approximate). Printed per kind (simulator, companion, broker, `up` itself): ms per step
per process and for all of that kind, the median over the flights, and new/old; and the
context switches per step of a simulator and a companion (their wake-ups, roughly).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
KINDS = ("sim", "companion", "broker", "up")


def _children(pid: int) -> list[int]:
    out: list[int] = []
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                out += [int(x) for x in f.read().split()]
    except OSError:
        pass
    return out


def _tree(pid: int) -> list[int]:
    todo, seen = [pid], []
    while todo:
        p = todo.pop()
        seen.append(p)
        todo += _children(p)
    return seen


def _cpu(pid: int) -> tuple[float, float]:
    """(user, system) CPU seconds of process `pid` so far."""
    with open(f"/proc/{pid}/stat") as f:
        text = f.read()
    fields = text[text.rindex(")") + 2:].split()
    return int(fields[11]) * TICK_S, int(fields[12]) * TICK_S


def _kind(pid: int) -> str | None:
    try:
        with open(f"/proc/{pid}/cmdline") as f:
            args = f.read().split("\0")
    except OSError:
        return None
    if "companion" in args:
        return "companion"
    if "sim" in args:
        return "sim"
    if any(a.endswith("telemetry.broker") for a in args):
        return "broker"
    if "fleettrack" in args and "up" in args:
        return "up"  # also a child between fork and exec: its later kind wins
    return None


def fly(tree: Path, scenario: str, speed: float, duration: float, mqtt: str | None,
        out: Path) -> dict:
    cmd = [sys.executable, "-m", "fleettrack", "up", "--scenario", scenario, "--speed",
           str(speed), "--duration", str(duration), "--out", str(out), "--gcs", "none",
           "--quiet"]
    if mqtt is not None:
        cmd += ["--mqtt", mqtt]
    env = dict(os.environ, PYTHONPATH=str(tree))
    proc = subprocess.Popen(cmd, cwd=tree, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    kinds: dict[int, str] = {}
    samples: dict[int, list[tuple[float, float, float]]] = {}
    while proc.poll() is None:
        now = time.time()
        for pid in _tree(proc.pid):
            try:
                user, system = _cpu(pid)
            except (OSError, ValueError, IndexError):
                continue
            k = _kind(pid)
            if k is not None and kinds.get(pid) in (None, "up"):
                kinds[pid] = k
            samples.setdefault(pid, []).append((now, user, system))
        time.sleep(0.1)
    if proc.returncode != 0:
        raise RuntimeError(f"fleettrack up failed ({proc.returncode}); see {out}")
    sim = json.loads((out / "sim-stats.json").read_text())
    end = [line for line in (out / "sim.log").read_text().splitlines() if "run over" in line][-1]
    t_end = dt.datetime.strptime(end[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()
    t0, t1 = t_end - sim["wall_s"] + 0.2, t_end - 0.2
    steps_per_s = sim["steps_run"] / sim["wall_s"]
    per_kind: dict[str, list[float]] = {k: [] for k in KINDS}
    # the simulator and the companions count their own CPU from their first step on
    steps_run = sim["steps_run"]
    per_kind["sim"].append(sim["cpu_flying_s"] / steps_run * 1e3)
    switches = {"sim": [sim.get("context_switches_flying", 0) / steps_run], "companion": []}
    datagrams: dict[str, list[float]] = {"in": [], "out": []}
    for path in sorted(out.glob("uav*-stats.json")):
        comp = json.loads(path.read_text())
        per_kind["companion"].append(comp["cpu_flying_s"] / steps_run * 1e3)
        switches["companion"].append(comp.get("context_switches_flying", 0) / steps_run)
        datagrams["in"].append(comp["codec"]["received"] / comp["steps"])
        datagrams["out"].append(comp["counters"].get("sent", 0) / comp["steps"])
    for pid, series in samples.items():
        kind = kinds.get(pid)
        if kind not in ("broker", "up"):
            continue
        inside = [s for s in series if t0 <= s[0] <= t1]
        if len(inside) < 2 or inside[-1][0] - inside[0][0] < 1.0:
            continue
        a, b = inside[0], inside[-1]
        steps = (b[0] - a[0]) * steps_per_s
        per_kind[kind].append(((b[1] - a[1]) + (b[2] - a[2])) / steps * 1e3)
    return {"speed": sim["speed_achieved"], "steps": sim["steps_run"], "per_kind": per_kind,
            "switches": {k: statistics.mean(v) for k, v in switches.items() if v},
            "datagrams": {k: statistics.mean(v) for k, v in datagrams.items() if v},
            "load": os.getloadavg()[0]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="main", help="git revision to compare (default main)")
    ap.add_argument("--new", default=None, metavar="REV",
                    help="a git revision as the new side (default: this tree as it is)")
    ap.add_argument("--scenario", default="scenarios/nominal-16.toml")
    ap.add_argument("--speed", type=float, default=10.0)
    ap.add_argument("--duration", type=float, default=40.0, help="simulated s (default 40)")
    ap.add_argument("--mqtt", default=None, help="'none', or a broker URL (default: embedded)")
    ap.add_argument("--repeat", type=int, default=3, help="flights of each tree (default 3)")
    ap.add_argument("--baseline-scenario", default=None, metavar="FILE",
                    help="compare this tree flying FILE (old) with --scenario (new), "
                         "instead of two trees (e.g. a fusion rule against another)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        def unpack(rev: str, name: str) -> tuple[Path, str]:
            tree = Path(tmp) / name
            tree.mkdir()
            archive = subprocess.run(["git", "archive", rev], cwd=ROOT, check=True,
                                     capture_output=True).stdout
            with tarfile.open(fileobj=__import__("io").BytesIO(archive)) as tar:
                tar.extractall(tree, filter="data")
            short = subprocess.run(["git", "rev-parse", "--short", rev], cwd=ROOT,
                                   check=True, capture_output=True, text=True).stdout.strip()
            return tree, short

        new_tree, new_rev = unpack(args.new, "new") if args.new else (ROOT, "this tree")
        scenarios = {"old": args.scenario, "new": args.scenario}
        if args.baseline_scenario is not None:
            trees = {"old": new_tree, "new": new_tree}
            scenarios["old"] = args.baseline_scenario
            what = f"old = {args.baseline_scenario}, new = {args.scenario}, both {new_rev}"
        else:
            old_tree, rev = unpack(args.baseline, "baseline")
            trees = {"old": old_tree, "new": new_tree}
            what = f"old = {args.baseline} ({rev}), new = {new_rev}"
        results: dict[str, list[dict]] = {"old": [], "new": []}
        print(f"{args.scenario} at {args.speed:g}x, {args.duration:g} s simulated, MQTT "
              f"{args.mqtt or 'embedded'}; {what}")
        for r in range(args.repeat):
            for name, tree in trees.items():
                res = fly(tree, scenarios[name], args.speed, args.duration, args.mqtt,
                          Path(tmp) / f"{name}-{r}")
                results[name].append(res)
                parts = ", ".join(f"{k} {sum(v):.2f}" for k, v in res["per_kind"].items() if v)
                total = sum(sum(v) for v in res["per_kind"].values())
                print(f"  flight {r + 1} {name}: {res['speed']:.2f}x, CPU ms/step: {parts}; "
                      f"all {total:.2f} (load average {res['load']:.1f})", flush=True)
    print("median over the flights, CPU ms per simulated step:")
    print(f"  {'kind':10s} {'n':>3s} {'old each':>9s} {'new each':>9s} {'old all':>8s} "
          f"{'new all':>8s} {'new/old':>8s}")
    totals = {"old": 0.0, "new": 0.0}
    for kind in KINDS:
        each = {name: statistics.median(statistics.mean(f["per_kind"][kind])
                                        for f in results[name] if f["per_kind"][kind])
                for name in results if any(f["per_kind"][kind] for f in results[name])}
        if len(each) < 2:
            continue
        count = statistics.median(len(f["per_kind"][kind]) for f in results["new"])
        alls = {name: statistics.median(sum(f["per_kind"][kind]) for f in results[name])
                for name in results}
        for name in totals:
            totals[name] += alls[name]
        print(f"  {kind:10s} {count:3.0f} {each['old']:9.3f} {each['new']:9.3f} "
              f"{alls['old']:8.2f} {alls['new']:8.2f} {alls['new'] / alls['old']:8.3f}")
    print(f"  {'all':10s} {'':3s} {'':9s} {'':9s} {totals['old']:8.2f} {totals['new']:8.2f} "
          f"{totals['new'] / totals['old']:8.3f}")
    for kind in ("sim", "companion"):
        wakes = {name: statistics.median(f["switches"].get(kind, 0.0) for f in results[name])
                 for name in results}
        print(f"  context switches per step, each {kind} (median; 0: not counted by that tree): "
              f"old {wakes['old']:.1f}, new {wakes['new']:.1f}")
    grams = {name: [statistics.median(f["datagrams"].get(d, 0.0) for f in results[name])
                    for d in ("in", "out")] for name in results}
    print(f"  datagrams per step, each companion (median; all it received / sent): "
          f"old {grams['old'][0]:.1f} in, {grams['old'][1]:.1f} out; "
          f"new {grams['new'][0]:.1f} in, {grams['new'][1]:.1f} out")
    speeds = {name: statistics.median(f["speed"] for f in results[name]) for name in results}
    print(f"  speed reached (median): old {speeds['old']:.2f}x, new {speeds['new']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
