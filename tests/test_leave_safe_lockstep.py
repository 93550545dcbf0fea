"""Lockstep companions leave their vehicles safe too, with no --land-on-exit.

A three-vehicle lockstep fleet (the launcher's, as `fleettrack up` runs it), and a ground
station on the vehicles' autopilot ports (fast landing parameters, heartbeats and
altitudes recorded). Companion 1 gets SIGTERM and companion 2 SIGINT while they fly
their slots: each lands and disarms its vehicle before it exits. Then the whole fleet is
stopped at once, the simulator with it: the last companion exits promptly, without
waiting for a landing of a vehicle that stopped with its simulator.
"""

from __future__ import annotations

import contextlib
import signal
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from fleettrack.launcher import Fleet, FleetSpec, free_base_port, stop_grace_s
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.ports import PortPlan
from tests.fleet_helpers import ROOT

pytestmark = [pytest.mark.fleet, pytest.mark.timeout(180)]
d = mc.dialect
N = 3
LAND = 9
FAST_LANDING = {"LAND_SPEED": 200.0, "WPNAV_SPEED_DN": 500.0}
SCENARIO = (ROOT / "scenarios" / "nominal.toml").read_text().replace("uavs = 8", f"uavs = {N}")


def wait_until(cond: Callable[[], object], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


class Station:
    """A ground station on every autopilot port: each vehicle's last heartbeat (custom
    mode, armed), relative altitude and parameters."""

    def __init__(self, plan: PortPlan) -> None:
        self.plan = plan
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.mav = d.MAVLink(None, srcSystem=ids.GROUND_SYSTEM, srcComponent=190)
        self.mav.robust_parsing = True
        self.mode: dict[int, tuple[float, int, bool]] = {}
        self.alt_m: dict[int, float] = {}
        self.params: dict[tuple[int, str], float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except (TimeoutError, ConnectionRefusedError):
                continue
            except OSError:
                return
            for m in self.mav.parse_buffer(data) or []:
                src, name = m.get_srcSystem(), m.get_type()
                if m.get_srcComponent() != ids.AUTOPILOT_COMPONENT:
                    continue
                if name == "HEARTBEAT":
                    armed = bool(m.base_mode & d.MAV_MODE_FLAG_SAFETY_ARMED)
                    self.mode[src] = (time.monotonic(), m.custom_mode, armed)
                elif name == "GLOBAL_POSITION_INT":
                    self.alt_m[src] = m.relative_alt / 1000.0
                elif name == "PARAM_VALUE":
                    pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
                    self.params[(src, pid.rstrip("\0"))] = m.param_value

    def send(self, uav: int, msg: object) -> None:
        with contextlib.suppress(ConnectionRefusedError):
            self.sock.sendto(msg.pack(self.mav),  # type: ignore[attr-defined]
                             ("127.0.0.1", self.plan.autopilot(uav)))

    def fast_landing(self, uav: int) -> bool:
        if all(self.params.get((uav, k)) == v for k, v in FAST_LANDING.items()):
            return True
        for name, value in FAST_LANDING.items():
            self.send(uav, d.MAVLink_param_set_message(uav, ids.AUTOPILOT_COMPONENT,
                                                       name.encode(), value,
                                                       d.MAV_PARAM_TYPE_REAL32))
        return False

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()


def test_lockstep_companions_land_on_sigterm_and_sigint_and_a_fleet_stop_is_prompt(
        tmp_path: Path) -> None:
    (tmp_path / "scenario.toml").write_text(SCENARIO)
    spec = FleetSpec(scenario=tmp_path / "scenario.toml", n=N, out_dir=tmp_path / "run",
                     speed=4.0, duration_s=400.0, base_port=free_base_port(N), gcs=None)
    fleet = Fleet(spec)
    station = Station(PortPlan(spec.base_port))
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
            since = time.monotonic()
            wait_until(lambda u=uav, t=since: station.mode.get(u, (0.0,))[0] > t, 10.0,
                       "a heartbeat after the exit")
            _, mode, armed = station.mode[uav]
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
