"""The ground/target simulator process: a thin asyncio shell around pure objects.

Per step of the simulation clock it advances the simulated autopilots
(`fleettrack.sim.autopilot`), sends each follower its observation (FOLLOW_TARGET
as the follower's sensor) and its autopilot's telemetry (in lockstep: the
companion's clock tick), and records the truth. Every follower-to-follower
estimate passes the hub socket, where `fleettrack.sim.hub.Hub` decides whether
and when it reaches each neighbour and keeps the lockstep barrier. Live fault
commands go to `fleettrack.sim.faultbook.FaultBook`.

Each autopilot port streams to whoever talks to it, as SITL does, with a codec
(sequence counter) per link. The ground port sends every vehicle's and the
target's telemetry to `--gcs` and takes commands back from whoever sends to it:
each message goes to the vehicle it addresses, and the replies to its sender.

What the tlog holds (sim-stats.json reconciles with it): every message sent on
a follower link (sensors, autopilot streams, command acks) and the target's
GLOBAL_POSITION_INT to the ground, every record-only message (run header,
fault labels and commands, link drops, the closing STATUSTEXT), and every
message received on the hub and on the companion links of the autopilot
ports. For each type, tlog count = sent - sent_unrecorded + received.
`sent_unrecorded` holds the ground link's vehicle telemetry and the target's
HEARTBEAT, and the hub's FLEET_SYNC announcements. Traffic of other peers (a
ground station on an autopilot or the ground port) is counted in `peers`,
not recorded. Forwarded estimates are not recorded again:
forwarded = routed FLEET_ESTIMATEs x 2 neighbours - FLEET_DROP records.
On SIGTERM the run ends with a closing STATUSTEXT (`ids.RUN_END_STATUSTEXT_ID`)
and the tlog is flushed and fsynced.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from fleettrack.core.link import LinkEmulator, LiveFaults, decide_observation
from fleettrack.evaluation.world import World
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.mavlink.geo import Home
from fleettrack.runtime import resolve_udp, run_until_stopped, udp_socket
from fleettrack.scenario import Scenario
from fleettrack.sim.autopilot import CopterService
from fleettrack.sim.faultbook import FaultBook
from fleettrack.sim.hub import Dropped, Forward, Hub, Sync
from fleettrack.sim.vehicle import Vehicle
from fleettrack.tlog.writer import TlogWriter
from sim import records
from sim.config import SimConfig
from sim.outbox import Outbox
from sim.pacing import CATCH_UP_S, Pacer
from sim.stats import stats_of

if TYPE_CHECKING:
    from fleettrack.telemetry.topics import FaultCommand

log = logging.getLogger(__name__)
dialect = mc.dialect
Addr = tuple[str, int]

GLOBAL_POSITION_EVERY = 5
"""Lockstep: GLOBAL_POSITION_INT to the companion every 5th step, LOCAL_POSITION_NED every step."""

TARGET_COMPONENT = dialect.MAV_COMP_ID_USER1
"""The target's component on the ground link: not 1 (an autopilot) so that tools see no vehicle."""


class _Endpoint(asyncio.DatagramProtocol):
    def __init__(self, on_datagram: Callable[[bytes, Any], None]):
        self.on_datagram = on_datagram

    def datagram_received(self, data: bytes, addr: Any) -> None:
        try:
            self.on_datagram(data, addr)
        except Exception:  # a bug must not stop the socket: log it and go on
            log.exception("error handling a datagram from %s", addr)

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable: peer not up yet
        log.debug("udp error: %s", exc)


class Ground:
    def __init__(self, cfg: SimConfig, scenario: Scenario, world: World, writer: TlogWriter,
                 signing_key: bytes | None = None, telemetry: Any = None):
        self.cfg, self.sc, self.world, self.writer = cfg, scenario, world, writer
        self.key, self.telemetry = signing_key, telemetry
        self.n, self.dt, self.steps = scenario.n_uavs, scenario.dt_s, world.steps
        self.home = Home(scenario.home.lat_deg, scenario.home.lon_deg, scenario.home.alt_m)
        self.live = LiveFaults()
        link = LinkEmulator(world.link_ok[0], self.n, scenario.fusion.rounds,
                            scenario.links.latency_ms / 1e3, scenario.links.jitter_ms / 1e3,
                            seed=(cfg.seed or scenario.seed) + 7919 * cfg.run, live=self.live)
        self.hub = Hub(self.n, link, self.dt, cfg.lockstep)
        self.book = FaultBook(self.n, len(scenario.faults), self.live)
        fleet = ids.fleet_systems(self.n)

        def codec(system: int, component: int, hub: bool = False) -> mc.Codec:
            return mc.Codec(system, component, signing_key=signing_key, allowed_systems=fleet,
                            light_estimates=hub)

        self.ground = codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT, hub=True)
        self.target = mc.Codec(ids.TARGET_SYSTEM, TARGET_COMPONENT)
        self.sensors = {i: codec(i, ids.SENSOR_COMPONENT) for i in self._uavs()}
        self.autopilot_codecs = {i: codec(i, ids.AUTOPILOT_COMPONENT) for i in self._uavs()}
        self.services: dict[int, CopterService] = {}
        truth0 = world.truth[0, 0]
        alt = 20.0
        for i in self._uavs():
            angle = 2.0 * math.pi * (i - 1) / self.n
            e = truth0[0] + scenario.radius_m * math.cos(angle)
            n = truth0[1] + scenario.radius_m * math.sin(angle)
            v = Vehicle((e, n, 0.0)) if cfg.plain else Vehicle.flying((e, n, alt))
            self.services[i] = CopterService(i, v, self.home)
        self.t_s, self.step = 0.0, -1
        self.sent: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self.sent_unrecorded: Counter[str] = Counter()
        self.peers: Counter[str] = Counter()
        self.records = self.unrecordable = 0
        self._out = Outbox()
        self._hub: asyncio.DatagramTransport | None = None
        self._gnd: asyncio.DatagramTransport | None = None
        self._ap: dict[int, asyncio.DatagramTransport] = {}
        self._addr: dict[int, Addr] = {}
        self._links: dict[tuple[int, Any], mc.Codec] = {}  # (uav, peer) -> its own codec
        self._gcs_links: dict[Addr, None] = {}
        self._rx = mc.Codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT)
        self._fault_on = [False] * len(scenario.faults)
        self._fault_off = [False] * len(scenario.faults)
        self.stop = asyncio.Event()
        self.finished = False
        self._barrier = asyncio.Event()
        self.barrier_timeouts = 0
        self.pacer: Pacer | None = None
        self.wall_s = 0.0
        self.cpu_at_start_s = time.process_time()

    def _uavs(self) -> range:
        return range(1, self.n + 1)

    @property
    def joined(self) -> dict[int, float]:
        return self.hub.joined

    @property
    def live_faults(self) -> dict[tuple[Any, ...], tuple[int, Any, float]]:
        return self.book.active

    # -- plumbing ---------------------------------------------------------------

    def _record(self, raw: bytes, t_us: int | None = None) -> None:
        try:
            self.writer.write(int(time.time() * 1e6) if t_us is None else t_us, raw, framed=True)
            self.records += 1
        except ValueError:
            self.unrecordable += 1

    def _send(self, codec: mc.Codec, msg: Any, addr: Addr | None,
              tr: asyncio.DatagramTransport | None = None, record: bool = True) -> None:
        raw = codec.encode(msg, now_s=time.time() if codec.signing else None)
        name = msg.get_type()
        if record:
            self._record(raw)
        else:
            self.sent_unrecorded[name] += 1
        self.sent[name] += 1
        tr = tr or self._hub
        if addr is not None and tr is not None:
            self._out.queue(tr, addr, raw)

    def _record_only(self, msg: Any) -> None:
        self._send(self.ground, msg, None)

    def _link_codec(self, uav: int, peer: Any) -> mc.Codec:
        c = self._links.get((uav, peer))
        if c is None:  # a ground station's link: unsigned, its own sequence
            c = self._links[(uav, peer)] = mc.Codec(uav, ids.AUTOPILOT_COMPONENT)
        return c

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        for i in self._uavs():
            host = self.cfg.uav_address(i)
            try:
                self._addr[i] = await resolve_udp(host, self.cfg.ports.companion(i), attempts=50)
            except OSError:
                raise OSError(f"cannot resolve companion host {host!r} for UAV {i}") from None
        if self.cfg.gcs is not None:
            try:  # resolved once: a hostname in sendto would be a lookup per datagram
                self._gcs_links[await resolve_udp(*self.cfg.gcs, attempts=1)] = None
            except OSError as exc:
                log.warning("ground output %s:%d off: cannot resolve (%s)", *self.cfg.gcs, exc)
        bind = self.cfg.bind
        self._hub, _ = await loop.create_datagram_endpoint(
            lambda: _Endpoint(self._on_hub), sock=udp_socket(bind, self.cfg.ports.hub))
        self._gnd, _ = await loop.create_datagram_endpoint(
            lambda: _Endpoint(self._on_ground), sock=udp_socket(bind, self.cfg.ground_port))
        for i in self._uavs():
            self._ap[i], _ = await loop.create_datagram_endpoint(
                lambda i=i: _Endpoint(lambda d, a: self._on_autopilot(i, d, a)),
                sock=udp_socket(bind, self.cfg.ports.autopilot(i)))

    def close(self) -> None:
        for tr in [self._hub, self._gnd, *self._ap.values()]:
            if tr is not None:
                tr.close()

    # -- the run ----------------------------------------------------------------

    async def run(self) -> None:
        await self.open()
        tasks = {"clock": self._clock}
        if self.telemetry is not None:
            tasks["telemetry"] = self.telemetry.run
        try:
            for msg in records.header_msgs(self._header()):
                self._record_only(msg)
            await run_until_stopped(self.stop, tasks)
        finally:
            self._finish()
            self.close()

    def _header(self) -> dict[str, Any]:
        from pathlib import Path
        cfg = self.cfg
        return {"fleettrack": 1, "scenario": self.sc.name,
                "scenario_toml": Path(cfg.scenario_path).read_text(encoding="utf-8"),
                "seed": cfg.seed if cfg.seed is not None else self.sc.seed, "run": cfg.run,
                "speed": cfg.speed, "duration_s": self.steps * self.dt,
                "target_from": cfg.target_from, "target_sysid": cfg.target_sysid}

    async def _clock(self) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.cfg.wait_followers_s
        while len(self.joined) < self.n and loop.time() < deadline and not self.stop.is_set():
            await asyncio.sleep(0.05)
        missing = [i for i in self._uavs() if i not in self.joined]
        if missing:
            log.warning("starting without UAV %s (no heartbeat yet)", missing)
        start = loop.time()
        self.cpu_at_start_s = time.process_time()
        period = self.dt / self.cfg.speed
        # lockstep: a slow stretch is made up, a long wait for a silent follower is not;
        # free-running: the world keeps wall time
        self.pacer = Pacer(period, start, CATCH_UP_S if self.cfg.lockstep else None)
        for k in range(self.steps):
            wait = self.pacer.wait(loop.time())
            if wait > 0:
                await asyncio.sleep(wait)
            self._barrier.clear()
            self.hub.begin_step(k)
            self._tick(k)
            if self.cfg.lockstep and not self.hub.complete:
                try:
                    async with asyncio.timeout(self.cfg.lockstep_timeout_s):
                        while not self.hub.complete:
                            self._barrier.clear()
                            await self._barrier.wait()
                except TimeoutError:
                    self.barrier_timeouts += 1
            if self.cfg.lockstep:
                for i in self.hub.end_step():
                    log.warning("UAV %d silent for several steps: the clock no longer waits", i)
        self.wall_s = loop.time() - start
        self.finished = True
        await asyncio.sleep(min(1.0, max(0.05, 3 * period)))  # the last estimates arrive
        self.stop.set()

    def _tick(self, k: int) -> None:
        t = float(self.world.t_s[k])
        dt, self.t_s, self.step = t - self.t_s, t, k
        self._labels(t)
        truth = self.world.truth[0, k]
        self._record_only(mc.truth_msg(t, _truth4(truth), self.home))
        for i in self._uavs():
            srv, tr, addr = self.services[i], self._ap[i], self._addr[i]
            for _ in range(2):
                srv.vehicle.step(dt / 2.0, t)
            for raw in self.hub.take_held(i):  # last step's finals, ahead of the tick
                self._out.queue(tr, addr, raw)
            z = decide_observation(bool(self.world.delivered[0, k, i - 1]),
                                   tuple(self.world.z[0, k, i - 1]), i, self.live)
            if z is not None:
                lat, lon, alt = self.home.from_enu(z[0], z[1], 0.0)
                var = tuple(float(v) for v in self.world.var_m2[i - 1])
                self._send(self.sensors[i], mc.follow_target_msg(t, lat, lon, alt, var), addr, tr)
            c = self.autopilot_codecs[i]
            if self.cfg.plain:
                names = srv.link(addr).due(t)
            else:  # the lockstep companion's clock: a tick every step
                names = ["LOCAL_POSITION_NED"] + ["GLOBAL_POSITION_INT"] * (
                    k % GLOBAL_POSITION_EVERY == 0) + ["HEARTBEAT"] * (k % 10 == 0)
            for name in reversed(names):
                self._send(c, srv.build(name, t), addr, tr)
            for peer in [p for p in srv.links if p != addr and p not in self._gcs_links]:
                for msg in srv.due(peer, t):
                    self._peer_send(i, peer, msg, tr)
            self._out.flush_one(tr, addr)  # off at once: follower i starts its step
        self._ground(t, k, truth)
        if self.telemetry is not None:
            self.telemetry.truth(t, _truth4(truth), self.live)

    def _peer_send(self, i: int, peer: Any, msg: Any, tr: Any) -> None:
        self.peers[f"sent_{msg.get_type()}"] += 1
        self._out.queue(tr, peer, self._link_codec(i, peer).encode(msg))

    def _ground(self, t: float, k: int, truth: Any) -> None:
        rate_steps = max(1, round(1.0 / (self.cfg.gcs_rate_hz * self.dt)))
        for gcs in self._gcs_links:
            for i in self._uavs():
                srv = self.services[i]
                for msg in srv.due(gcs, t) + srv.statustexts():
                    self._send(self._link_codec(i, gcs), msg, gcs, self._gnd, record=False)
            if k % 10 == 0:
                hb = dialect.MAVLink_heartbeat_message(dialect.MAV_TYPE_GENERIC,
                                                       dialect.MAV_AUTOPILOT_INVALID, 0, 0,
                                                       dialect.MAV_STATE_ACTIVE, 3)
                self._send(self.target, hb, gcs, self._gnd, record=False)
            if k % rate_steps == 0:
                lat, lon, a = self.home.from_enu(float(truth[0]), float(truth[1]), 0.0)
                vel = (float(truth[3]), float(truth[2]), 0.0) if len(truth) > 2 else (0.0,) * 3
                self._send(self.target, mc.global_position_int_msg(t, lat, lon, a,
                                                                   vel_ned_mps=vel),
                           gcs, self._gnd)

    def _labels(self, t: float) -> None:
        for idx, f in enumerate(self.sc.faults):
            if not self._fault_on[idx] and t >= f.start_s - 1e-9:
                self._fault_on[idx] = True
                self._record_only(records.scheduled_label_msg(t, idx, f, True))
            if self._fault_on[idx] and not self._fault_off[idx] and t >= f.end_s - 1e-9:
                self._fault_off[idx] = True
                self._record_only(records.scheduled_label_msg(t, idx, f, False))

    # -- live fault commands ----------------------------------------------------

    def apply_fault_command(self, cmd: FaultCommand) -> tuple[bool, str]:
        """Apply a live fault command now (see `FaultBook.apply`); returns (ok, reason)."""
        k = self.step + 1
        onset = float(self.world.t_s[k]) if k < self.steps else self.t_s + self.dt
        out = self.book.apply(cmd, self.t_s, onset)
        for r in out.records:
            self._record_only(records.live_record_msg(r))
        if out.ok:
            log.info("live fault: %s %s", cmd.action, cmd.params())
        return out.ok, out.reason

    # -- receiving --------------------------------------------------------------

    def _on_hub(self, data: bytes, addr: Any) -> None:
        now_us = int(time.time() * 1e6)  # one arrival time for the datagram's messages
        for msg in self.ground.decode(data, now_s=now_us / 1e6 if self.key else None):
            name = msg.get_type()
            self.received[name] += 1
            raw = bytes(msg.get_msgbuf())
            self._record(raw, now_us)
            src = msg.get_srcSystem()
            if name == "FLEET_ESTIMATE":
                self._act(self.hub.route(src, msg.uav_id, msg.stage, msg.time_usec, raw,
                                         self.t_s))
            elif name == "HEARTBEAT" and self.hub.join(src, self.t_s):
                log.info("UAV %d joined at t=%.1f s", src, self.t_s)
            elif self.telemetry is not None and name == "FLEET_VERDICT":
                self.telemetry.verdict(msg)

    def _act(self, actions: list[Any] | None) -> None:
        if actions is None:
            return
        loop = asyncio.get_running_loop()
        for a in actions:
            match a:
                case Forward(delay_s=0.0):
                    self._forward(a.raw, self._addr[a.dst])
                case Forward():
                    loop.call_later(a.delay_s, self._forward, a.raw, self._addr[a.dst])
                case Dropped():
                    self._record_only(records.drop_msg(a.t_s, a.src, a.dst, a.stage, a.reason))
                case Sync():
                    sync = mc.sync_msg(self.t_s, a.stage)
                    for i in a.dsts:
                        raw = self.ground.encode(sync, now_s=time.time() if self.key else None)
                        if a.delay_s > 0:
                            loop.call_later(a.delay_s, self._forward, raw, self._addr[i])
                        else:
                            self._forward(raw, self._addr[i])
                    self.sent["FLEET_SYNC"] += len(a.dsts)
                    self.sent_unrecorded["FLEET_SYNC"] += len(a.dsts)  # derivable
        if self.hub.complete:
            self._barrier.set()  # the clock wakes once, when the step is complete

    def _forward(self, raw: bytes, addr: Addr) -> None:
        if self._hub is not None:
            self._out.queue(self._hub, addr, raw)

    def _on_autopilot(self, i: int, data: bytes, addr: Any) -> None:
        srv, tr = self.services[i], self._ap[i]
        if addr != self._addr[i]:  # another peer (a ground station on this port)
            for msg in self._rx.decode(data):
                self.peers[f"received_{msg.get_type()}"] += 1
                for reply in srv.handle(msg, self.t_s, addr):
                    self._peer_send(i, addr, reply, tr)
            return
        c = self.autopilot_codecs[i]
        now_us = int(time.time() * 1e6)
        for msg in c.decode(data, now_s=now_us / 1e6 if self.key else None):
            self.received[msg.get_type()] += 1
            self._record(bytes(msg.get_msgbuf()), now_us)
            if msg.get_srcSystem() != i:
                self.hub.drops["foreign"] += 1
                continue
            for reply in srv.handle(msg, self.t_s, addr):
                self._send(c, reply, addr, tr)

    def _on_ground(self, data: bytes, addr: Any) -> None:
        """A ground station's messages: each to the vehicle(s) it addresses, replies back."""
        self._gcs_links.setdefault(addr, None)
        for msg in self._rx.decode(data):
            self.peers[f"ground_{msg.get_type()}"] += 1
            for i, srv in self.services.items():
                for reply in srv.handle(msg, self.t_s, addr):
                    self._send(self._link_codec(i, addr), reply, addr, self._gnd, record=False)

    # -- the end ----------------------------------------------------------------

    def stats(self) -> dict:
        return stats_of(self)

    def _finish(self) -> None:
        import json
        self._record_only(records.end_msg(self.finished, self.step + 1))
        self.writer.close()
        out = self.cfg.out_dir / "sim-stats.json"
        out.write_text(json.dumps(self.stats(), indent=2) + "\n")


def _truth4(x: Any) -> list[float]:
    return [float(x[0]), float(x[1]), float(x[2]) if len(x) > 2 else 0.0,
            float(x[3]) if len(x) > 3 else 0.0]
