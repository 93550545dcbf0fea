"""Spoofing: forged observations and neighbour estimates at 10x the real rate, signing on and off.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_spoof.py [--scenario scenarios/nominal.toml]
        [--duration 30] [--speed 2] [--gate-alpha 1e-6]

An attacker on loopback sends every companion, ten times per simulation step, forged
FOLLOW_TARGET packets with the companion's own sensor ids (system i, component 100) and
forged FLEET_ESTIMATE packets with each neighbour's ids (system j, component 191, uav_id
j; stage 0 and the final stage 255). The values are plausible: the attacker generates
the run's World with the same seed (`fleettrack.scenario.world.generate`), so it knows
the truth, and offsets it by 10 m; the forged estimates claim a small covariance.
With signing on it also sends the forgeries signed with a wrong key and replays signed
packets captured in an earlier run of the same fleet.

Six runs, same seed: clean and attacked, signing on, signing off, and signing off with
the neighbour consistency gate (`[fdi] neighbour_gate_alpha`, `--gate-alpha`; 0 leaves
those two out; `--only unsigned` or `--only gate` flies fewer; `--attack beacons` or
`--attack estimates` forges one kind only). Printed: per-follower RMSE (t >= score_from)
and its change, the FDI verdicts raised under attack (the first flag of a forged
neighbour, SENSOR with a peer, and when), and the companions' codec and core counters
(what was received, what was rejected and why, how contested instants were settled).
`Attacker` is reused by tests/test_security.py.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from fleettrack.core.topology import ring_neighbours  # noqa: E402
from fleettrack.core.types import FINAL_STAGE, Estimate  # noqa: E402
from fleettrack.launcher import Fleet, FleetSpec, free_base_port  # noqa: E402
from fleettrack.mavlink import codec as mc  # noqa: E402
from fleettrack.mavlink import ids  # noqa: E402
from fleettrack.mavlink.geo import Home  # noqa: E402
from fleettrack.ports import PortPlan  # noqa: E402
from fleettrack.scenario import Scenario, load_scenario  # noqa: E402
from fleettrack.scenario.world import generate  # noqa: E402

CONSUMED = frozenset({"FOLLOW_TARGET", "FLEET_ESTIMATE", "LOCAL_POSITION_NED"})
"""What a companion acts on: the replays are these (anything else it ignores anyway)."""
OFFSET_M = 10.0
RATE_FACTOR = 10


@dataclass
class Attacker:
    """Forges observations and neighbour estimates for every companion of a fleet.

    `sim_time` tells the attacker where the run is (the launcher's view of the clock);
    it aims its forgeries at the next steps. `wrong_key` adds copies signed with that
    key; `replays` are captured packets sent as they are, round robin.
    """

    scenario: Scenario
    seed: int
    base_port: int
    speed: float
    sim_time: Callable[[], float]
    wrong_key: bytes | None = None
    replays: Sequence[bytes] = ()
    rate_factor: int = RATE_FACTOR
    offset_m: float = OFFSET_M
    estimates: bool = True  # False: forge the sensors' FOLLOW_TARGET only
    beacons: bool = True  # False: forge the neighbours' estimates only
    sent: Counter[str] = field(default_factory=Counter)
    stop: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self) -> None:
        sc = self.scenario
        world = generate(sc, 1, self.seed)
        self.truth = world.truth[0]
        self.t_s = world.t_s
        self.home = Home(sc.home.lat_deg, sc.home.lon_deg, sc.home.alt_m)
        self.plan = PortPlan(self.base_port)
        n = sc.n_uavs
        self.plain = {(i, c): mc.Codec(i, c) for i in range(1, n + 1)
                      for c in (ids.SENSOR_COMPONENT, ids.COMPANION_COMPONENT)}
        self.keyed = {} if self.wrong_key is None else {
            k: mc.Codec(k[0], k[1], signing_key=self.wrong_key) for k in self.plain}
        self._thread: threading.Thread | None = None

    def forgeries(self, k: int) -> list[tuple[int, tuple[int, int], mc.Message]]:
        """(destination uav, sender ids, message) aimed at step k."""
        sc = self.scenario
        n = sc.n_uavs
        k = min(k, len(self.t_s) - 1)
        t = float(self.t_s[k])
        x = np.array(self.truth[k], dtype=float)
        d = self.offset_m / math.sqrt(2.0)
        x[0] += d
        x[1] += d
        lat, lon, alt = self.home.from_enu(float(x[0]), float(x[1]), 0.0)
        var = sc.sensor.sigma_m**2
        dim = x.shape[0]
        P = np.eye(dim) * 0.1
        out: list[tuple[int, tuple[int, int], mc.Message]] = []
        for i in range(1, n + 1):
            if self.beacons:
                ft = mc.follow_target_msg(t, lat, lon, alt, (var, var))
                out.append((i, (i, ids.SENSOR_COMPONENT), ft))
            for j in ring_neighbours(i, n) if self.estimates else ():
                for stage in (0, FINAL_STAGE):
                    C = P * (n if stage == 0 else 1)
                    est = mc.estimate_to_msg(Estimate(j, t, stage, x.copy(), C))
                    out.append((i, (j, ids.COMPANION_COMPONENT), est))
        return out

    def run(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        dt = self.scenario.dt_s
        period = dt / (self.speed * self.rate_factor)
        replay_at = 0
        next_t = time.perf_counter()
        try:
            while not self.stop.is_set():
                k = int(round(self.sim_time() / dt)) + 1
                for dst, sender, msg in self.forgeries(k):
                    addr = ("127.0.0.1", self.plan.companion(dst))
                    packets = [("forged", self.plain[sender].encode(msg))]
                    if self.keyed:
                        packets.append(("wrong_key", self.keyed[sender].encode(
                            msg, now_s=time.time())))
                    if self.replays:
                        packets.append(("replayed", self.replays[replay_at % len(self.replays)]))
                        replay_at += 1
                    for kind, raw in packets:
                        try:
                            sock.sendto(raw, addr)
                            self.sent[kind] += 1
                        except OSError:
                            self.sent["send_error"] += 1
                next_t += period
                wait = next_t - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                else:
                    next_t = time.perf_counter()
        finally:
            sock.close()

    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name="attacker", daemon=True)
        self._thread.start()

    def join(self) -> None:
        self.stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)


def captured_signed_packets(tlog: Path, limit: int = 5000) -> list[bytes]:
    """Signed packets of a past run, from the companions and the sensors: replay material."""
    from fleettrack.tlog import read_tlog

    cap = read_tlog(tlog, dialect=mc.dialect)
    out = [r.raw for r in cap.records if r.ok and r.signed and r.msg_type in CONSUMED
           and 1 <= r.sysid <= ids.MAX_UAV]
    return out[:limit]


def fly_attacked(spec: FleetSpec, attacker_kw: dict | None, start_at_s: float = 1.0,
                 timeout_s: float = 180.0) -> tuple[dict[str, int | None], Counter[str]]:
    """Fly `spec`; with `attacker_kw`, an Attacker runs from sim time `start_at_s` to the end."""
    fleet = Fleet(spec)
    attacker = None
    try:
        fleet.start()
        if attacker_kw is not None:
            deadline = time.monotonic() + 60
            while fleet.sim_time_s < start_at_s and time.monotonic() < deadline:
                fleet.poll_tap()
                time.sleep(0.02)
            sc = load_scenario(spec.scenario)
            attacker = Attacker(scenario=sc, seed=spec.seed if spec.seed is not None
                                else sc.seed, base_port=spec.base_port, speed=spec.speed,
                                sim_time=lambda: fleet.sim_time_s, **attacker_kw)
            attacker.start()
        fleet.wait(timeout_s=timeout_s)
    finally:
        if attacker is not None:
            attacker.join()
        codes = fleet.stop()
    return codes, attacker.sent if attacker is not None else Counter()


def rmse_per_uav(out: Path, score_from_s: float) -> list[float]:
    from fleettrack.evaluation.runlog import load_run

    run = load_run(out / "run.tlog")
    sel = run.t_s >= score_from_s
    res = []
    for u in range(run.n):
        err = np.linalg.norm(run.est_x[sel, u, :2] - run.truth[sel, :2], axis=-1)
        err = err[~np.isnan(err)]
        res.append(float(np.sqrt(np.mean(err**2))) if err.size else float("nan"))
    return res


def verdicts(out: Path) -> Counter[str]:
    from fleettrack.evaluation.runlog import load_run

    run = load_run(out / "run.tlog")
    return Counter(f"{k.name}:{st.name}" for _t, _r, k, st, _s, _p in run.verdicts)


def first_neighbour_flag_s(out: Path) -> float | None:
    """When a follower first flagged a neighbour (a SENSOR verdict on another uav), or None."""
    from fleettrack.evaluation.runlog import load_run

    run = load_run(out / "run.tlog")
    times = [float(t) for t, r, k, st, subj, _p in run.verdicts
             if k.name == "SENSOR" and st.name == "DETECTED" and subj != r]
    return min(times) if times else None


def gated_copy(scenario: Path, alpha: float, into: Path) -> Path:
    """`scenario` with `[fdi] neighbour_gate_alpha = alpha`, written into `into`."""
    text = scenario.read_text()
    line = f"neighbour_gate_alpha = {alpha!r}"
    text = text.replace("[fdi]\n", f"[fdi]\n{line}\n", 1) if "[fdi]\n" in text \
        else f"{text}\n[fdi]\n{line}\n"
    path = into / scenario.name
    path.write_text(text)
    return path


def codec_totals(out: Path, n: int) -> Counter[str]:
    total: Counter[str] = Counter()
    for i in range(1, n + 1):
        st = json.loads((out / f"uav{i}-stats.json").read_text())
        total.update({k: v for k, v in st["codec"].items() if v})
        total.update({f"core.{k}": v for k, v in st["core"].items()
                      if k in ("messages_foreign", "messages_implausible",
                               "messages_inconsistent") and v})
        total.update({f"node.{k}": v for k, v in st["counters"].items()
                      if (k in ("foreign", "late", "rejected", "observations_conflicting")
                          or k.startswith("observation_contests_")) and v})
    return total


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", type=Path, default=REPO / "scenarios" / "nominal.toml")
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--speed", type=float, default=2.0)
    p.add_argument("--gate-alpha", type=float, default=1e-6, metavar="ALPHA",
                   help="the consistency gate's alpha for the gated pair of runs "
                   "(default %(default)g; 0: no gated runs)")
    p.add_argument("--attack", choices=("both", "beacons", "estimates"), default="both",
                   help="what the attacker forges: FOLLOW_TARGET and FLEET_ESTIMATE (default),"
                   " or only one of them")
    p.add_argument("--only", choices=("all", "unsigned", "gate"), default="all",
                   help="the pairs of runs flown: all (default), those without signing, or "
                   "the gated pair only")
    p.add_argument("--offset", type=float, default=OFFSET_M, metavar="M",
                   help="how far from the truth the forgeries are (default %(default)g m)")
    a = p.parse_args(argv)
    if not 0.0 < a.offset <= 1000.0:
        p.error(f"--offset must be in (0, 1000] m, got {a.offset:g}")
    if not 0.0 <= a.gate_alpha <= 0.5:
        p.error(f"--gate-alpha must be in [0, 0.5], got {a.gate_alpha:g}")
    if a.only == "gate" and not a.gate_alpha:
        p.error("--only gate needs a --gate-alpha above 0")
    forge: dict[str, bool] = {"both": {}, "beacons": {"estimates": False},
             "estimates": {"beacons": False}}[a.attack]
    sc = load_scenario(a.scenario)
    score_from = min(sc.score_from_s, a.duration / 3)
    results: dict[str, dict] = {}
    runs = [("clean, signing on", True, False), ("attacked, signing on", True, True),
            ("clean, signing off", False, False), ("attacked, signing off", False, True)]
    if a.gate_alpha:
        runs += [("clean, signing off, gate", False, False),
                 ("attacked, signing off, gate", False, True)]
    if a.only != "all":
        runs = [r for r in runs if not r[1] and (a.only == "unsigned" or r[0].endswith("gate"))]
    with tempfile.TemporaryDirectory() as tmp:
        key_file = Path(tmp) / "fleet.key"
        key_file.write_text(os.urandom(32).hex())
        gated = gated_copy(a.scenario, a.gate_alpha, Path(tmp)) if a.gate_alpha else None
        replays: list[bytes] = []
        for name, signed, attack in runs:
            out = Path(tmp) / name.replace(", ", "-").replace(" ", "_")
            scenario = gated if name.endswith("gate") and gated is not None else a.scenario
            spec = FleetSpec(scenario=scenario, n=sc.n_uavs, out_dir=out, speed=a.speed,
                             duration_s=a.duration, base_port=free_base_port(sc.n_uavs),
                             gcs=None, signing_key=key_file if signed else None)
            kw: dict[str, object] | None = None
            if attack:
                kw = {"wrong_key": os.urandom(32), "replays": replays} if signed else {}
                kw.update(forge)
                kw["offset_m"] = a.offset
            t0 = time.monotonic()
            codes, sent = fly_attacked(spec, kw)
            results[name] = {"rmse": rmse_per_uav(out, score_from), "verdicts": verdicts(out),
                             "flagged_s": first_neighbour_flag_s(out),
                             "codec": codec_totals(out, sc.n_uavs), "sent": sent,
                             "codes": codes, "wall_s": time.monotonic() - t0}
            if name == "clean, signing on":
                replays = captured_signed_packets(out / "run.tlog")
    _report(results, score_from)
    return 0


def _report(results: dict[str, dict], score_from: float) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console()
    names = list(results)
    n = len(results[names[0]]["rmse"])
    t = Table(title=f"2-D position RMSE per follower [m], t >= {score_from:g} s")
    t.add_column("uav")
    for name in names:
        t.add_column(name, justify="right")
    for u in range(n):
        t.add_row(str(u + 1), *(f"{results[k]['rmse'][u]:.3f}" for k in names))
    t.add_row("mean", *(f"{np.nanmean(results[k]['rmse']):.3f}" for k in names))
    con.print(t)
    for case in ("signing on", "signing off", "signing off, gate"):
        if f"clean, {case}" not in results:
            continue
        clean = np.array(results[f"clean, {case}"]["rmse"])
        hit = np.array(results[f"attacked, {case}"]["rmse"])
        change = (hit / clean - 1.0) * 100
        con.print(f"{case}: RMSE change under attack: mean {np.nanmean(change):+.1f} %,"
                  f" worst {np.nanmax(change):+.1f} %")
    for name in names:
        r = results[name]
        flag = r["flagged_s"]
        con.print(f"[bold]{name}[/]: exit {r['codes']}, wall {r['wall_s']:.0f} s, first "
                  f"neighbour flagged at {'-' if flag is None else f'{flag:.1f} s'}")
        con.print(f"  attacker sent: {dict(r['sent'])}")
        con.print(f"  FDI verdicts: {dict(r['verdicts'])}")
        con.print(f"  companions' codec and node counters: {dict(r['codec'])}")


if __name__ == "__main__":
    sys.exit(main())
