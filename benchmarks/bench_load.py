"""Load: 50,000 datagrams per second at one companion for 10 s, in the middle of a real run.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_load.py [--rate 50000] [--flood-s 10]
        [--senders 2] [--scenario scenarios/nominal.toml]

A fleet (real processes, 1x real time, so HEARTBEAT and the clock run at their real rates)
flies 10 s clean, then `--senders` sender processes flood UAV-1's port for `--flood-s`
seconds with a mix of valid-but-foreign packets (another follower's sensor, a
non-neighbour's estimates, another autopilot's clock ticks, a stranger system) and
garbage (random bytes, damaged packets), then 10 s clean again. Measured:

- the senders' achieved rate, and what UAV-1's codec received (the rest the kernel dropped);
- UAV-1's RSS, sampled every 0.25 s from /proc/<pid>/status (before, peak, after);
- UAV-1's HEARTBEAT intervals, from the hub's tlog records (receive wall time);
- UAV-1's estimate error before, during and right after the flood, and its published
  estimates per step (did it keep the pace of the lockstep clock);
- the simulator's barrier timeouts (steps the clock waited for a late follower).
"""

from __future__ import annotations

import argparse
import json
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import IO

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from fleettrack.core.types import Estimate  # noqa: E402
from fleettrack.launcher import Fleet, FleetSpec, free_base_port  # noqa: E402
from fleettrack.mavlink import codec as mc  # noqa: E402
from fleettrack.mavlink import ids  # noqa: E402
from fleettrack.mavlink.geo import Home  # noqa: E402
from fleettrack.ports import PortPlan  # noqa: E402
from fleettrack.scenario import load_scenario  # noqa: E402

CLEAN_S = 10.0


def load_mix(seed: int, n: int = 20_000) -> list[bytes]:
    """Half valid-but-foreign for UAV-1 (ring of N >= 4), half garbage."""
    from tests.test_fuzz import ALL, mutate

    home = Home(47.3977, 8.5456, 488.0)
    lat, lon, alt = home.from_enu(5.0, 5.0, 0.0)
    x = np.array([5.0, 5.0, 8.0, 6.0])
    foreign = [
        mc.Codec(2, ids.SENSOR_COMPONENT).encode(mc.follow_target_msg(1.0, lat, lon, alt,
                                                                      (9.0, 9.0))),
        mc.Codec(3, ids.COMPANION_COMPONENT).encode(mc.estimate_to_msg(
            Estimate(3, 1.0, 255, x, np.eye(4)))),
        mc.Codec(2, ids.AUTOPILOT_COMPONENT).encode(
            mc.dialect.MAVLink_local_position_ned_message(1000, 0, 0, 0, 0, 0, 0)),
        mc.Codec(77, 1).encode(mc.dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)),
    ]
    import logging

    logging.getLogger("fleettrack.mavlink.codec").setLevel(logging.ERROR)  # the check below
    rng = random.Random(seed)
    check = mc.Codec(1, ids.COMPANION_COMPONENT)
    out = []
    for k in range(n):
        if k % 2 == 0:
            out.append(foreign[(k // 2) % len(foreign)])
            continue
        while True:
            d = (bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 280))) if k % 4 == 1
                 else mutate(rng, rng.choice(ALL)))
            # garbage stays garbage: a damaged packet that still holds a whole valid one
            # with UAV-1's ids (the ArduSub capture is system 1) would be a spoofed autopilot
            # (see bench_spoof), not load
            if all(m.get_srcSystem() != 1 for m in check.decode(d)):
                out.append(d)
                break
    return out


def sender(port: int, rate: float, seconds: float, seed: int) -> None:
    """The flood loop of one sender process; prints what it sent as JSON."""
    import socket

    mix = load_mix(seed)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    addr = ("127.0.0.1", port)
    n = len(mix)
    sent = errors = 0
    t0 = time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < seconds:
        due = int(elapsed * rate) + 1
        while sent + errors < due:
            try:
                s.sendto(mix[(sent + errors) % n], addr)
                sent += 1
            except OSError:
                errors += 1
        time.sleep(0.0005)
    print(json.dumps({"sent": sent, "errors": errors, "seconds": time.perf_counter() - t0}))


def _pipe(proc: subprocess.Popen[str]) -> IO[str]:
    """A sender's stdout (made with stdout=PIPE)."""
    assert proc.stdout is not None
    return proc.stdout


def _rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rate", type=float, default=50_000.0, help="datagrams/s in total")
    p.add_argument("--flood-s", type=float, default=10.0)
    p.add_argument("--senders", type=int, default=2)
    p.add_argument("--scenario", type=Path, default=REPO / "scenarios" / "nominal.toml")
    p.add_argument("--sender", nargs=4, metavar=("PORT", "RATE", "S", "SEED"),
                   help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.sender:
        sender(int(a.sender[0]), float(a.sender[1]), float(a.sender[2]), int(a.sender[3]))
        return 0
    sc = load_scenario(a.scenario)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        spec = FleetSpec(scenario=a.scenario, n=sc.n_uavs, out_dir=out, speed=1.0,
                         duration_s=2 * CLEAN_S + a.flood_s, base_port=free_base_port(sc.n_uavs),
                         gcs=None)
        fleet = Fleet(spec)
        rss: list[tuple[float, int]] = []
        flood_wall: tuple[float, float] = (0.0, 0.0)
        sent_total = 0
        try:
            fleet.start()
            uav1 = fleet.companions[1]
            deadline = time.monotonic() + 120
            while fleet.sim_time_s < CLEAN_S and time.monotonic() < deadline:
                fleet.poll_tap()
                r = _rss_kb(uav1.pid)
                if r:
                    rss.append((fleet.sim_time_s, r))
                time.sleep(0.25)
            flood_sim = (fleet.sim_time_s, 0.0)
            t_flood = time.time()
            port = PortPlan(spec.base_port).companion(1)
            senders = [subprocess.Popen(
                [sys.executable, __file__, "--sender", str(port), str(a.rate / a.senders),
                 str(a.flood_s), str(k)], stdout=subprocess.PIPE, text=True)
                for k in range(a.senders)]
            while any(s.poll() is None for s in senders):
                fleet.poll_tap()
                r = _rss_kb(uav1.pid)
                if r:
                    rss.append((fleet.sim_time_s, r))
                time.sleep(0.25)
            flood_wall = (t_flood, time.time())
            flood_sim = (flood_sim[0], fleet.sim_time_s)
            reports = [json.loads(_pipe(s).read() or "{}") for s in senders]
            for s in senders:
                _pipe(s).close()
            sent_total = sum(r.get("sent", 0) for r in reports)
            send_s = max(r.get("seconds", a.flood_s) for r in reports)
            assert fleet.sim is not None
            while fleet.sim.poll() is None:
                fleet.poll_tap()
                r = _rss_kb(uav1.pid)
                if r:
                    rss.append((fleet.sim_time_s, r))
                time.sleep(0.25)
        finally:
            codes = fleet.stop()
        _report(out, sc, codes, rss, flood_wall, flood_sim, sent_total, send_s, a)
    return 0


def _report(out: Path, sc, codes, rss, flood_wall, flood_sim, sent_total, send_s, a) -> None:
    from rich.console import Console
    from rich.table import Table

    from fleettrack.evaluation.runlog import load_run
    from fleettrack.tlog import read_tlog

    con = Console()
    st = json.loads((out / "uav1-stats.json").read_text())
    sim = json.loads((out / "sim-stats.json").read_text())
    run = load_run(out / "run.tlog")
    cap = read_tlog(out / "run.tlog", dialect=mc.dialect)
    hb = np.array([r.t_us / 1e6 for r in cap.records if r.ok and r.sysid == 1
                   and r.compid == ids.COMPANION_COMPONENT and r.msg_type == "HEARTBEAT"])
    # the companion sends HEARTBEAT to the hub and to its autopilot: the hub's copies
    bursts = hb[np.concatenate([[True], np.diff(hb) > 0.1])]  # to the hub and the autopilot
    gaps = np.diff(bursts)
    during = (bursts[1:] >= flood_wall[0]) & (bursts[1:] <= flood_wall[1] + 1.0)
    err = np.linalg.norm(run.est_x[:, 0, :2] - run.truth[:, :2], axis=-1)

    def window(t0: float, t1: float) -> tuple[float, int, int]:
        sel = (run.t_s >= t0) & (run.t_s < t1)
        e = err[sel]
        ok = ~np.isnan(e)
        return (float(np.sqrt(np.mean(e[ok] ** 2))) if ok.any() else float("nan"),
                int(ok.sum()), int(sel.sum()))

    r_before = window(3.0, flood_sim[0])
    r_during = window(flood_sim[0], flood_sim[1])
    r_after1 = window(flood_sim[1], flood_sim[1] + 1.0)
    r_after = window(flood_sim[1], 2 * CLEAN_S + a.flood_s)
    rss_before = [v for t, v in rss if t < flood_sim[0]]
    rss_during = [v for t, v in rss if flood_sim[0] <= t <= flood_sim[1]]
    rss_after = [v for t, v in rss if t > flood_sim[1]]
    c = st["codec"]
    malformed = c["bad_frame"] + c["truncated"] + c["bad_crc"] + c["unknown_msgid"]
    t = Table(title=f"UAV-1 under {a.rate:,.0f} datagrams/s for {a.flood_s:g} s "
                    f"({a.senders} sender processes)")
    t.add_column("figure")
    t.add_column("value", justify="right")
    rows = [
        ("datagrams sent", f"{sent_total:,} in {send_s:.1f} s ({sent_total / send_s:,.0f}/s)"),
        ("received by the codec", f"{c['received']:,} (kernel dropped "
                                  f"{max(0, sent_total - c['received']):,} at most)"),
        ("refused: malformed", f"{malformed:,}"),
        ("refused: foreign system", f"{c['foreign_system']:,}"),
        ("refused: foreign ids (node)", f"{st['counters'].get('foreign', 0):,}"),
        ("refused: non-neighbour estimates (core)", f"{st['core']['messages_foreign']:,}"),
        ("stale clock ticks", f"{st['counters'].get('stale_ticks', 0):,}"),
        ("internal errors", str(st["internal_errors"])),
        ("RSS before / peak during / after (MB)",
         f"{max(rss_before) / 1024:.1f} / {max(rss_during or [0]) / 1024:.1f} / "
         f"{max(rss_after or [0]) / 1024:.1f}"),
        ("HEARTBEAT interval, whole run: median / max (s)",
         f"{np.median(gaps):.3f} / {gaps.max():.3f}"),
        ("HEARTBEAT interval during the flood: max (s)",
         f"{gaps[during].max():.3f}" if during.any() else "n/a"),
        ("estimates published / steps: before, during, after",
         f"{r_before[1]}/{r_before[2]}, {r_during[1]}/{r_during[2]}, {r_after[1]}/{r_after[2]}"),
        ("RMSE (m) before / during / first 1 s after / after",
         f"{r_before[0]:.3f} / {r_during[0]:.3f} / {r_after1[0]:.3f} / {r_after[0]:.3f}"),
        ("sim barrier timeouts (steps the clock waited for a late follower)",
         str(sim["barrier_timeouts"])),
        ("sim speed achieved", f"{sim['speed_achieved']:.2f}x"),
        ("exit codes", str(codes)),
    ]
    for k, v in rows:
        t.add_row(k, v)
    con.print(t)


if __name__ == "__main__":
    sys.exit(main())
