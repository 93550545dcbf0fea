"""Free-running companions against plain autopilots: real processes on real UDP.

Eight `python -m companion --clock free` processes fly eight plain autopilots
(tests/plain_autopilots.py: the project's simulated multicopter on its own clock,
ArduCopter's rules, nothing of the lockstep) while the simulator runs
free (`--no-lockstep`, real time) for paper.toml's target, sensors, links and
faults. The companions bring their vehicles up (streams, health, GUIDED, arm,
take-off), fly their slots, and land on SIGTERM. The same run flown in lockstep
is the reference for the tracking accuracy.

Goals (issue 14): take off and reach the slots within 20 s; accuracy within 15 %
of the lockstep run; LOC and CN detected within 1 s.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from fleet_helpers import PAPER, ROOT, fleet_spec, fly, record_and_score

from fleettrack.launcher import Fleet, FleetSpec, free_base_port
from fleettrack.mavlink import codec as mc
from fleettrack.tlog import read_tlog

pytestmark = [pytest.mark.slow, pytest.mark.fleet, pytest.mark.timeout(300)]
d = mc.dialect
DURATION_S = 40.0
SLOT_TOLERANCE_M = 3.0


@dataclass(frozen=True)
class FreeSpec(FleetSpec):
    """Each companion free-running, pointed at its own plain autopilot."""

    autopilot_ports: tuple[int, ...] = ()

    def companion_args(self, uav: int) -> list[str]:
        return super().companion_args(uav) + [
            "--clock", "free", "--autopilot", f"udp:127.0.0.1:{self.autopilot_ports[uav - 1]}",
            "--land-timeout", "25"]


@dataclass
class FreeRun:
    out: Path
    score: dict
    tracks: dict
    stats: dict[int, dict]
    truth: np.ndarray  # (unix time, east, north)
    start_unix: float


def _wait_for(path: Path, proc: subprocess.Popen, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert proc.poll() is None, "the plain autopilots exited early"
        assert time.monotonic() < deadline, "the plain autopilots did not come up"
        time.sleep(0.05)


def _truth(tlog: Path) -> np.ndarray:
    records = read_tlog(tlog, dialect=d).records
    rows = [(r.t_us / 1e6, *mc.truth_from_msg(r.msg).x[:2]) for r in records
            if r.ok and r.msg.get_type() == "FLEET_TRUTH"]
    return np.array(rows)


@pytest.fixture(scope="module")
def free_run(tmp_path_factory) -> FreeRun:
    out = tmp_path_factory.mktemp("free-run")
    ports_file, tracks_file = out / "autopilot-ports.json", out / "tracks.json"
    log = open(out / "autopilots.log", "wb")  # noqa: SIM115 - closed below
    aps = subprocess.Popen(
        [sys.executable, str(Path(__file__).with_name("plain_autopilots.py")), "--scenario",
         str(PAPER), "--n", "8", "--ports", str(ports_file), "--tracks", str(tracks_file)],
        stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        _wait_for(ports_file, aps)
        ports = json.loads(ports_file.read_text())
        spec = FreeSpec(scenario=PAPER, n=8, out_dir=out, speed=1.0, duration_s=DURATION_S,
                        base_port=free_base_port(8), gcs=None, mqtt_url=None, lockstep=False,
                        autopilot_ports=tuple(ports[str(i)] for i in range(1, 9)))
        fleet = Fleet(spec)
        try:
            fleet.start()
            assert fleet.wait(timeout_s=DURATION_S + 60) == 0, (out / "sim.log").read_text()
        finally:
            codes = fleet.stop(grace_s=30.0)  # SIGTERM: the companions land first
    finally:
        aps.terminate()
        aps.wait(timeout=10)
        log.close()
    assert all(c == 0 for c in codes.values()), (codes, (out / "uav1.log").read_text()[-3000:])
    _, score = record_and_score(out)
    truth = _truth(out / "run.tlog")
    stats = {i: json.loads((out / f"uav{i}-stats.json").read_text()) for i in range(1, 9)}
    return FreeRun(out, score, json.loads(tracks_file.read_text()), stats, truth,
                   float(truth[0, 0]))


@pytest.fixture(scope="module")
def lockstep_score(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("lockstep-ref")
    _, codes = fly(fleet_spec(out, duration_s=DURATION_S, speed=10.0))
    assert all(c == 0 for c in codes.values()), codes
    return record_and_score(out)[1]


def _slot_errors(run: FreeRun, uav: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(seconds since the run began, horizontal distance from the true slot, altitude)."""
    tr = np.array([row[:4] for row in run.tracks[str(uav)]["track"]])
    t = tr[:, 0]
    keep = (t >= run.truth[0, 0]) & (t <= run.truth[-1, 0])
    tr, t = tr[keep], t[keep]
    e = np.interp(t, run.truth[:, 0], run.truth[:, 1])
    n = np.interp(t, run.truth[:, 0], run.truth[:, 2])
    angle = 2.0 * math.pi * (uav - 1) / 8
    slot_e, slot_n = e + 30.0 * math.cos(angle), n + 30.0 * math.sin(angle)
    return t - run.start_unix, np.hypot(tr[:, 1] - slot_e, tr[:, 2] - slot_n), tr[:, 3]


def reached_s(run: FreeRun, uav: int) -> float | None:
    """When the vehicle was first at altitude and within SLOT_TOLERANCE_M of its true slot."""
    t, err, alt = _slot_errors(run, uav)
    ok = (err <= SLOT_TOLERANCE_M) & (alt >= 18.0)
    return float(t[np.argmax(ok)]) if ok.any() else None


def test_companions_bring_their_vehicles_up_like_a_companion_computer(free_run) -> None:
    wanted = [d.MAV_CMD_SET_MESSAGE_INTERVAL, d.MAV_CMD_DO_SET_MODE,
              d.MAV_CMD_COMPONENT_ARM_DISARM, d.MAV_CMD_NAV_TAKEOFF]
    for i in range(1, 9):
        accepted = [c for _, c, r in free_run.tracks[str(i)]["commands"]
                    if r == d.MAV_RESULT_ACCEPTED]
        firsts = sorted(set(accepted), key=accepted.index)
        assert firsts[:4] == wanted, (i, firsts)
        phases = [p for _, p in free_run.stats[i]["bringup"]]
        assert phases[:7] == ["request_streams", "wait_health", "set_guided", "arm", "takeoff",
                              "climb", "fly"], (i, phases)


def test_they_take_off_and_reach_their_slots_within_20s(free_run) -> None:
    times = {i: reached_s(free_run, i) for i in range(1, 9)}
    print("slot reached at (s):", times)
    assert all(t is not None and t <= 20.0 for t in times.values()), times
    for i in range(1, 9):  # and they stay there
        t, err, _ = _slot_errors(free_run, i)
        assert np.median(err[t >= 25.0]) < SLOT_TOLERANCE_M, i


def test_tracking_is_within_15_percent_of_the_lockstep_run(free_run, lockstep_score) -> None:
    free = free_run.score["mean"]["rmse_estimate_m"]
    ref = lockstep_score["mean"]["rmse_estimate_m"]
    print(f"rmse free {free:.3f} m, lockstep {ref:.3f} m, ratio {free / ref:.3f}")
    assert free <= 1.15 * ref


def test_loc_and_cn_detected_within_1s(free_run) -> None:
    faults = {f["type"]: f for f in free_run.score["fdi"]["faults"]}
    print({k: f["median_delay_s"] for k, f in faults.items()})
    for kind in ("loc", "cn"):
        assert faults[kind]["detected_within_1s_fraction"] == 1.0, faults[kind]


def test_late_observations_are_fused_not_dropped(free_run) -> None:
    for i in range(1, 9):
        c = free_run.stats[i]["counters"]
        assert c.get("late", 0) == 0, (i, c)
        core = free_run.stats[i]["core"]
        if i != 5:  # UAV-5 is under LOC from 20 s
            assert core["observations_used"] >= 0.9 * DURATION_S * 10, (i, core)


def test_they_land_and_disarm_on_shutdown(free_run) -> None:
    for i in range(1, 9):
        last = free_run.tracks[str(i)]["track"][-1]
        assert last[3] == 0.0 and last[5] is False, (i, last)
        phases = [p for _, p in free_run.stats[i]["bringup"]]
        assert phases[-1] == "done" and phases[phases.index("fly") + 1] == "land", (i, phases)
