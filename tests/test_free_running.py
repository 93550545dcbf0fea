"""Free-running companions against the simulator's plain autopilots: real processes on real UDP.

Eight `python -m companion --clock free` processes fly the eight SITL-like autopilots of
`python -m sim --plain` (docs/simulator.md: each boots on the ground, disarmed, in
STABILIZE, streams to whoever talks to it at the rates asked, flies ArduCopter's modes and
knows nothing of the lockstep; the world keeps wall time) for paper.toml's target,
sensors, links and faults. The companions bring their vehicles up (streams, health,
GUIDED, arm, take-off), fly their slots, and land on SIGTERM. A ground station of the
test's own (`GroundWatch`: a MAVLink peer on each autopilot port, as a GCS on SITL's)
sets LAND_SPEED and WPNAV_SPEED_DN to ArduCopter's upper bounds, so that the landing on
shutdown takes seconds rather than half a minute, and records each vehicle's position,
mode and arming. The run is scored over its first DURATION_S; the same run in lockstep
(its Monte Carlo run 0, which a lockstep flight equals) is the reference for the tracking
accuracy.

No clock is shared: every autopilot's boot clock has its own offset (+-200 ms) and drift
(+-100 ppm) (`--clock-faults`), and each companion steps on GPS time from its own
autopilot (SYSTEM_TIME + TIMESYNC, docs/clocks.md). The same flight with right clocks,
for the RMSE comparison, is benchmarks/bench_clocks.py.

Goals: take off and reach the slots within 20 s; accuracy within 15 % of the
lockstep run; LOC and CN detected within 1 s.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import signal
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from fleet_helpers import PAPER

from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.evaluation.runlog import load_run, score_run
from fleettrack.launcher import Fleet, FleetSpec, free_base_port
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.ports import PortPlan
from fleettrack.scenario import load_scenario
from fleettrack.tlog import TlogWriter, read_tlog

pytestmark = [pytest.mark.slow, pytest.mark.fleet, pytest.mark.timeout(300)]
d = mc.dialect
DURATION_S = 40.0
CLOCK_FAULTS = "200/100,-200/-100,150/-100,-150/100,100/50,-100/-50,200/-100,-200/100"
"""Each autopilot's boot clock: offset ms / drift ppm, UAV 1 first."""
LANDING_MARGIN_S = 30.0
"""The simulator runs this much longer than the scored flight: the companions land in it."""
SLOT_TOLERANCE_M = 3.0
REACHED_BY_S = 30.0
"""Slots reached by then, and kept from then on (the 20 s goal has its own test)."""
FAST_LANDING = {"LAND_SPEED": 200.0, "WPNAV_SPEED_DN": 500.0}
"""ArduCopter's upper bounds (cm/s): 20 m down in about 7 s instead of 27 s."""


class GroundWatch:
    """A ground station on every autopilot port: parameters set, positions and heartbeats
    recorded as they arrive (unix time, east, north, altitude; unix time, mode, armed)."""

    def __init__(self, plan: PortPlan, n: int) -> None:
        self.plan, self.n = plan, n
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.mav = d.MAVLink(None, srcSystem=ids.GROUND_SYSTEM, srcComponent=190)
        self.mav.robust_parsing = True
        self.positions: dict[int, list[tuple[float, float, float, float]]] = {
            i: [] for i in range(1, n + 1)}
        self.heartbeats: dict[int, list[tuple[float, int, bool]]] = {
            i: [] for i in range(1, n + 1)}
        self.params: dict[tuple[int, str], float] = {}
        self.interval_acks: dict[int, int] = {i: 0 for i in range(1, n + 1)}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()

    def _send(self, uav: int, msg) -> None:  # noqa: ANN001 - a pymavlink message
        with contextlib.suppress(ConnectionRefusedError):  # the simulator not up yet
            self.sock.sendto(msg.pack(self.mav), ("127.0.0.1", self.plan.autopilot(uav)))

    def _receive(self) -> None:
        heartbeat = self.mav.heartbeat_encode(d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID, 0, 0,
                                              d.MAV_STATE_ACTIVE)
        next_heartbeat = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_heartbeat:  # 1 Hz, as a ground station keeps its link
                next_heartbeat = time.monotonic() + 1.0
                for uav in range(1, self.n + 1):
                    self._send(uav, heartbeat)
            try:
                data = self.sock.recv(65536)
            except (TimeoutError, ConnectionRefusedError):  # refused: not up yet, or gone
                continue
            except OSError:
                return
            now = time.time()
            for m in self.mav.parse_buffer(data) or []:
                src, name = m.get_srcSystem(), m.get_type()
                if not 1 <= src <= self.n:
                    continue
                if name == "LOCAL_POSITION_NED":
                    self.positions[src].append((now, m.y, m.x, -m.z))
                elif name == "HEARTBEAT":
                    armed = bool(m.base_mode & d.MAV_MODE_FLAG_SAFETY_ARMED)
                    self.heartbeats[src].append((now, m.custom_mode, armed))
                elif name == "PARAM_VALUE":
                    pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
                    self.params[(src, pid.rstrip("\0"))] = m.param_value
                elif (name == "COMMAND_ACK" and m.result == d.MAV_RESULT_ACCEPTED
                      and m.command == d.MAV_CMD_SET_MESSAGE_INTERVAL):
                    self.interval_acks[src] += 1

    def _until(self, done, what: str, timeout_s: float, resend) -> None:  # noqa: ANN001
        deadline = time.monotonic() + timeout_s
        while not done():
            assert time.monotonic() < deadline, f"ground station: no {what}"
            resend()
            time.sleep(0.2)  # a reply is awaited; the request is repeated (UDP)

    def set_up(self, timeout_s: float = 30.0) -> None:
        """Fast landing parameters on every vehicle, and on this link LOCAL_POSITION_NED at
        10 Hz, HEARTBEAT as it comes, the other streams off (no load the fleet would not
        have with a ground station on the router)."""
        intervals = {d.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 100_000, **{
            getattr(d, f"MAVLINK_MSG_ID_{name}"): -1 for name in (
                "SYS_STATUS", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD",
                "EXTENDED_SYS_STATE", "BATTERY_STATUS", "HOME_POSITION")}}

        def resend() -> None:
            for i in range(1, self.n + 1):
                for name, value in FAST_LANDING.items():
                    if self.params.get((i, name)) != value:
                        self._send(i, self.mav.param_set_encode(
                            i, ids.AUTOPILOT_COMPONENT, name.encode(), value,
                            d.MAV_PARAM_TYPE_REAL32))
                if self.interval_acks[i] < len(intervals):
                    for msgid, us in intervals.items():
                        self._send(i, self.mav.command_long_encode(
                            i, ids.AUTOPILOT_COMPONENT, d.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                            msgid, us, 0, 0, 0, 0, 0))

        self._until(lambda: all(self.params.get((i, k)) == v for i in range(1, self.n + 1)
                                for k, v in FAST_LANDING.items())
                    and all(self.interval_acks[i] >= len(intervals)
                            for i in range(1, self.n + 1)),
                    "parameter and stream-rate replies", timeout_s, resend)

    def landed_and_disarmed(self, since: float) -> bool:
        return all(
            any(not armed for t, _, armed in self.heartbeats[i] if t > since)
            and self.positions[i] and self.positions[i][-1][3] <= 0.0
            for i in range(1, self.n + 1))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()


@dataclass
class FreeRun:
    out: Path
    score: dict
    positions: dict[int, np.ndarray]  # (unix time, east, north, altitude) per vehicle
    heartbeats: dict[int, list[tuple[float, int, bool]]]
    commands: dict[int, list[tuple[float, int, int]]]  # (unix time, command, result)
    stats: dict[int, dict]
    truth: np.ndarray  # (unix time, east, north)
    start_unix: float
    stopped_unix: float


def _records(tlog: Path) -> list:
    return [r for r in read_tlog(tlog, dialect=d).records if r.ok]


def _truth(records: list) -> np.ndarray:
    rows = [(r.t_us / 1e6, *mc.truth_from_msg(r.msg).x[:2]) for r in records
            if r.msg.get_type() == "FLEET_TRUTH"]
    return np.array(rows)


def _commands(records: list, n: int) -> dict[int, list[tuple[float, int, int]]]:
    """The autopilots' COMMAND_ACKs to their companions, as the tlog recorded them."""
    out: dict[int, list[tuple[float, int, int]]] = {i: [] for i in range(1, n + 1)}
    for r in records:
        m = r.msg
        if (m.get_type() == "COMMAND_ACK" and 1 <= m.get_srcSystem() <= n
                and m.get_srcComponent() == ids.AUTOPILOT_COMPONENT):
            out[m.get_srcSystem()].append((r.t_us / 1e6, m.command, m.result))
    return out


def _first(records: list, until_s: float, path: Path) -> Path:
    """The run's tlog up to its step at `until_s`: the flight before the shutdown."""
    with TlogWriter(path) as tlog:
        for r in records:
            if r.msg.get_type() == "FLEET_TRUTH" and mc.truth_from_msg(r.msg).t_s > until_s + 1e-6:
                break
            tlog.write(r.t_us, r.raw, framed=True)
    return path


@pytest.fixture(scope="module")
def free_run(tmp_path_factory) -> FreeRun:
    out = tmp_path_factory.mktemp("free-run")
    base = free_base_port(8)
    spec = FleetSpec(scenario=PAPER, n=8, out_dir=out, speed=1.0,
                     duration_s=DURATION_S + LANDING_MARGIN_S, base_port=base, gcs=None,
                     mqtt_url=None, lockstep=False,
                     extra_sim_args=("--plain", "--clock-faults", CLOCK_FAULTS),
                     extra_companion_args=("--clock", "free", "--land-timeout", "20"))
    fleet = Fleet(spec)
    watch = GroundWatch(PortPlan(base), 8)
    try:
        fleet.start()
        watch.set_up()
        # the scored flight, then SIGTERM to the companions: each lands its vehicle, exits
        assert fleet.wait(timeout_s=DURATION_S + 60,
                          should_stop=lambda: fleet.sim_time_s >= DURATION_S) == -1, \
            (out / "sim.log").read_text()
        stopped = time.time()
        for p in fleet.companions.values():
            p.send_signal(signal.SIGTERM)
        codes = {f"uav{i}": p.wait(timeout=40) for i, p in fleet.companions.items()}
        deadline = time.monotonic() + 5.0
        while not watch.landed_and_disarmed(stopped) and time.monotonic() < deadline:
            time.sleep(0.1)  # the last heartbeat after touchdown: at most a second away
    finally:
        codes_all = fleet.stop(grace_s=15.0)  # the simulator: SIGTERM, its tlog whole
        watch.close()
    assert all(c == 0 for c in codes.values()), (codes, (out / "uav1.log").read_text()[-3000:])
    assert codes_all["sim"] == 0, (out / "sim.log").read_text()[-3000:]
    records = _records(out / "run.tlog")
    run = load_run(_first(records, DURATION_S, out / "scored.tlog"))
    truth = _truth(records)
    truth = truth[truth[:, 0] <= stopped]
    stats = {i: json.loads((out / f"uav{i}-stats.json").read_text()) for i in range(1, 9)}
    return FreeRun(out, score_run(run), {i: np.array(v) for i, v in watch.positions.items()},
                   watch.heartbeats, _commands(records, 8), stats, truth, float(truth[0, 0]),
                   stopped)


@pytest.fixture(scope="module")
def lockstep_score() -> dict:
    """The same run in lockstep, as its Monte Carlo run 0: a lockstep flight is that run to
    the wire's rounding (tests/test_relay_live.py, test_lagsum_live.py, ...; paper.toml's
    40 s: 0.42418 m flown, 0.42411 m in-process)."""
    sc = dataclasses.replace(load_scenario(PAPER), duration_s=DURATION_S)
    return evaluate(sc, 1, sc.seed)


def _slot_errors(run: FreeRun, uav: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(seconds since the run began, horizontal distance from the true slot, altitude)."""
    tr = run.positions[uav]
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
        accepted = [c for _, c, r in free_run.commands[i] if r == d.MAV_RESULT_ACCEPTED]
        firsts = sorted(set(accepted), key=accepted.index)
        assert firsts[:4] == wanted, (i, firsts)
        phases = [p for _, p in free_run.stats[i]["bringup"]]
        assert phases[:7] == ["request_streams", "wait_health", "set_guided", "arm", "takeoff",
                              "climb", "fly"], (i, phases)


def test_they_take_off_reach_their_slots_and_stay_there(free_run) -> None:
    times = {i: reached_s(free_run, i) for i in range(1, 9)}
    print("slot reached at (s):", times)
    assert all(t is not None and t <= REACHED_BY_S for t in times.values()), times
    for i in range(1, 9):  # and they stay there
        t, err, _ = _slot_errors(free_run, i)
        assert np.median(err[t >= REACHED_BY_S]) < SLOT_TOLERANCE_M, i


def test_they_take_off_and_reach_their_slots_within_20s(free_run) -> None:
    # the setpoints start once off the ground and end the GUIDED takeoff (as ArduCopter's
    # set_destination does): the vehicles climb on their way to the slots
    times = {i: reached_s(free_run, i) for i in range(1, 9)}
    print("slot reached at (s):", times)
    worst = {}
    for i in range(1, 9):  # how far the slot got away during the climb (the vehicles boot
        t, err, _ = _slot_errors(free_run, i)  # under their slots)
        climbing = t <= (times[i] if times[i] is not None else t[-1])
        worst[i] = round(float(err[climbing].max()), 1)
    print("largest horizontal distance from the slot before reaching it (m):", worst)
    assert all(t is not None and t <= 20.0 for t in times.values()), times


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
        _, _, _, alt = free_run.positions[i][-1]
        _, mode, armed = free_run.heartbeats[i][-1]
        assert alt <= 0.0 and not armed and mode == 9, (i, alt, mode, armed)  # LAND, down
        phases = [p for _, p in free_run.stats[i]["bringup"]]
        assert phases[-1] == "done" and phases[phases.index("fly") + 1] == "land", (i, phases)


def test_each_steps_on_gps_time_and_fuses_no_message_at_a_wrong_step(free_run) -> None:
    """Boot clocks 400 ms and 200 ppm apart: each companion's run time, from GPS time,
    is the simulator's within milliseconds (both read CLOCK_MONOTONIC), from round
    trips; no neighbour message is fused in a round of another time."""
    sim = json.loads((free_run.out / "sim-stats.json").read_text())
    assert len(sim["clock_faults"]) == 8
    errors = {}
    for i in range(1, 9):
        tb, core = free_run.stats[i]["timebase"], free_run.stats[i]["core"]
        assert tb["round_trips"] and tb["timesync_used"] >= 20 and tb["gps_resets"] == 0, (i, tb)
        errors[i] = round((tb["run_s"] - (tb["monotonic_s"] - sim["start_monotonic_s"])) * 1e3,
                          2)
        assert core["messages_wrong_step"] == 0, (i, core)
    print("run time error (ms):", errors)
    assert all(abs(e) < 10.0 for e in errors.values()), errors
