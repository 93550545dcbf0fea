"""Lockstep companions leave their vehicles safe too, with no --land-on-exit.

A three-vehicle lockstep fleet (the launcher's, as `fleettrack up` runs it), and a ground
station on the vehicles' autopilot ports (fast landing parameters, heartbeats and
altitudes recorded). Companion 1 gets SIGTERM and companion 2 SIGINT while they fly
their slots: each lands and disarms its vehicle before it exits. Then the whole fleet is
stopped at once, the simulator with it: the last companion exits promptly, without
waiting for a landing of a vehicle that stopped with its simulator.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from fleettrack.launcher import Fleet, FleetSpec, free_base_port, stop_grace_s
from fleettrack.mavlink import codec as mc
from fleettrack.ports import PortPlan
from tests.fleet_helpers import ROOT
from tests.ground_station import GroundStation

pytestmark = [pytest.mark.fleet, pytest.mark.timeout(180)]
d = mc.dialect
N = 3
LAND = 9
SCENARIO = (ROOT / "scenarios" / "nominal.toml").read_text().replace("uavs = 8", f"uavs = {N}")


def wait_until(cond: Callable[[], object], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_lockstep_companions_land_on_sigterm_and_sigint_and_a_fleet_stop_is_prompt(
        tmp_path: Path) -> None:
    (tmp_path / "scenario.toml").write_text(SCENARIO)
    spec = FleetSpec(scenario=tmp_path / "scenario.toml", n=N, out_dir=tmp_path / "run",
                     speed=4.0, duration_s=400.0, base_port=free_base_port(N), gcs=None)
    fleet = Fleet(spec)
    station = GroundStation(PortPlan(spec.base_port), N)
    try:
        fleet.start()
        for uav in (1, 2):
            wait_until(lambda u=uav: station.fast_landing(u), 60.0, f"uav{uav}'s parameters")
        for uav, sig in ((1, signal.SIGTERM), (2, signal.SIGINT)):
            log = spec.out_dir / f"uav{uav}.log"
            wait_until(lambda lg=log: lg.exists() and "-> fly" in lg.read_text(), 60.0,
                       f"companion {uav} flying its slot")
            wait_until(lambda u=uav: station.alt_m.get(u, 0.0) > 15.0, 30.0, "at altitude")
            p = fleet.companions[uav]
            p.send_signal(sig)
            assert p.wait(timeout=40) == 0, log.read_text()[-2000:]
            since = time.time()
            wait_until(lambda u=uav, t=since: station.heard_since(u, t), 10.0,
                       "a heartbeat after the exit")
            _, mode, armed = station.heartbeats[uav][-1]
            assert not armed and station.alt_m[uav] < 0.5, (uav, mode, station.alt_m[uav])
            assert "landing before exit" in log.read_text()
        # the whole fleet at once, the simulator with it: no landing waited for
        t0 = time.monotonic()
        codes = fleet.stop(grace_s=stop_grace_s(N))
        took_s = time.monotonic() - t0
        assert codes["uav3"] == 0 and codes["sim"] == 0, codes
        assert took_s < stop_grace_s(N), took_s
        assert "the simulator ended its run" in (spec.out_dir / "uav3.log").read_text()
        print(f"fleet stop: {took_s:.2f} s")
    finally:
        fleet.stop(grace_s=5.0)
        station.close()
