"""A companion killed and restarted: how long until it rejoins, and where the time goes.

    .venv/bin/python benchmarks/bench_restart.py                 # 10 restarts, 2 burners
    .venv/bin/python benchmarks/bench_restart.py --restarts 5 --burners 0

One fleet of `scenarios/nominal.toml` (8 companions, direct links on loopback, the
lockstep simulator at x1, so simulated time is wall time) flies while `--burners`
processes spin on the CPU (each a busy loop, at the fleet's own priority). Each round
SIGKILLs one companion (uav1, uav2, ... in turn), waits `--gap` s, starts it again
exactly as the launcher did, and reads the new process's log (millisecond stamps):

- start -> first log line: the interpreter, numpy and the codec imported, the options
  parsed (with real-time scheduling, the line that says so: the start-up's priority);
- -> first clock tick: the scenario read, the filter built (filterpy, hence scipy,
  imported), the sockets bound, the simulator's digest heard, the first step run: it
  estimates again;
- rejoined: its first estimate after the restart as the recorder saw it (the run's
  tlog, scored after the run), in the simulator's time: `t_back - t_restart`.

It prints each round and the median and worst of each phase, against the goal
(rejoined <= 3 s after the restart), and the load average over the run.
"""

from __future__ import annotations

import argparse
import datetime as dt
import multiprocessing
import os
import re
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

GOAL_S = 3.0
_STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) uav\d+ \w+ (.*)$")


def _burn(stop: multiprocessing.synchronize.Event) -> None:  # type: ignore[name-defined]
    x = 0
    while not stop.is_set():
        for _ in range(200_000):
            x += 1


def _lines(log: Path, since_byte: int) -> list[tuple[float, str]]:
    """(epoch seconds, message) of each stamped line written after `since_byte`."""
    out = []
    with log.open("rb") as fh:
        fh.seek(since_byte)
        for raw in fh.read().decode(errors="replace").splitlines():
            m = _STAMP.match(raw)
            if m:
                stamp = dt.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f")
                out.append((stamp.timestamp(), m.group(2)))
    return out


def _first(lines: list[tuple[float, str]], pattern: str) -> float | None:
    return next((t for t, msg in lines if re.search(pattern, msg)), None)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--restarts", type=int, default=10)
    ap.add_argument("--burners", type=int, default=2, help="busy-loop processes (default 2)")
    ap.add_argument("--gap", type=float, default=1.0, help="seconds each companion stays dead")
    ap.add_argument("--every", type=float, default=4.0, help="seconds between restarts")
    ap.add_argument("--realtime", type=int, default=None, metavar="PRIO",
                    help="SCHED_FIFO priority of the fleet (default: `fleettrack up`'s, where "
                    "permitted; 0: normal scheduling)")
    ap.add_argument("--importtime", action="store_true",
                    help="the restarted companions' import times (python -X importtime) "
                    "into their logs")
    ap.add_argument("--out", type=Path, default=None, help="keep the run here")
    args = ap.parse_args(argv)

    from fleettrack.evaluation.runlog import load_run
    from fleettrack.launcher import Fleet, FleetSpec, free_base_port
    from fleettrack.runtime import REALTIME_PRIORITY, realtime_permitted
    from fleettrack.scenario import load_scenario

    scenario = ROOT / "scenarios" / "nominal.toml"
    n = load_scenario(scenario).n_uavs
    out = args.out or Path(tempfile.mkdtemp(prefix="bench-restart-"))
    realtime = args.realtime if args.realtime is not None else (
        REALTIME_PRIORITY if realtime_permitted() else 0)
    first_at = 6.0
    duration = first_at + args.restarts * args.every + 4.0
    spec = FleetSpec(scenario=scenario, n=n, out_dir=out, speed=1.0, duration_s=duration,
                     base_port=free_base_port(n), gcs=None, mqtt_url=None, links="direct",
                     extra_sim_args=("--wait-followers", "120"), realtime=realtime)
    stop = multiprocessing.Event()
    burners = [multiprocessing.Process(target=_burn, args=(stop,), daemon=True)
               for _ in range(args.burners)]
    fleet = Fleet(spec)
    rounds: list[dict[str, float]] = []
    load_before = os.getloadavg()[0]
    for b in burners:
        b.start()
    try:
        fleet.start()

        def wait_sim(t_s: float, timeout_s: float = 180.0) -> None:
            deadline = time.monotonic() + timeout_s
            while fleet.sim_time_s < t_s:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"the simulator did not reach t={t_s} s")
                fleet.poll_tap()
                time.sleep(0.01)

        for k in range(args.restarts):
            uav = 1 + k % n
            wait_sim(first_at + k * args.every)
            fleet.kill_companion(uav, signal.SIGKILL)
            wait_sim(fleet.sim_time_s + args.gap)
            log = out / f"uav{uav}.log"
            size = 0  # the launcher starts its log afresh
            t_sim = fleet.sim_time_s
            t0 = time.time()
            if args.importtime:
                os.environ["PYTHONPROFILEIMPORTTIME"] = "1"
            fleet.start_companion(uav)
            os.environ.pop("PYTHONPROFILEIMPORTTIME", None)
            deadline = time.monotonic() + 60
            while _first(_lines(log, size), r"first clock tick") is None:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"uav{uav} restarted but never ticked")
                fleet.poll_tap()
                time.sleep(0.01)
            lines = _lines(log, size)
            row = {"uav": float(uav), "t_restart_sim": t_sim, "wall_start": t0}
            row["first_line_s"] = lines[0][0] - t0
            row["tick_s"] = (_first(lines, r"first clock tick") or t0) - t0
            rounds.append(row)
            print(f"restart {k + 1}: uav{uav} at sim t={t_sim:.1f} s: first line "
                  f"{row['first_line_s']:.2f} s, first tick {row['tick_s']:.2f} s (wall, "
                  f"load {os.getloadavg()[0]:.1f})", flush=True)
            for t, msg in lines[:4]:
                print(f"    +{t - t0:6.3f} {msg[:110]}")
        code = fleet.wait(timeout_s=duration + 120)
    finally:
        codes = fleet.stop()
        stop.set()
        for b in burners:
            b.join(timeout=5)
    load_after = os.getloadavg()[0]
    if code != 0:
        print(f"the simulator exited {code}: {codes}", file=sys.stderr)
        return 1
    import numpy as np

    run = load_run(out / "run.tlog")
    backs = []
    for row in rounds:
        uav = int(row["uav"])
        published = ~np.isnan(run.est_x[:, uav - 1, 0])
        after = np.flatnonzero(published & (run.t_s > row["t_restart_sim"]))
        back = float(run.t_s[after[0]]) - row["t_restart_sim"] if after.size else float("inf")
        row["rejoined_s"] = back
        backs.append(back)
    print()
    print(f"{len(rounds)} restarts, {args.burners} burners, SCHED_FIFO {realtime or 'off'}, "
          f"load average {load_before:.1f} "
          f"before, {load_after:.1f} after; run in {out}")
    for key, what in (("first_line_s", "start -> first log line (wall)"),
                      ("tick_s", "start -> first clock tick (wall)"),
                      ("rejoined_s", "restart -> first estimate recorded (sim = wall)")):
        vals = [r[key] for r in rounds]
        print(f"  {what:48s} median {statistics.median(vals):5.2f} s, worst {max(vals):5.2f} s"
              f"  ({', '.join(f'{v:.2f}' for v in vals)})")
    worst = max(backs)
    print(f"goal: rejoined <= {GOAL_S:g} s after its restart: "
          f"{'met' if worst <= GOAL_S else 'NOT met'} (worst {worst:.2f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
