"""Process faults on a real fleet: a companion killed and restarted, the simulator killed and
restarted, SIGTERM everywhere.

One fleet (4 followers, so it fits a loaded 2-core machine) lives through the whole story,
in the session fixture `restart_fleet` (tests/test_recorder.py reads its tlogs too):

1. run 1 (sim 1, out/run1): at t ~ 4 s UAV-2 is killed with SIGKILL, then started again;
2. a while after UAV-2's first new estimate, sim 1 is killed with SIGKILL; the test binds the
   dead simulator's hub and autopilot ports and listens to what the companions send;
3. run 2 (sim 2, out/run2): a new simulator re-runs the scenario from t = 0; the companions
   detect the clock reset and start over; after t ~ 8 s it gets SIGTERM, then every companion
   gets SIGTERM, each timed until it exits.
"""

from __future__ import annotations

import json
import re
import select
import shutil
import signal
import socket
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytest

from companion.tracking import LOCKSTEP_GRACE_S
from fleettrack.core.types import FaultKind, VerdictState
from fleettrack.evaluation.runlog import RunRecord, load_run
from fleettrack.launcher import Fleet
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.ports import PortPlan
from tests.fleet_helpers import ROOT, fleet_spec

pytestmark = [pytest.mark.timeout(240), pytest.mark.fleet]

N = 4
KILLED = 2
WAIT_FOR_ALL = ("--wait-followers", "90")
"""The clock starts when every companion is up, however slow a loaded machine starts them."""
SMALL_SCENARIO = (ROOT / "scenarios" / "nominal.toml").read_text().replace(
    "uavs = 8", f"uavs = {N}").replace("score_from_s = 20.0", "score_from_s = 2.0")


def small_scenario(directory: Path, text: str = SMALL_SCENARIO) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "small.toml"
    path.write_text(text)
    return path


def wait_until(cond, timeout_s: float, fleet: Fleet | None = None, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        if fleet is not None:
            fleet.poll_tap()
        time.sleep(0.02)


def wait_sim_time(fleet: Fleet, t_s: float, timeout_s: float = 90.0) -> float:
    wait_until(lambda: fleet.sim_time_s >= t_s, timeout_s, fleet, f"sim time {t_s} s")
    return fleet.sim_time_s


def time_to_exit(proc, stats: Path, timeout_s: float = 10.0) -> tuple[float, float]:
    """Send SIGTERM: seconds until the process is gone, and until it had written `stats`."""
    t0 = time.time()
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=timeout_s)
    gone = time.time() - t0
    return gone, stats.stat().st_mtime - t0


def first_tick_logged(log: Path) -> float | None:
    """The restarted companion logs the time of the first clock tick it joins at."""
    try:
        m = re.search(r"first clock tick at t=([0-9.]+) s", log.read_text(errors="replace"))
    except OSError:
        return None
    return float(m.group(1)) if m else None


@dataclass
class Listened:
    """What reached the dead simulator's ports, by (system, message type)."""

    counts: dict[tuple[int, str], int] = field(default_factory=dict)
    steps: dict[tuple[int, str], list[int]] = field(default_factory=dict)  # step times, ms
    verdicts: list[tuple[int, int, int]] = field(default_factory=list)  # (reporter, kind, state)
    statustext: list[str] = field(default_factory=list)


STEP_MS = {"SET_POSITION_TARGET_LOCAL_NED": lambda m: m.time_boot_ms,
           "FLEET_ESTIMATE": lambda m: round(m.time_usec / 1000)}
"""The step time (ms) a companion's setpoint or estimate carries."""


def listen(ports: list[int], seconds: float,
           settle_s: float = LOCKSTEP_GRACE_S + 0.9) -> Listened:
    """Bind `ports` and decode what arrives. Messages of the first `settle_s` are not
    counted. The step under way when the sim died may still end, however late a loaded
    machine runs it (its dead-hub guard, LOCKSTEP_GRACE_S, ends its rounds, then its
    estimate and setpoint go out), so the step times of setpoints and estimates are kept
    from the start (`steps`): no step after that one. Verdicts and status texts are kept
    from the start too: each is said once, whenever the companion notices the simulator
    is gone."""
    socks = []
    for p in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", p))
        socks.append(s)
    codec = mc.Codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT)
    out = Listened()
    start = time.monotonic()
    deadline = start + seconds
    try:
        while (left := deadline - time.monotonic()) > 0:
            ready, _, _ = select.select(socks, [], [], left)
            for s in ready:
                data = s.recv(65536)
                settled = time.monotonic() - start >= settle_s
                for m in codec.decode(data):
                    step_ms = STEP_MS.get(m.get_type())
                    if step_ms is not None:
                        out.steps.setdefault((m.get_srcSystem(), m.get_type()), []).append(
                            step_ms(m))
                    if settled:
                        key = (m.get_srcSystem(), m.get_type())
                        out.counts[key] = out.counts.get(key, 0) + 1
                    if m.get_type() == "FLEET_VERDICT":
                        out.verdicts.append((m.reporter, m.kind, m.state))
                    elif m.get_type() == "STATUSTEXT":
                        out.statustext.append(m.text)
    finally:
        for s in socks:
            s.close()
    return out


def errors(run: RunRecord, uav: int, t_from: float, t_to: float = np.inf) -> np.ndarray:
    """|estimate - truth| of `uav`'s published estimates with t_from <= t < t_to."""
    sel = (run.t_s >= t_from) & (run.t_s < t_to)
    err = np.linalg.norm(run.est_x[sel, uav - 1, :2] - run.truth[sel, :2], axis=-1)
    return err[~np.isnan(err)]


def rmse(run: RunRecord, uav: int, t_from: float, t_to: float = np.inf) -> float:
    e = errors(run, uav, t_from, t_to)
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


@dataclass
class RestartStory:
    out: Path
    killed_at_s: float = 0.0
    restarted_at_s: float = 0.0
    rejoined_at_s: float = 0.0  # the restarted companion's first clock tick
    sim_killed_at_s: float = 0.0
    listened: Listened | None = None
    sim2_stopped_at_s: float = 0.0
    exit_s: dict[str, float] = field(default_factory=dict)  # SIGTERM -> process gone
    stats_s: dict[str, float] = field(default_factory=dict)  # SIGTERM -> stats written
    codes: dict[str, int | None] = field(default_factory=dict)

    @property
    def run1(self) -> Path:
        return self.out / "run1"

    @property
    def run2(self) -> Path:
        return self.out / "run2"


_FLOWN: dict[str, RestartStory] = {}
"""The story, once flown: tests/test_recorder.py takes this fixture too."""


@pytest.fixture(scope="session")
def restart_fleet(tmp_path_factory: pytest.TempPathFactory) -> RestartStory:
    if "story" not in _FLOWN:
        _FLOWN["story"] = _fly_story(tmp_path_factory)
    return _FLOWN["story"]


def _fly_story(tmp_path_factory: pytest.TempPathFactory) -> RestartStory:
    out = tmp_path_factory.mktemp("restarts")
    story = RestartStory(out)
    scenario = small_scenario(out)
    spec = fleet_spec(story.run1, scenario=scenario, duration_s=600.0, speed=10.0,
                      extra_sim_args=WAIT_FOR_ALL)
    plan = PortPlan(spec.base_port)
    fleet = Fleet(spec)
    try:
        fleet.start()
        story.killed_at_s = wait_sim_time(fleet, 4.0)
        fleet.kill_companion(KILLED)
        story.restarted_at_s = wait_sim_time(fleet, story.killed_at_s + 2.0)
        shutil.copy(story.run1 / f"uav{KILLED}.log", story.out / f"uav{KILLED}-first.log")
        fleet.start_companion(KILLED)
        log = story.run1 / f"uav{KILLED}.log"
        wait_until(lambda: first_tick_logged(log) is not None, 60.0, fleet,
                   "the restarted companion's first tick")
        story.rejoined_at_s = first_tick_logged(log) or 0.0
        # the tlog loses up to its last flush interval (0.5 s wall) when the sim is killed
        story.sim_killed_at_s = wait_sim_time(fleet, story.rejoined_at_s + 12.0)
        assert fleet.sim is not None
        fleet.sim.kill()
        fleet.sim.wait(timeout=5)
        story.listened = listen([plan.hub] + [plan.autopilot(i) for i in range(1, N + 1)], 4.0)
        # a new simulator: the same scenario from t = 0, recorded in run2
        story.run2.mkdir()
        fleet.spec = replace(spec, out_dir=story.run2)
        fleet.poll_tap()  # drain what sim 1 sent before it died: the new clock starts at 0
        fleet.sim_time_s = 0.0
        fleet.start_sim()
        story.sim2_stopped_at_s = wait_sim_time(fleet, 8.0, timeout_s=60.0)
        story.exit_s["sim"], story.stats_s["sim"] = time_to_exit(
            fleet.sim, story.run2 / "sim-stats.json")
        for i, p in fleet.companions.items():
            story.exit_s[f"uav{i}"], story.stats_s[f"uav{i}"] = time_to_exit(
                p, story.run1 / f"uav{i}-stats.json")
    finally:
        story.codes = fleet.stop()
    (out / "story.json").write_text(json.dumps({  # the figures, for the README table
        k: getattr(story, k) for k in ("killed_at_s", "restarted_at_s", "rejoined_at_s",
                                       "sim_killed_at_s", "sim2_stopped_at_s", "exit_s",
                                       "stats_s", "codes")}, indent=2))
    return story


def _stats(directory: Path, uav: int) -> dict:
    return json.loads((directory / f"uav{uav}-stats.json").read_text())


# -- a companion killed with SIGKILL and restarted -----------------------------------


def test_neighbours_flag_the_killed_companion_within_1s(restart_fleet: RestartStory) -> None:
    s = restart_fleet
    run = load_run(s.run1 / "run.tlog")
    cn = [(r, t) for t, r, k, st, _s, p in run.verdicts
          if k is FaultKind.CN and st is VerdictState.DETECTED and p == KILLED]
    assert sorted(r for r, _ in cn) == [1, 3], run.verdicts
    # The kill's simulation time is the companion's last estimate in the record: the
    # launcher's reading before the kill lags the simulator by a GCS period (0.25 s) and
    # by however long a loaded machine takes from that reading to the kill, ten times
    # over at speed 10.
    spoke = run.t_s[~np.isnan(run.est_x[:, KILLED - 1, 0]) & (run.t_s < s.restarted_at_s)]
    silent_from = float(spoke[-1])
    for _, t in cn:
        assert silent_from < t <= silent_from + 1.0, (cn, silent_from, s.killed_at_s)
    cleared = [(r, t) for t, r, k, st, _s, p in run.verdicts
               if k is FaultKind.CN and st is VerdictState.CLEARED and p == KILLED]
    assert sorted(r for r, _ in cleared) == [1, 3]  # taken back once it talks again
    for _, t in cleared:
        assert s.rejoined_at_s <= t <= s.rejoined_at_s + 1.0


def test_the_fleet_keeps_tracking_while_one_is_dead(restart_fleet: RestartStory) -> None:
    s = restart_fleet
    run = load_run(s.run1 / "run.tlog")
    for uav in range(1, N + 1):
        if uav != KILLED:
            assert rmse(run, uav, 2.0, s.sim_killed_at_s - 0.5) < 1.0, uav
            # an estimate for every step while UAV-2 was away
            sel = (run.t_s > s.killed_at_s + 0.5) & (run.t_s < s.rejoined_at_s)
            assert not np.isnan(run.est_x[sel, uav - 1, 0]).any(), uav


def test_restarted_companion_converges_within_5s(restart_fleet: RestartStory) -> None:
    s = restart_fleet
    run = load_run(s.run1 / "run.tlog")
    first = run.t_s[~np.isnan(run.est_x[:, KILLED - 1, 0]) & (run.t_s > s.restarted_at_s)][0]
    assert first == pytest.approx(s.rejoined_at_s, abs=0.25)
    late = errors(run, KILLED, first + 5.0)
    assert late.size >= 15, late.size
    # back to the fleet's accuracy: RMSE under 1 m, like its neighbours over the same time
    assert rmse(run, KILLED, first + 5.0) < 1.0
    for uav in (1, 3):
        assert rmse(run, KILLED, first + 5.0) < 1.5 * rmse(run, uav, first + 5.0)
    assert late.max() < 2.0
    # no false alarm of its own at the late start: no LOC, no CN against live neighbours
    own = [(t, k, p) for t, r, k, st, _s, p in run.verdicts
           if r == KILLED and st is VerdictState.DETECTED and t >= s.restarted_at_s]
    assert own == []
    first_life = (s.out / f"uav{KILLED}-first.log").read_text()
    assert "first clock tick" not in first_life  # the first life started at t = 0


# -- the simulator killed with SIGKILL, then started again ------------------------------


def test_companions_hold_their_setpoint_and_report_the_lost_simulator(
        restart_fleet: RestartStory) -> None:
    heard = restart_fleet.listened
    assert heard is not None
    for uav in range(1, N + 1):
        assert heard.counts.get((uav, "HEARTBEAT"), 0) >= 2, heard.counts  # still alive
        # held: at most the step under way when the sim died ends, and no step after it
        setpoints = heard.steps.get((uav, "SET_POSITION_TARGET_LOCAL_NED"), [])
        estimates = heard.steps.get((uav, "FLEET_ESTIMATE"), [])
        assert len(setpoints) <= 1 and len({*setpoints, *estimates}) <= 1, (
            uav, setpoints, estimates)
        assert (uav, int(FaultKind.PROCESS), int(VerdictState.DETECTED)) in heard.verdicts
    assert sum("simulator lost" in t for t in heard.statustext) == N
    for uav in range(1, N + 1):
        st = _stats(restart_fleet.run1, uav)  # written on SIGTERM at the very end
        assert st["counters"]["sim_lost"] >= 1 and st["counters"]["sim_resumed"] >= 1
        assert st["counters"]["clock_resets"] == 1
        assert st["internal_errors"] == 0
        process = [v for v in st["verdicts"] if v["kind"] == "PROCESS"]
        assert [v["state"] for v in process][:2] == ["DETECTED", "CLEARED"]


def test_companions_resume_with_a_restarted_simulator(restart_fleet: RestartStory) -> None:
    run = load_run(restart_fleet.run2 / "run.tlog")
    for uav in range(1, N + 1):
        published = run.t_s[~np.isnan(run.est_x[:, uav - 1, 0])]
        assert published.size > 0 and published[0] <= 0.5, uav  # back within a few ticks
        assert rmse(run, uav, 2.0) < 1.0, uav
    # FDI is quiet after the reset: the new run's clock starts every detector afresh
    alarms = [v for v in run.verdicts if v[3] is VerdictState.DETECTED
              and v[2] in (FaultKind.LOC, FaultKind.CN, FaultKind.SENSOR)]
    assert alarms == []


# -- SIGTERM: clean and quick -------------------------------------------------------


def test_sigterm_exits_cleanly_within_1s(restart_fleet: RestartStory) -> None:
    s = restart_fleet
    assert set(s.exit_s) == {"sim", *(f"uav{i}" for i in range(1, N + 1))}
    for name, seconds in s.stats_s.items():  # the shutdown itself: stop, stats, tlog closed
        assert seconds < 1.0, (name, seconds)
    # the process gone, interpreter teardown (scipy & co.) included: 0.15-0.6 s measured
    # on a 2-core machine at load 11; heavier load (this suite's own fleets) stretches it
    assert max(s.exit_s.values()) < 3.0, s.exit_s
    assert s.codes == {**{f"uav{i}": 0 for i in range(1, N + 1)}, "sim": 0}
    sim = json.loads((s.run2 / "sim-stats.json").read_text())
    assert not sim["finished"] and sim["steps_run"] >= 80
