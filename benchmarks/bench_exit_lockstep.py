"""Lockstep companions stopped at random moments: how many vehicles are left flying?

    .venv/bin/python benchmarks/bench_exit_lockstep.py                 # 20 trials, 2 burners
    .venv/bin/python benchmarks/bench_exit_lockstep.py --trials 8 --burners 0

A lockstep fleet as `fleettrack up` runs it (the launcher's `Fleet`, scenarios/nominal.toml,
8 vehicles, `--speed` 4), with `--burners` CPU burners (``python -c 'while 1: pass'``)
running throughout. Each trial is one companion: at a seeded random moment of the
first `--window` wall seconds after the fleet's start (its imports, its bring-up, the
flight) it gets SIGTERM or SIGINT (seeded too); the rest of the fleet flies on. Once
the companion has exited, a ground station on the vehicle's autopilot port waits for
a heartbeat and reads the vehicle: left flying without a companion in charge when it is
armed, above 0.5 m and not in LAND. Fleets are flown one after another, 8 trials each,
until `--trials` are done. Prints one line per trial (the moment, the signal, the
companion's exit code and how long it took, the vehicle's state) and the count
(goal: 0 of 20). The vehicles land at the simulator's default LAND_SPEED.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fleettrack.launcher import Fleet, FleetSpec, free_base_port  # noqa: E402
from fleettrack.mavlink import codec as mc  # noqa: E402
from fleettrack.ports import PortPlan  # noqa: E402
from tests.ground_station import GroundStation  # noqa: E402

d = mc.dialect
N = 8
LAND = 9


def _phase(log: Path) -> str:
    """The companion's bring-up phase now, from its log ("start": none yet)."""
    try:
        lines = [ln for ln in log.read_text().splitlines() if "bring-up:" in ln]
    except OSError:
        return "start"
    return lines[-1].rsplit("-> ", 1)[1].split()[0] if lines else "start"


def fly_trials(out: Path, rng: random.Random, count: int, window_s: float, speed: float
               ) -> list[dict[str, object]]:
    """One fleet; `count` of its companions stopped at random moments."""
    spec = FleetSpec(scenario=ROOT / "scenarios" / "nominal.toml", n=N, out_dir=out,
                     speed=speed, duration_s=2000.0, base_port=free_base_port(N), gcs=None)
    uavs = rng.sample(range(1, N + 1), count)
    plan = [(rng.uniform(0.0, window_s), uav, rng.choice((signal.SIGTERM, signal.SIGINT)))
            for uav in uavs]
    fleet = Fleet(spec)
    station = GroundStation(PortPlan(spec.base_port), N)
    rows: list[dict[str, object]] = []
    try:
        t0 = time.monotonic()
        fleet.start()
        pending = sorted(plan)
        sent: list[tuple[float, int, signal.Signals, float, str]] = []
        while pending:
            at, uav, sig = pending[0]
            if time.monotonic() - t0 >= at:
                pending.pop(0)
                fleet.companions[uav].send_signal(sig)
                sent.append((at, uav, signal.Signals(sig), time.time(),
                             _phase(out / f"uav{uav}.log")))
            else:
                station.hello()
                time.sleep(0.05)
        exited: dict[int, float] = {}
        deadline = time.monotonic() + 60.0
        while len(exited) < len(sent) and time.monotonic() < deadline:
            for _, uav, _, _, _ in sent:
                if uav not in exited and fleet.companions[uav].poll() is not None:
                    exited[uav] = time.time()
            time.sleep(0.05)
        for at, uav, sig, t_sig, phase in sent:
            code = fleet.companions[uav].poll()
            took = exited.get(uav, float("nan")) - t_sig
            state = station.state_after(uav, exited.get(uav, time.time()))
            flying = state is None or (state[1] and state[0] != LAND and not state[2] < 0.5)
            rows.append({"at_s": at, "uav": uav, "signal": sig.name, "code": code, "phase": phase,
                         "exit_s": took, "state": state, "left_flying": flying})
    finally:
        fleet.stop(grace_s=5.0)
        station.close()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--burners", type=int, default=2, help="CPU burners (default 2)")
    ap.add_argument("--window", type=float, default=12.0, metavar="S",
                    help="the random moment is within this many wall s of the start")
    ap.add_argument("--speed", type=float, default=4.0)
    ap.add_argument("--seed", type=int, default=31)
    ap.add_argument("--keep", type=Path, default=None, metavar="DIR",
                    help="keep each fleet's logs here (default: a temporary directory)")
    a = ap.parse_args()
    rng = random.Random(a.seed)
    burners = [subprocess.Popen([sys.executable, "-c", "while 1: pass"])
               for _ in range(a.burners)]
    rows: list[dict[str, object]] = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            k = 0
            while len(rows) < a.trials:
                batch = min(N, a.trials - len(rows))
                rows += fly_trials((a.keep or Path(tmp)) / f"fleet{k}", rng, batch, a.window,
                                   a.speed)
                k += 1
    finally:
        for b in burners:
            b.kill()
            b.wait()
    for r in rows:
        st = r["state"]
        where = "no heartbeat" if st is None else (
            f"mode {st[0]}, {'armed' if st[1] else 'disarmed'}, {st[2]:.1f} m")  # type: ignore[index]
        print(f"t={r['at_s']:5.2f} s uav{r['uav']} {r['signal']:7s} in {r['phase']:<8} "
              f"exit {r['code']} after "
              f"{r['exit_s']:.1f} s: {where}{'  LEFT FLYING' if r['left_flying'] else ''}")
    left = sum(bool(r["left_flying"]) for r in rows)
    print(f"{len(rows)} trials, {a.burners} burners, {os.cpu_count()} cores: {left} vehicles "
          f"left flying without a companion in charge (goal 0): "
          f"{'met' if left == 0 else 'NOT met'}")


if __name__ == "__main__":
    main()
