"""The ground/target simulator process: a thin asyncio shell around pure objects.

Per step it advances the simulated autopilots (`fleettrack.sim.autopilot`),
sends each follower its links in force (a range topology: FLEET_LINKS, from the
autopilots' positions), its observation (FOLLOW_TARGET) and its autopilot's
telemetry (in lockstep: the companion's clock tick), and records the truth.
Estimates pass the hub socket, where `fleettrack.sim.hub.Hub` routes them and
keeps the lockstep barrier; fault commands go to `fleettrack.sim.faultbook`;
ground stations and other peers are served by `sim.links.PeerLinks`; the tlog
and how sim-stats.json reconciles with it: `sim.stats`."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import socket
import time
from collections import Counter
from typing import TYPE_CHECKING, Any

from fleettrack.core.bearing import line_of_sight, to_body
from fleettrack.core.link import LiveFaults, decide_observation
from fleettrack.fleetfile import FleetFile
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids, round_wire
from fleettrack.mavlink.geo import Home
from fleettrack.runtime import (
    BindError,
    context_switches,
    resolve_udp,
    run_until_stopped,
    udp_socket,
)
from fleettrack.scenario import Scenario, scenario_digest
from fleettrack.scenario.detector import detect
from fleettrack.scenario.world import World
from fleettrack.sim.clock import CATCH_UP_S, Pacer
from fleettrack.sim.faultbook import FaultBook, ScheduledLabels
from fleettrack.sim.hub import HUBS, Dropped, Forward, Sync
from fleettrack.sim.scans import for_scenario as target_scans
from fleettrack.tlog.writer import TlogWriter
from sim import records
from sim.config import SimConfig
from sim.links import (
    STREAM_EVERY_S,
    PeerLinks,
    fleet_codecs,
    lockstep_stream,
    make_services,
    resolve_companions,
)
from sim.links import Endpoint as _Endpoint
from sim.outbox import Outbox
from sim.stats import write_stats

if TYPE_CHECKING:
    from fleettrack.telemetry.topics import FaultCommand

log = logging.getLogger(__name__)
_PART_NAMES = frozenset(w.name for w in round_wire.forms())
"""The messages that come in parts (FLEET_RELAY, FLEET_LAGSUM): the hub holds them whole."""


def _lead(msg: Any) -> bool:
    """A companion's FOLLOW_TARGET for its autopilot's FOLLOW mode, sent as the lead's
    system (the target's; companion/guidance.py): acted on, not a foreign message."""
    return msg.get_type() == "FOLLOW_TARGET" and msg.get_srcSystem() == ids.TARGET_SYSTEM


Addr = tuple[str, int]


class Ground:
    def __init__(self, cfg: SimConfig, scenario: Scenario, world: World, writer: TlogWriter,
                 signing_key: bytes | None = None, telemetry: Any = None,
                 fleet: FleetFile | None = None):
        self.cfg, self.sc, self.world, self.writer = cfg, scenario, world, writer
        self.fleet = fleet  # direct links: the companions' addresses (None: --uav-host)
        self.key, self.telemetry = signing_key, telemetry
        self.n, self.dt, self.steps = scenario.n_uavs, scenario.dt_s, world.steps
        self.home = Home(scenario.home.lat_deg, scenario.home.lon_deg, scenario.home.alt_m)
        self.live = LiveFaults()
        seed = (cfg.seed or scenario.seed) + 7919 * cfg.run
        self.hub = HUBS[cfg.links].for_run(scenario, world.link_ok[0], seed, self.live,
                                           cfg.lockstep)
        self.book = FaultBook(self.n, len(scenario.faults), self.live, scenario.graph)
        self.ground, self.sensors, self.autopilot_codecs = fleet_codecs(self.n, signing_key)
        self.services = make_services(scenario, world.truth[0, 0], self.home, cfg.plain,
                                      clock_faults=cfg.clock_faults)
        self.t_s, self.step = 0.0, -1
        self._tick_wall_s = 0.0  # loop time of the last step
        self.sent, self.received, self.sent_unrecorded = (Counter[str]() for _ in range(3))
        self.records = self.unrecordable = 0
        self._out = Outbox()
        self._hub: asyncio.DatagramTransport | None = None
        self._ap, self._addr = dict[int, asyncio.DatagramTransport](), dict[int, Addr]()
        # lockstep runs at any speed: ground stations get their streams at wall rates
        self.links = PeerLinks(self.services, self.home, self._out, self._send,
                               None if cfg.plain else time.monotonic, signing_key,
                               peer_timeout_s=cfg.peer_timeout_s)
        self.schedule = ScheduledLabels(scenario.faults)
        # each companion's heartbeat is answered with it: a companion of another scenario
        # refuses to fly (companion/node.py)
        self.scenario_digest = scenario_digest(cfg.scenario_path)
        self.stop, self._barrier = asyncio.Event(), asyncio.Event()
        self.finished, self.timed_out, self.wall_s = False, list[int](), 0.0  # steps
        self.start_monotonic_s: float | None = None  # the monotonic clock at the run's time 0
        self.pacer: Pacer | None = None
        self.cpu_at_start_s, self.switches_at_start = time.process_time(), context_switches()
        self._var = [(float(v[0]), float(v[1])) for v in world.var_m2]  # each sensor's, m^2
        self._lockstep = mc.LinksFlags.LOCKSTEP if cfg.lockstep else mc.LinksFlags.NONE
        # a [targets] scenario: scans of many targets instead of one observation
        self.targets = target_scans(scenario, scenario.seed if cfg.seed is None else cfg.seed,
                                    cfg.run)

    @property
    def joined(self) -> dict[int, float]:
        return self.hub.joined

    @property
    def live_faults(self) -> dict[tuple[Any, ...], tuple[int, Any, float]]:
        return self.book.active

    def _record(self, raw: bytes, t_us: int | None = None) -> None:
        try:
            self.writer.write(int(time.time() * 1e6) if t_us is None else t_us, raw, framed=True)
            self.records += 1
        except ValueError:
            self.unrecordable += 1

    def _send(self, codec: mc.Codec, msg: Any, addr: Addr | None,
              tr: asyncio.DatagramTransport | None = None, record: bool = True) -> None:
        if msg is None:  # a message the autopilot does not send in its mode
            return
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

    def _record_only(self, msg: Any) -> None:  # record-only: run header, labels, drops
        self._send(self.ground, msg, None)

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        self._addr = await resolve_companions(self.cfg, self.n, self.fleet)
        self.links.companions = self._addr
        if self.cfg.gcs is not None:
            try:  # resolved once: a hostname in sendto would be a lookup per datagram
                self.links.ground[await resolve_udp(*self.cfg.gcs, attempts=1)] = None
            except OSError as exc:
                log.warning("ground output %s:%d off: cannot resolve (%s)", *self.cfg.gcs, exc)
        socks = self._bind_all()
        self._hub, _ = await loop.create_datagram_endpoint(
            lambda: _Endpoint(self._on_hub), sock=socks.pop(0))
        self.links.transport, _ = await loop.create_datagram_endpoint(
            lambda: _Endpoint(lambda d, a: self.links.on_ground(d, a, self.now_s())),
            sock=socks.pop(0))
        for i in range(1, self.n + 1):
            self._ap[i], _ = await loop.create_datagram_endpoint(
                functools.partial(_Endpoint, functools.partial(self._on_autopilot, i)),
                sock=socks.pop(0))
            self.links.ports[i] = self._ap[i]

    def _bind_all(self) -> list[socket.socket]:
        """The hub's, the ground link's and every autopilot's socket, bound, in that order;
        `BindError` (one line naming the port) when one cannot be, with none left open."""
        bind = self.cfg.bind
        plan = [(self.cfg.ports.hub, "hub"), (self.cfg.ground_port, "ground link")]
        plan += [(self.cfg.ports.autopilot(i), f"autopilot {i}") for i in range(1, self.n + 1)]
        socks: list[socket.socket] = []
        try:
            for port, role in plan:
                socks.append(udp_socket(bind, port, role=role))
        except BindError:
            for s in socks:
                s.close()
            raise
        return socks

    def close(self) -> None:
        for tr in filter(None, [self._hub, self.links.transport, *self._ap.values()]):
            tr.close()

    # -- the run ----------------------------------------------------------------

    async def run(self) -> None:
        await self.open()
        tasks = {"clock": self._clock, "streams": self._streams}
        if self.telemetry is not None:
            tasks["telemetry"] = self.telemetry.run
        try:
            for msg in records.header_msgs(records.header_info(self.cfg, self.sc, self.world)):
                self._record_only(msg)
            await run_until_stopped(self.stop, tasks)
        finally:
            self._finish()
            self.close()

    async def _clock(self) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.cfg.wait_followers_s
        while len(self.joined) < self.n and loop.time() < deadline and not self.stop.is_set():
            await asyncio.sleep(0.05)
        if missing := [i for i in range(1, self.n + 1) if i not in self.joined]:
            log.warning("starting without UAV %s (no heartbeat yet)", missing)
        start = self.start_monotonic_s = loop.time()
        self.cpu_at_start_s = time.process_time()
        self.switches_at_start = context_switches()
        period = self.dt / self.cfg.speed
        # lockstep: a slow stretch is made up, a long wait for a silent follower is not;
        # free-running: the world keeps wall time
        self.pacer = Pacer(period, start, CATCH_UP_S if self.cfg.lockstep else None)
        for k in range(self.steps):
            wait = self.pacer.wait(loop.time())
            if wait > 0:
                await asyncio.sleep(wait)
            self._barrier.clear()
            self._tick(k)
            if self.cfg.lockstep:
                await self._await_finals()
        self.wall_s = loop.time() - start
        self.finished = True
        await asyncio.sleep(min(1.0, max(0.05, 3 * period)))  # the last estimates arrive
        self.stop.set()

    async def _await_finals(self) -> None:
        try:
            async with asyncio.timeout(self.cfg.lockstep_timeout_s):
                while not self.hub.complete:
                    self._barrier.clear()
                    await self._barrier.wait()
        except TimeoutError:
            self.timed_out.append(self.step)
        for i in self.hub.end_step():
            log.warning("UAV %d silent for several steps: the clock no longer waits", i)

    def now_s(self) -> float:
        """Simulation time now. Plain autopilots keep wall time between the steps too (the
        world is free-running), so what arrives between two steps is handled, and the
        streams are stamped, at its own time: the last step's time plus the wall time since
        that step was due, so that the autopilots' clocks (TIMESYNC) read true time even
        while a step runs late; otherwise the step's time."""
        if not self.cfg.plain or self.step < 0:
            return self.t_s
        since = (asyncio.get_running_loop().time() - self._tick_wall_s) * self.cfg.speed
        return self.t_s + max(0.0, since)

    async def _streams(self) -> None:
        """The streams between steps, so that a link asking for up to 50 Hz gets it."""
        while True:
            await asyncio.sleep(STREAM_EVERY_S)
            if self.step >= 0 and not self.finished:
                self._stream_tick()

    def _stream_tick(self) -> None:
        t = self.now_s()
        if self.cfg.plain:
            self.links.fly_to(t)
        for i in range(1, self.n + 1):
            srv, tr, addr = self.services[i], self._ap[i], self._addr[i]
            if self.cfg.plain:  # a lockstep companion's stream is its clock tick
                for name in srv.link(addr).due(t):
                    self._send(self.autopilot_codecs[i], srv.build(name, t), addr, tr)
            self.links.autopilot_streams(i, t, addr, tr)
        self.links.ground_streams(t)

    def _tick(self, k: int) -> None:
        t = float(self.world.t_s[k])
        dt, self.t_s, self.step = t - self.t_s, t, k
        now = asyncio.get_running_loop().time()
        # plain: the time of the step on the wall clock's schedule, even when it runs late,
        # so that the autopilots' clocks read true time between the steps
        self._tick_wall_s = (min(now, self.pacer.due_s) if self.cfg.plain and self.pacer
                             else now)
        for idx, f, start in self.schedule.due(t):
            self._record_only(records.scheduled_label_msg(t, idx, f, start))
        truth = records.truth4(self.world.truth[0, k])
        self._record_only(mc.truth_msg(t, truth, self.home))
        for msg in self.targets.truth_msgs(k) if self.targets is not None else ():
            self._record_only(msg)
        # this step's rows as Python values at once (not a numpy scalar per follower)
        delivered, zs = self.world.delivered[0, k].tolist(), self.world.z[0, k].tolist()
        # range: links from these
        self.hub.begin_step(k, self.links.fly_to(t) if self.cfg.plain else self.links.fly(dt, t))
        for i in range(1, self.n + 1):
            srv, tr, addr = self.services[i], self._ap[i], self._addr[i]
            for raw in self.hub.take_held(i):  # last step's finals, ahead of the tick
                self._out.queue(tr, addr, raw)
            for msg in records.ahead_of_tick(self.hub, i, t, t - dt, self._lockstep):
                self._send(self.ground, msg, addr, tr)  # range links, lockstep: before the tick
            z = decide_observation(delivered[i - 1], tuple(zs[i - 1]), i, self.live)
            c = self.autopilot_codecs[i]
            if self.targets is not None:
                for msg in self.targets.scan_msgs(k, i) if z is not None else ():  # LOC: none
                    self._send(self.sensors[i], msg, addr, tr)
            elif z is not None and self.sc.sensor.relative:
                seen = self._detection(i, k, t)
                if seen is not None:
                    self._send(self.sensors[i], seen, addr, tr)
            elif z is not None:
                lat, lon, alt = self.home.from_enu(z[0], z[1], 0.0)
                self._send(self.sensors[i], mc.follow_target_msg(t, lat, lon, alt,
                                                                 self._var[i - 1]), addr, tr)
            if self.sc.sensor.relative:  # the pose the detection was made from, with it
                self._send(c, srv.build("ATTITUDE", t), addr, tr)
            # lockstep: the companion's clock, a tick every step; plain: as the link asked
            names = srv.link(addr).due(t) if self.cfg.plain else lockstep_stream(k)
            for name in names:
                self._send(c, srv.build(name, t), addr, tr)
            self.links.autopilot_streams(i, t, addr, tr)
            self._out.flush_one(tr, addr)  # off at once: follower i starts its step
        news = self.links.ground_tick(t, k, truth,
                                      max(1, round(1.0 / (self.cfg.gcs_rate_hz * self.dt))))
        for i, msgs in news.items():
            if msgs:
                self.links.autopilot_news(i, msgs, self._addr[i], self._ap[i])
        if self.telemetry is not None:
            self.telemetry.truth(t, truth, self.live)

    def _detection(self, i: int, k: int, t: float) -> Any:
        """Follower i's detector (`scenario.detector`) on its simulated vehicle: the
        LANDING_TARGET it reports this step (body FRD, the vehicle level), or None."""
        v = self.services[i].vehicle
        assert self.world.detector_noise is not None
        e, n = self.world.truth[0, k, :2].tolist()
        nb, nr = self.world.detector_noise[0, k, i - 1].tolist()
        target = (e, n, 0.0)
        det = detect(self.sc.sensor, t, v.position_m, v.yaw_rad, target, (nb, nr))
        if det is None:
            return None
        _, elevation, _ = line_of_sight(v.position_m, target)
        try:
            ax, ay = to_body(det.bearing_rad, elevation, (0.0, 0.0, v.yaw_rad))
        except ValueError:  # behind the image plane: outside any field of view
            return None
        return mc.landing_target_msg(t, ax, ay, distance_m=det.range_m)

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
        msg: Any
        for msg in self.ground.decode(data, now_s=now_us / 1e6 if self.key else None):
            name = msg.get_type()
            self.received[name] += 1
            raw = bytes(msg.get_msgbuf())
            self._record(raw, now_us)
            src = msg.get_srcSystem()
            if name in ("FLEET_ESTIMATE", "FLEET_ESTIMATE_PACKED"):
                self._act(self.hub.route(src, msg.uav_id, msg.stage, msg.time_usec, raw,
                                         self.t_s, msg.get_msgId()))
            elif name in _PART_NAMES or name in ("FLEET_TRACK", "FLEET_SCAN_RELAY"):
                self._act(self.hub.route_part(src, msg, raw, self.t_s))
            elif name == "HEARTBEAT" and 1 <= src <= self.n:
                if self.hub.join(src, self.t_s):
                    log.info("UAV %d joined at t=%.1f s", src, self.t_s)
                self._send(self.ground, mc.scenario_digest_msg(src, self.scenario_digest),
                           self._addr.get(src), record=False)
            elif name == "STATUSTEXT" and 1 <= src <= self.n and src in self._ap:
                self.links.companion_news(src, raw, self._addr.get(src), self._ap[src])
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
                    self._record_only(records.drop_msg(a.t_s, a.src, a.dst, a.stage, a.reason,
                                                   a.msgid))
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
            self._barrier.set()  # the clock wakes once the step is complete

    def _tell_companions(self, msg: Any) -> None:
        """The run's end to every companion, at once: a lockstep companion stopped now
        need not land a vehicle that stops with the simulator."""
        if self._hub is None:
            return
        raw = self.ground.encode(msg, now_s=time.time() if self.key else None)
        for addr in self._addr.values():
            with contextlib.suppress(OSError):
                self._hub.sendto(raw, addr)

    def _forward(self, raw: bytes, addr: Addr) -> None:
        if self._hub is not None:
            self._out.queue(self._hub, addr, raw)

    def _on_autopilot(self, i: int, data: bytes, addr: Any) -> None:
        """Record all that reaches autopilot port i; the companion's is acted on here."""
        srv, tr, c = self.services[i], self._ap[i], self.autopilot_codecs[i]
        now_us = int(time.time() * 1e6)
        companion = addr == self._addr[i]
        msgs = (c.decode(data, now_s=now_us / 1e6 if self.key else None) if companion
                else self.links.on_autopilot(i, data, addr, self.now_s(), tr))
        for msg in msgs:
            self.received[msg.get_type()] += 1
            self._record(bytes(msg.get_msgbuf()), now_us)
            if not companion:
                continue
            if msg.get_srcSystem() != i and not _lead(msg):
                self.hub.drops["foreign"] += 1
                continue
            replies = srv.handle(msg, self.now_s(), addr)
            for reply in replies:
                self._send(c, reply, addr, tr)
            self.links.news(i, replies, addr)  # its texts to the ground stations too

    def _finish(self) -> None:
        end = records.end_msg(self.finished, self.step + 1)
        self._record_only(end)
        self._tell_companions(end)
        self.writer.close()
        write_stats(self)

