"""A ground station on the simulator's autopilot ports, as a GCS on SITL's: the one the
leave-safe tests and benchmarks/bench_exit_lockstep.py read their vehicles with.

One UDP socket on a free loopback port; a thread records what arrives. From each
vehicle's autopilot (component 1): its heartbeats (unix time, custom mode, armed), its
last relative altitude, the parameter values it reported and its SET_MESSAGE_INTERVAL
acks. From anyone: every STATUSTEXT (unix time, system, component, text), so that the
same class listens on the simulator's ground output (`--gcs`) too.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from typing import Any

from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.ports import PortPlan

d = mc.dialect
FAST_LANDING = {"LAND_SPEED": 200.0, "WPNAV_SPEED_DN": 500.0}
"""ArduCopter's upper bounds (cm/s): 20 m down in seconds."""


class GroundStation:
    """A ground station for vehicles 1..n of `plan` (None: a listener that sends nothing)."""

    def __init__(self, plan: PortPlan | None = None, n: int = 0) -> None:
        self.plan = plan
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port: int = self.sock.getsockname()[1]
        self.mav = d.MAVLink(None, srcSystem=ids.GROUND_SYSTEM, srcComponent=190)
        self.mav.robust_parsing = True
        self.heartbeats: dict[int, list[tuple[float, int, bool]]] = {
            i: [] for i in range(1, n + 1)}
        self.alt_m: dict[int, float] = {}
        self.params: dict[tuple[int, str], float] = {}
        self.interval_acks: dict[int, int] = {i: 0 for i in range(1, n + 1)}
        self.texts: list[tuple[float, int, int, str]] = []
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
            now = time.time()
            msgs: list[Any] = self.mav.parse_buffer(data) or []
            for m in msgs:
                src, comp, name = m.get_srcSystem(), m.get_srcComponent(), m.get_type()
                if name == "STATUSTEXT":
                    text = m.text if isinstance(m.text, str) else m.text.decode()
                    self.texts.append((now, src, comp, text.rstrip("\0")))
                if comp != ids.AUTOPILOT_COMPONENT or src not in self.heartbeats:
                    continue
                if name == "HEARTBEAT":
                    armed = bool(m.base_mode & d.MAV_MODE_FLAG_SAFETY_ARMED)
                    self.heartbeats[src].append((now, m.custom_mode, armed))
                elif name == "GLOBAL_POSITION_INT":
                    self.alt_m[src] = m.relative_alt / 1000.0
                elif name == "PARAM_VALUE":
                    pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
                    self.params[(src, pid.rstrip("\0"))] = m.param_value
                elif (name == "COMMAND_ACK" and m.command == d.MAV_CMD_SET_MESSAGE_INTERVAL):
                    self.interval_acks[src] += 1

    def send(self, uav: int, msg: Any) -> None:
        """`msg` to vehicle `uav`'s autopilot port (dropped while the simulator is not up)."""
        assert self.plan is not None, "a listener sends nothing"
        with contextlib.suppress(ConnectionRefusedError):
            self.sock.sendto(msg.pack(self.mav), ("127.0.0.1", self.plan.autopilot(uav)))

    def hello(self) -> None:
        """A heartbeat to every vehicle: a station the autopilots stream to."""
        hb = d.MAVLink_heartbeat_message(d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
        for uav in self.heartbeats:
            self.send(uav, hb)

    def command(self, uav: int, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(uav, d.MAVLink_command_long_message(uav, ids.AUTOPILOT_COMPONENT, command,
                                                      0, *p))

    def fast_landing(self, uav: int) -> bool:
        """Whether `uav` has FAST_LANDING's parameters; if not, they are sent (again)."""
        if all(self.params.get((uav, k)) == v for k, v in FAST_LANDING.items()):
            return True
        for name, value in FAST_LANDING.items():
            self.send(uav, d.MAVLink_param_set_message(uav, ids.AUTOPILOT_COMPONENT,
                                                       name.encode(), value,
                                                       d.MAV_PARAM_TYPE_REAL32))
        return False

    def mode(self, uav: int) -> tuple[int, bool] | None:
        """The last heartbeat's custom mode and arming."""
        hbs = self.heartbeats[uav]
        return (hbs[-1][1], hbs[-1][2]) if hbs else None

    def heard_since(self, uav: int, since: float) -> bool:
        """A heartbeat from `uav` after unix time `since`."""
        hbs = self.heartbeats[uav]
        return bool(hbs) and hbs[-1][0] > since

    def state_after(self, uav: int, since: float, timeout_s: float = 20.0
                    ) -> tuple[int, bool, float] | None:
        """The vehicle's (mode, armed, relative altitude) from its first heartbeat after
        unix time `since` (greeting it meanwhile); None when none comes in `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.hello()
            if self.heard_since(uav, since):
                _, mode, armed = self.heartbeats[uav][-1]
                return mode, armed, self.alt_m.get(uav, float("nan"))
            time.sleep(0.2)
        return None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()
