"""A companion that always leaves its vehicle safe, against the real simulator.

`python -m sim --plain` (SITL-like autopilots on wall time) and one free-running
`python -m companion` for vehicle 1 of a three-vehicle scenario; the test is the ground:
a station on vehicle 1's autopilot port (as a GCS on SITL's: fast landing parameters,
the vehicle's heartbeats and altitude recorded, the pilot's mode changes sent) and a
listener on the simulator's ground output (`--gcs`), where the companion's STATUSTEXTs
arrive. The companion gets SIGTERM during its bring-up, in flight, and during a restart
of its bring-up (the simulator stopped with SIGSTOP for longer than HEARTBEAT_LOST_S: a
starved machine); each time the vehicle ends landing or landed, never hovering in GUIDED
with no companion. A pilot's LOITER is reported and respected, GUIDED gives the slot
back; a companion of another scenario exits non-zero in one line before it arms.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from companion.bringup import HEARTBEAT_LOST_S
from fleettrack.launcher import free_base_port
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.ports import PortPlan
from fleettrack.scenario import scenario_digest
from fleettrack.tlog import read_tlog
from tests.fleet_helpers import ROOT
from tests.ground_station import GroundStation

pytestmark = [pytest.mark.fleet, pytest.mark.timeout(240)]
d = mc.dialect
N = 3
GUIDED, LOITER, LAND = 4, 5, 9
SCENARIO = (ROOT / "scenarios" / "nominal.toml").read_text().replace("uavs = 8", f"uavs = {N}")


def wait_until(cond: Callable[[], object], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


@dataclass
class Rig:
    out: Path
    plan: PortPlan
    sim: subprocess.Popen
    station: GroundStation  # on vehicle 1's autopilot port
    gcs: GroundStation  # the simulator's ground output
    companion: subprocess.Popen | None = None

    @property
    def log(self) -> Path:
        return self.out / "uav1.log"

    def start_companion(self, scenario: Path | None = None) -> subprocess.Popen:
        with self.log.open("w") as log:
            self.companion = subprocess.Popen(
                [sys.executable, "-m", "companion", "--id", "1", "--scenario",
                 str(scenario or self.out / "scenario.toml"), "--base-port",
                 str(self.plan.base), "--clock", "free", "--land-timeout", "40", "--stats",
                 str(self.out / "uav1-stats.json")],
                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log)
        return self.companion

    def logged(self, text: str) -> bool:
        return self.log.exists() and text in self.log.read_text()

    def command(self, command: int, *params: float) -> None:
        self.station.command(1, command, *params)

    def set_mode(self, custom_mode: int) -> None:
        """The pilot's mode change, as a ground station sends it (until it shows)."""
        def shown() -> bool:
            m = self.station.mode(1)
            if m is not None and m[0] == custom_mode:
                return True
            self.command(d.MAV_CMD_DO_SET_MODE, 1, custom_mode)
            return False

        wait_until(shown, 10.0, f"mode {custom_mode} in the heartbeat")

    def safe_after_exit(self, timeout_s: float = 60.0, early: bool = False
                        ) -> tuple[int, bool, float | None]:
        """Once the companion has exited: the vehicle's mode, arming and altitude. `early`:
        a SIGTERM before its signal handlers (in the imports) ends it as SIGTERM does."""
        assert self.companion is not None
        code = self.companion.wait(timeout=timeout_s)
        assert code == 0 or (early and code == -signal.SIGTERM), self.log.read_text()[-3000:]
        since = time.time()
        wait_until(lambda: self.station.heard_since(1, since), 10.0,
                   "a heartbeat after the companion's exit")
        mode, armed = self.station.heartbeats[1][-1][1:]
        return mode, armed, self.station.alt_m.get(1)


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    (tmp_path / "scenario.toml").write_text(SCENARIO)
    gcs = GroundStation()
    base = free_base_port(N, avoid=(gcs.port,))
    plan = PortPlan(base)
    with (tmp_path / "sim.log").open("w") as log:
        sim = subprocess.Popen(
            [sys.executable, "-m", "sim", "--scenario", str(tmp_path / "scenario.toml"),
             "--plain", "--base-port", str(base), "--gcs", f"udp:127.0.0.1:{gcs.port}",
             "--out", str(tmp_path), "--wait-followers", "0", "--duration", "600"],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log)
    station = GroundStation(plan, 1)
    r = Rig(tmp_path, plan, sim, station, gcs)
    try:
        def set_up() -> bool:  # fast landing; heartbeats and the altitude on this link
            if station.fast_landing(1) and station.interval_acks[1] >= 1:
                return True
            r.command(d.MAV_CMD_SET_MESSAGE_INTERVAL, d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                      200_000)
            return False

        wait_until(set_up, 30.0, "the simulator's parameter and stream replies")
        yield r
    finally:
        for p in (r.companion, sim):
            if p is not None and p.poll() is None:
                os.kill(p.pid, signal.SIGCONT)
                p.terminate()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(timeout=20)
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
        station.close()
        gcs.close()


def _flying(rig: Rig) -> None:
    rig.start_companion()
    wait_until(lambda: rig.logged("-> fly"), 60.0, "the companion flying its slot")
    wait_until(lambda: rig.station.alt_m.get(1, 0.0) > 15.0, 30.0, "the vehicle at altitude")


def _landing_or_landed(mode: int, armed: bool, alt_m: float | None) -> bool:
    return mode == LAND or (not armed and alt_m is not None and alt_m < 0.5)


@pytest.mark.parametrize("when", ["-> takeoff", "-> climb"])
def test_sigterm_in_bring_up_leaves_the_vehicle_landing(rig: Rig, when: str) -> None:
    """SIGTERM as the take-off starts or during the climb (in flight: the pilot's loiter
    test ends with one)."""
    rig.start_companion()
    wait_until(lambda: rig.logged(when), 60.0, f"the bring-up at {when!r}")
    assert rig.companion is not None
    rig.companion.send_signal(signal.SIGTERM)
    mode, armed, alt = rig.safe_after_exit()
    assert _landing_or_landed(mode, armed, alt), (mode, armed, alt)
    assert rig.logged("landing before exit")


def test_sigterm_during_a_restart_of_the_bring_up_lands(rig: Rig) -> None:
    """Heartbeats withheld past HEARTBEAT_LOST_S restart the bring-up; a SIGTERM then
    lands the vehicle, rather than leave it hovering in GUIDED at 20 m."""
    _flying(rig)
    assert rig.station.mode(1) == (GUIDED, True)
    rig.sim.send_signal(signal.SIGSTOP)  # a starved machine: not a heartbeat for seconds
    try:
        wait_until(lambda: rig.logged("fly -> wait_heartbeat"), 4 * HEARTBEAT_LOST_S,
                   "the bring-up's restart")
        assert rig.companion is not None
        rig.companion.send_signal(signal.SIGTERM)
        companion = rig.companion
        wait_until(lambda: rig.logged("landing before exit") or companion.poll() is not None,
                   10.0, "the SIGTERM handled")
    finally:
        rig.sim.send_signal(signal.SIGCONT)
    mode, armed, alt = rig.safe_after_exit()
    assert _landing_or_landed(mode, armed, alt), (mode, armed, alt, rig.log.read_text()[-2000:])


def _setpoints(tlog: Path) -> list[float]:
    """Unix times of the companion's setpoints to its autopilot, as the simulator got them."""
    return [r.t_us / 1e6 for r in read_tlog(tlog, dialect=d).records
            if r.ok and r.msg.get_type().startswith("SET_POSITION_TARGET")
            and r.msg.get_srcSystem() == 1 and r.msg.get_srcComponent() == ids.COMPANION_COMPONENT]


def test_a_pilots_loiter_is_reported_respected_and_guided_gives_the_slot_back(rig: Rig) -> None:
    _flying(rig)
    rig.set_mode(LOITER)
    away = min(t for t, m, _ in rig.station.heartbeats[1] if m == LOITER)
    wait_until(lambda: any("pilot has it in loiter" in text for *_, text in rig.gcs.texts),
               10.0, "the companion's STATUSTEXT at the ground port")
    assert any(src == 1 and comp == ids.COMPANION_COMPONENT for _, src, comp, text
               in rig.gcs.texts if "pilot" in text)
    n_hb = len(rig.station.heartbeats[1])  # the window in which no setpoint may go out:
    wait_until(lambda: len(rig.station.heartbeats[1]) >= n_hb + 3, 10.0, "3 s of LOITER")
    rig.set_mode(GUIDED)
    back = min(t for t, m, _ in rig.station.heartbeats[1] if m == GUIDED and t > away)
    wait_until(lambda: any("guided again" in text for *_, text in rig.gcs.texts), 10.0,
               "the companion's resume STATUSTEXT")
    wait_until(lambda: rig.logged("flying the slot"), 10.0, "the slot taken back")
    n_hb = len(rig.station.heartbeats[1])  # setpoints flow again, to be seen in the tlog
    wait_until(lambda: len(rig.station.heartbeats[1]) >= n_hb + 2, 10.0, "2 s of GUIDED")
    assert rig.companion is not None
    rig.companion.send_signal(signal.SIGTERM)  # in flight, flying its slot
    mode, armed, alt = rig.safe_after_exit()
    assert _landing_or_landed(mode, armed, alt), (mode, armed, alt)
    assert rig.logged("landing before exit")
    rig.sim.send_signal(signal.SIGTERM)
    assert rig.sim.wait(timeout=20) == 0
    sent = _setpoints(rig.out / "run.tlog")
    # none from shortly after the LOITER (the companion hears the heartbeat as the station
    # does, give or take a loaded machine's scheduling) to shortly before GUIDED
    during = [t for t in sent if away + 1.0 < t < back - 0.5]
    assert during == [], (len(during), away, back)
    assert any(t < away for t in sent) and any(t > back + 0.5 for t in sent)
    stats = json.loads((rig.out / "uav1-stats.json").read_text())
    assert stats["counters"]["pilot_overrides"] == 1
    assert stats["counters"]["pilot_returns"] == 1
    assert [p for _, p in stats["bringup"]].count("pilot") == 1


def test_a_companion_of_another_scenario_exits_in_one_line_before_arming(rig: Rig) -> None:
    other = rig.out / "other.toml"
    other.write_text(SCENARIO.replace("uavs = 3", "uavs = 3\n# another world\n").replace(
        "[sensor]", "[sensor]\n# the same but one value\n", 1) + "\n")
    assert scenario_digest(other) == scenario_digest(rig.out / "scenario.toml")  # comments
    text = SCENARIO.replace("duration_s = 120.0", "duration_s = 121.0")
    assert text != SCENARIO
    other.write_text(text)
    proc = rig.start_companion(other)
    code = proc.wait(timeout=60)
    errors = [line for line in rig.log.read_text().splitlines() if "error" in line.lower()]
    assert code != 0 and len(errors) == 1, (code, errors)
    assert errors[0].startswith("error: the simulator flies another scenario than")
    assert not any(armed for _, _, armed in rig.station.heartbeats[1])
    assert "-> arm" not in rig.log.read_text()


TRIALS = int(os.environ.get("LEAVE_SAFE_TRIALS", "4"))
"""SIGTERMs at random moments (LEAVE_SAFE_TRIALS=20 for the issue's figure)."""


@pytest.mark.slow
@pytest.mark.timeout(120 + 60 * TRIALS)
def test_sigterm_at_random_moments_leaves_no_vehicle_flying_unattended(rig: Rig) -> None:
    """One simulator, one companion after another: each gets SIGTERM at a random moment of
    its first 14 s (bring-up, take-off, flight), a third of those in flight first starved
    past HEARTBEAT_LOST_S (the simulator stopped). Left flying unattended: armed, above
    0.5 m and not in LAND once the companion has gone."""
    rng = random.Random(31)
    unattended: list[tuple[int, float, bool, tuple[int, bool, float | None]]] = []
    hit: list[str] = []  # the phase each SIGTERM found
    for k in range(TRIALS):
        wait_until(lambda: rig.station.mode(1) is not None and not rig.station.mode(1)[1],
                   60.0, "the vehicle down and disarmed before the next trial")
        delay, starve = rng.uniform(0.0, 14.0), rng.random() < 1 / 3
        companion = rig.start_companion()
        time.sleep(delay)  # the random moment is the point: nothing to wait for
        starved = starve and rig.logged("-> fly")
        if starved:
            rig.sim.send_signal(signal.SIGSTOP)
        try:
            if starved:
                wait_until(lambda: rig.logged("fly -> wait_heartbeat"), 4 * HEARTBEAT_LOST_S,
                           "the bring-up's restart")
            moves = [line.rsplit("-> ", 1)[1].split()[0] for line in
                     rig.log.read_text().splitlines() if "bring-up:" in line]
            hit.append(("starved " if starved else "") + (moves[-1] if moves else "start"))
            companion.send_signal(signal.SIGTERM)
            wait_until(lambda c=companion: rig.logged("landing before exit") or (
                c.poll() is not None), 10.0, "the SIGTERM handled")
        finally:
            if starved:
                rig.sim.send_signal(signal.SIGCONT)
        state = rig.safe_after_exit(early=True)
        mode, armed, alt = state
        if armed and mode != LAND and alt is not None and alt > 0.5:
            unattended.append((k, delay, starved, state))
            rig.set_mode(LAND)  # the station lands it, for the next trial
        elif armed and mode != LAND:  # armed on the ground: the station disarms it
            rig.command(d.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    print(f"{TRIALS} SIGTERMs at random moments ({', '.join(sorted(hit))}): "
          f"{len(unattended)} vehicles left flying without a companion {unattended}")
    assert unattended == []
