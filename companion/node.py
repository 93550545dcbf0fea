"""One follower's process: an asyncio shell around pure protocol objects.

`Tracking` (companion/tracking.py) runs the core follower on a step clock
(companion/clock.py: the autopilot's ticks under lockstep, the default; its own
monotonic clock with `--clock free`); `Bringup` (companion/bringup.py) brings
the vehicle up and lands it. This shell moves bytes and time between them.

One UDP socket, and the autopilot's link (companion/links.py: serial, TCP, udpin, or
udpout from that same socket, the default). In: the sensor's FOLLOW_TARGET (system = our
id, component 100) or the target's GLOBAL_POSITION_INT; the autopilot's telemetry (with
the free clock only from the autopilot's link, and its SYSTEM_TIME and TIMESYNC answers:
the free clock's GPS time base); neighbours' FLEET_ESTIMATE (or FLEET_RELAY or
FLEET_LAGSUM parts), FLEET_SYNC and (range) FLEET_LINKS via the hub; COMMAND_LONG
NAV_LAND to this companion from the ground (system 250; a neighbour's is refused). Out:
FLEET_ESTIMATE (or FLEET_RELAY or FLEET_LAGSUM parts) to the neighbours, FLEET_VERDICT,
STATUSTEXT to the ground, both through `self.links` (companion/transport.py: the hub,
or direct links from a fleet file); commands, parameters, the guidance's messages
(companion/guidance.py: setpoints once flying, or FOLLOW_TARGET as the lead) and (free
clock) TIMESYNC requests to the autopilot; HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER,
component 191) to the ground and the autopilot.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import time
from typing import Any

from companion import clock as clk
from companion.autopilots import autopilot_type
from companion.bringup import Bringup, BringupConfig, Phase, PilotChange, standard_streams
from companion.config import CompanionConfig
from companion.detector import RelativeSensor
from companion.guidance import guidance_of
from companion.links import AutopilotLink, make_link
from companion.messages import HEARTBEAT, bringup_msg, counters_msg
from companion.mttracking import Parts, tracking_of
from companion.stats import write_stats
from companion.tracking import WHOLE, Alarm, Emit, Notice, Restarted, Timer
from companion.transport import DirectLinks, HubLinks, Links
from fleettrack.core.follower import Follower
from fleettrack.core.formation import Formation
from fleettrack.core.types import Estimate, Verdict
from fleettrack.fleetfile import FleetFile
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import encoding as packed_estimate
from fleettrack.mavlink import ids
from fleettrack.mavlink.geo import Home
from fleettrack.runtime import context_switches, run_until_stopped, udp_socket
from fleettrack.scenario import Scenario

log = logging.getLogger(__name__)
d = mc.dialect

VEHICLE_PERIOD_S = 0.1
SIM_SILENT_S = 5.0
"""Lockstep, landing on exit: a simulator silent this long (no tick) has gone without a
word; its vehicles stopped with it, the landing is not waited for."""
GPS_WAIT_S = 10.0
"""Free clock: how long without GPS time from the autopilot before the warning."""
_AUTOPILOT_MESSAGES = frozenset({"LOCAL_POSITION_NED", "HEARTBEAT", "GLOBAL_POSITION_INT",
                                 "SYS_STATUS", "GPS_RAW_INT", "EXTENDED_SYS_STATE",
                                 "COMMAND_ACK", "PARAM_VALUE", "SYSTEM_TIME",
                                 "TIMESYNC", "ATTITUDE", "POSITION_TARGET_LOCAL_NED"})


class _Socket(asyncio.DatagramProtocol):
    def __init__(self, node: CompanionNode):
        self.node = node

    def datagram_received(self, data: bytes, addr: Any) -> None:
        try:
            self.node.on_datagram(data, addr)
        except Exception:  # a bug must not kill the flight loop: count it and go on
            self.node.internal_errors += 1
            log.exception("error handling a datagram")


class CompanionNode:
    def __init__(self, cfg: CompanionConfig, scenario: Scenario, signing_key: bytes | None = None,
                 telemetry: Any = None, scenario_digest: bytes | None = None,
                 fleet: FleetFile | None = None, early_signals: list[int] | None = None):
        if cfg.uav > scenario.n_uavs:
            raise ValueError(f"--id {cfg.uav} is outside the scenario's fleet of {scenario.n_uavs}")
        self.cfg, self.sc, self.uav, self.key, self.telemetry = (
            cfg, scenario, cfg.uav, signing_key, telemetry)
        self.home = Home(scenario.home.lat_deg, scenario.home.lon_deg, scenario.home.alt_m)
        allowed = ids.fleet_systems(scenario.n_uavs) | {cfg.target_sysid, ids.GROUND_SYSTEM}
        self.codec = mc.Codec(cfg.uav, ids.COMPANION_COMPONENT, signing_key=signing_key,
                              allowed_systems=frozenset(allowed), light_estimates=True,
                              light_ids=mc.TICK_MESSAGES)
        # the autopilot link's own decoder (not udpout's: that is the node's socket): its
        # stream buffer and its signing streams are the link's, as a channel's are
        self.link_codec = mc.Codec(cfg.uav, ids.COMPANION_COMPONENT, signing_key=signing_key,
                                   allowed_systems=frozenset(allowed),
                                   light_ids=mc.TICK_MESSAGES)
        self.var = (scenario.sensor.sigma_m**2, scenario.sensor.sigma_m**2)
        if scenario.sensor.relative and cfg.free:
            raise ValueError("sensor.kind \"bearing\": a free-running companion combines "
                             "positions between ticks; fly a bearing sensor in lockstep")
        self.detector = RelativeSensor(scenario, cfg.uav) if scenario.sensor.relative else None
        """A bearing sensor: its LANDING_TARGETs, turned by the autopilot's pose."""
        self.guidance = guidance_of(
            cfg.guidance, cfg.uav, cfg.altitude_m, self.home, cfg.free,
            Formation(scenario.n_uavs, scenario.radius_m).slot_offset(cfg.uav),
            cfg.target_sysid, cfg.autopilot_type, scenario.dt_s, scenario.follow.model,
            scenario.follow.shaping)
        # the guidance's messages go out as its system (the lead's, for FOLLOW_TARGET)
        self.guidance_codec = self.codec if self.guidance.source_system == cfg.uav else \
            mc.Codec(self.guidance.source_system, ids.COMPANION_COMPONENT,
                     signing_key=signing_key)
        streams = standard_streams(1.0 / scenario.dt_s)
        # free: the step grid is on GPS time, from the own autopilot (companion/clock.py)
        self.gps = clk.GpsClockBase() if cfg.free else None
        if self.gps is not None:
            streams += ((d.MAVLINK_MSG_ID_SYSTEM_TIME, clk.SYSTEM_TIME_HZ),)
        self.bringup = Bringup(BringupConfig(autopilot_type(cfg.autopilot_type), cfg.altitude_m,
                                             streams,
                                             # direct links: maybe no simulator to agree
                                             await_fleet=scenario_digest is not None
                                             and fleet is None,
                                             params=self.guidance.params(),
                                             fly_mode=self.guidance.fly_mode,
                                             # lockstep: the fleet starts in the air
                                             starts_airborne=not cfg.free))
        self.scenario_digest = scenario_digest
        """The digest of our scenario (None: no check); the simulator's must be the same."""
        self.refused: str | None = None
        """Why the fleet was refused (its scenario is not ours): the process exits non-zero."""
        self.counters: collections.Counter[str] = collections.Counter()
        self.links: Links = (
            HubLinks((cfg.bind, cfg.ports.companion(cfg.uav)), cfg.hub_address(), self.counters)
            if fleet is None else
            DirectLinks(fleet, cfg.uav, scenario.graph, scenario.dt_s, self.counters))
        self.tracking = tracking_of(scenario)(scenario, cfg.uav, cfg.free, self.counters,
                                              self.links.neighbours_in_force, self.gps)
        self.internal_errors = 0
        # observation in -> published estimate out; -> own first message out
        self.vehicle_m: tuple[float, float] | None = None  # own autopilot's position, E/N m
        self.latency_s: collections.deque[float] = collections.deque(maxlen=200_000)
        self.local_latency_s: collections.deque[float] = collections.deque(maxlen=200_000)
        self.verdicts: list[Verdict] = []
        self._transport: asyncio.DatagramTransport | None = None
        self.link: AutopilotLink = make_link(cfg.autopilot_link(), self)
        self._timer: asyncio.TimerHandle | None = None
        self.started_s = time.monotonic()
        self._gps_warned = False
        self.cpu_at_first_tick_s: float | None = None
        self.switches_at_first_tick = 0
        self.stop = asyncio.Event()
        self.early_signals = early_signals if early_signals is not None else []
        """Signals that came before the loop's own handlers: stop as soon as it runs."""
        self.sim_ended = False
        """Lockstep: the simulator said its run is over (its vehicles stop with it)."""
        self._landing_since: float | None = None  # perf_counter time the exit landing began

    @property
    def follower(self) -> Follower:
        return self.tracking.follower

    # -- plumbing ---------------------------------------------------------------

    def _send(self, msg: Any, addr: tuple[str, int] | None) -> None:
        if addr is not None and self._transport is not None:
            self._transport.sendto(self.codec.encode(msg, now_s=time.time() if self.key else None),
                                   addr)
            self.counters["sent"] += 1

    def _to_ground(self, msg: Any) -> None:
        self.links.send_to_ground(self.codec.encode(msg, now_s=time.time() if self.key else None))
        self.counters["sent"] += 1

    def _send_autopilot(self, msg: Any) -> None:
        self.link.send(self.codec.encode(msg, now_s=time.time() if self.key else None))
        self.counters["sent"] += 1

    def sendto(self, data: bytes, addr: tuple[str, int]) -> None:
        """Out of the node's own socket (the neighbour links' and the udpout link's)."""
        if self._transport is not None:
            self._transport.sendto(data, addr)

    async def open(self) -> None:
        sock = udp_socket(*self.links.local, role=f"companion {self.uav}")
        self._transport, _ = await asyncio.get_running_loop().create_datagram_endpoint(
            lambda: _Socket(self), sock=sock)
        await self.links.open(self.sendto)
        await self.link.open()

    # -- the process ------------------------------------------------------------

    async def run(self) -> None:
        await self.open()
        tasks = {"heartbeat": self._heartbeat, "vehicle": self._vehicle,
                 "autopilot link": self.link.run,
                 "clock": self._free_steps if self.cfg.free else self._watchdog}
        if self.telemetry is not None:
            tasks["telemetry"] = self.telemetry.run
        try:
            try:
                await run_until_stopped(self.stop, tasks)
            finally:  # every way out (a signal, a refusal, an error) leaves the vehicle safe
                if self.cfg.lands_on_exit and self.bringup.may_be_flying and (
                        not self._simulator_gone()):
                    await self._land(self.cfg.land_timeout_s)
        finally:
            self.link.close()
            if self._transport is not None:
                self._transport.close()
            write_stats(self)

    async def _heartbeat(self) -> None:
        while True:
            self._to_ground(HEARTBEAT)
            self._send_autopilot(HEARTBEAT)
            self._to_ground(counters_msg(self))
            await asyncio.sleep(1.0)

    async def _vehicle(self) -> None:
        if self.early_signals:  # stopped while starting: the exit path at once
            log.info("stopped while starting (signal %d)", self.early_signals[0])
            self.stop.set()
        while True:
            self._poll_bringup()
            self._timesync()
            await asyncio.sleep(VEHICLE_PERIOD_S)

    def _timesync(self) -> None:
        """Free clock: a TIMESYNC request to the own autopilot when one is due; a warning,
        once, when no GPS time has come in `GPS_WAIT_S` (nothing steps without it)."""
        ts1 = self.gps.request(time.perf_counter()) if self.gps is not None else None
        if ts1 is not None:
            self._send_autopilot(d.MAVLink_timesync_message(0, ts1))
        if (self.gps is not None and not self.gps.synced and not self._gps_warned
                and time.monotonic() - self.started_s > GPS_WAIT_S):
            self._gps_warned = True
            self.counters["no_gps_time"] += 1
            log.warning("--clock free: no GPS time (SYSTEM_TIME) from the autopilot at %s "
                        "after %.0f s, so no step runs; a free clock needs an autopilot that "
                        "streams it (ArduPilot, PX4, `python -m sim --plain`); the lockstep "
                        "simulator's autopilots are flown with --clock lockstep",
                        self.cfg.autopilot_link(), GPS_WAIT_S)

    def _poll_bringup(self) -> None:
        for c in self.bringup.poll(time.monotonic()):
            self._send_autopilot(bringup_msg(self.uav, c))
        for change in self.bringup.drain_changes():
            self._on_pilot(change)

    def _on_pilot(self, change: PilotChange) -> None:
        """A pilot took the vehicle out of the guided mode (or gave it back): said to the
        ground, counted; the bring-up has already stopped (or resumed) the setpoints."""
        if change.away:
            self.counters["pilot_overrides"] += 1
            text = f"UAV{self.uav}: pilot has it in {change.mode}; slot left"
            log.warning("the pilot switched the vehicle to %s: no setpoints until guided",
                        change.mode)
        else:
            self.counters["pilot_returns"] += 1
            text = f"UAV{self.uav}: guided again; flying the slot"
            log.info("the vehicle is guided again: flying the slot")
        self._to_ground(d.MAVLink_statustext_message(
            d.MAV_SEVERITY_WARNING if change.away else d.MAV_SEVERITY_INFO,
            text.encode("ascii", "replace")[:50], 0, 0))

    async def _land(self, timeout_s: float) -> None:
        """Land and disarm before exiting: the bring-up's LAND and DISARM, bounded."""
        log.info("landing before exit (at most %.0f s)", timeout_s)
        pilot = self.bringup.phase is Phase.PILOT
        self._landing_since = time.perf_counter()
        self.bringup.request_exit(time.monotonic())
        if pilot:
            log.warning("the pilot has the vehicle in %s: left to the pilot",
                        self.bringup.view.heartbeat_mode)
        try:
            async with asyncio.timeout(timeout_s):
                while self.bringup.phase is not Phase.DONE and not self._simulator_gone():
                    if self.bringup.phase not in (Phase.LAND, Phase.DISARM):
                        self.bringup.request_exit(time.monotonic())  # started over: again
                    self._poll_bringup()
                    await asyncio.sleep(VEHICLE_PERIOD_S)
        except TimeoutError:
            log.warning("not landed after %.0f s: exiting in %s", timeout_s,
                        self.bringup.phase.value)

    def _simulator_gone(self) -> bool:
        """Lockstep: the simulator ended its run, or has sent no tick for `SIM_SILENT_S`
        (counted from the landing's start when none ever came: a companion stopped while
        it started, its simulator gone with the launcher); a simulated vehicle stops with
        its simulator, there is nothing left to land. (Free: the autopilot may be a real
        one, always landed.)"""
        if self.cfg.free:
            return False
        if self.sim_ended:
            return True
        last = self.tracking.clock.live.last_wall
        if last is None:
            last = self._landing_since
        return last is not None and time.perf_counter() - last > SIM_SILENT_S

    async def _watchdog(self) -> None:
        while True:
            await asyncio.sleep(VEHICLE_PERIOD_S)
            self.tracking.check_clock(time.perf_counter())
            self._flush()

    async def _free_steps(self) -> None:
        c = self.tracking.clock
        assert isinstance(c, clk.FreeClock)
        while True:
            await asyncio.sleep(c.wait_s(time.perf_counter()))
            t_s = c.due(time.perf_counter())
            if t_s is not None:
                self.tracking.step(t_s, time.perf_counter())
                self._flush()

    # -- receiving --------------------------------------------------------------

    def on_datagram(self, data: bytes, addr: Any) -> None:
        """A datagram on the node's own socket (from the autopilot too, over udpout)."""
        msgs = self.codec.decode(data, now_s=time.time() if self.key else None)
        self._receive(msgs, addr, self.link.is_peer(addr))

    def on_link_data(self, data: bytes, stream: bool) -> None:
        """Bytes from the autopilot's own link: a stream's chunk (frames joined across
        chunks, noise counted) or a datagram."""
        now_s = time.time() if self.key else None
        try:
            c = self.link_codec
            msgs = c.feed(data, now_s=now_s) if stream else c.decode(data, now_s=now_s)
            self.counters["autopilot_messages"] += len(msgs)
            self._receive(msgs, None, True)
        except Exception:  # a bug must not close the link or kill the flight loop
            self.internal_errors += 1
            log.exception("error handling the autopilot link's bytes")

    def _receive(self, msgs: list[Any], addr: Any, from_autopilot: bool) -> None:
        """`addr`: the sender on the node's socket; None: the autopilot's link."""
        now = time.perf_counter()
        tr = self.tracking
        estimates = False
        for msg in msgs:
            name, src, comp = msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent()
            if (name in ("FLEET_ESTIMATE", "FLEET_ESTIMATE_PACKED", "FLEET_TRACK",
                         "FLEET_SCAN_RELAY") or name in WHOLE):
                if comp != ids.COMPANION_COMPONENT or msg.uav_id != src:
                    self.counters["foreign"] += 1
                    continue
                self.links.heard(src, msg.time_usec / 1e6)
                estimates |= tr.neighbour(msg, now)
            elif name == "FOLLOW_TARGET":
                if src == self.uav and comp == ids.SENSOR_COMPONENT:
                    self._observation(mc.observation_from_follow_target, msg, now)
                else:
                    self.counters["foreign"] += 1
            elif name == "FLEET_DETECTIONS":  # a scan of many targets
                if src == self.uav and comp == ids.SENSOR_COMPONENT:
                    tr.detections(msg)
                else:
                    self.counters["foreign"] += 1
            elif name == "LANDING_TARGET" and self.detector is not None:
                if src == self.uav and comp == ids.SENSOR_COMPONENT:
                    self.detector.heard(msg)
                else:
                    self.counters["foreign"] += 1
            elif name == "GLOBAL_POSITION_INT" and src == self.cfg.target_sysid:
                self._observation(lambda m, h: mc.observation_from_global_position_int(
                    m, h, self.var), msg, now, source="target")
            elif name == "FLEET_SYNC" and src == ids.GROUND_SYSTEM:
                tr.sync(msg.time_usec / 1e6, msg.stage)
            elif name == "STATUSTEXT" and src == ids.GROUND_SYSTEM and (
                    msg.id == ids.RUN_END_STATUSTEXT_ID):
                self.sim_ended = True
                log.info("the simulator ended its run")
            elif name == "TUNNEL" and src == ids.GROUND_SYSTEM:
                self._on_fleet_digest(msg)
            elif name == "FLEET_LINKS" and src == ids.GROUND_SYSTEM:
                tr.links(msg)  # a range topology: the step's links in force, before its tick
            elif name == "COMMAND_LONG" and msg.target_system == self.uav and (
                    msg.target_component == ids.COMPANION_COMPONENT):
                if src == ids.GROUND_SYSTEM:  # the ground commands; neighbours never
                    self._on_command(msg, addr)
                else:
                    self.counters["foreign"] += 1
            elif name in _AUTOPILOT_MESSAGES:
                if src == self.uav and comp == ids.AUTOPILOT_COMPONENT and (
                        not self.cfg.free or from_autopilot):  # free: its link only
                    self._on_autopilot(name, msg, now)
                elif name in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
                    self.counters["foreign"] += 1  # someone else's, or not on the link
        if estimates:  # a round's inputs come bundled: fuse once they are all in
            tr.pump()
        self._flush()

    def _observation(self, convert: Any, msg: Any, now: float, source: str = "sensor"
                     ) -> None:
        try:
            obs = convert(msg, self.home)
        except ValueError:
            self.counters["rejected"] += 1
            return
        if obs is not None:  # None: a detection still waiting for its pose
            self.tracking.observation(obs, now, source)

    def _on_autopilot(self, name: str, msg: Any, now: float) -> None:
        if name == "ATTITUDE" and self.detector is not None:
            self.detector.attitude = msg
        elif name == "SYSTEM_TIME" or name == "TIMESYNC":
            self._on_autopilot_time(name, msg, now)
        elif name == "LOCAL_POSITION_NED":
            self.vehicle_m = (msg.y, msg.x)  # east, north (for the ground's view)
            if self.detector is not None:  # the detection of this pose, ahead of its tick
                self._observation(self.detector.detection, msg, now)
            if not self.cfg.free:
                self.tracking.tick(msg.time_boot_ms / 1000.0, now)
        elif self.bringup.on_message(time.monotonic(), name, msg):
            self._poll_bringup()

    def _on_autopilot_time(self, name: str, msg: Any, now: float) -> None:
        """The own autopilot's time: GPS time for the free clock's time base; its TIMESYNC
        requests are answered with our monotonic clock, as any MAVLink component does."""
        if name == "TIMESYNC" and msg.tc1 == 0:
            self._send_autopilot(d.MAVLink_timesync_message(int(now * 1e9), msg.ts1))
        elif self.gps is None:
            return
        elif name == "TIMESYNC":
            self.gps.timesync(msg.tc1, msg.ts1, now)
        else:
            self.gps.system_time(msg.time_unix_usec, msg.time_boot_ms, now)

    def _on_fleet_digest(self, msg: Any) -> None:
        """The simulator's answer to our heartbeat: the digest of the scenario it flies."""
        theirs = mc.scenario_digest_of(msg)
        ours = self.scenario_digest
        if theirs is None:
            self.counters["foreign"] += 1
        elif ours is None or theirs == ours:
            if not self.bringup.fleet_agreed:
                log.info("the simulator flies our scenario (digest %s)", theirs.hex()[:12])
                self.bringup.on_fleet_agreed()
                self._poll_bringup()
        elif self.refused is None:
            self.refused = (f"the simulator flies another scenario than {self.cfg.scenario_path}"
                            f" (its digest {theirs.hex()[:12]}, ours {ours.hex()[:12]}):"
                            " refusing to fly")
            self.stop.set()  # the entry point says why, in one line

    def _on_command(self, msg: Any, addr: Any) -> None:
        """A ground command to this companion: `land` (NAV_LAND) is the one it knows."""
        ok = msg.command == d.MAV_CMD_NAV_LAND
        if ok:
            log.info("land command from system %d", msg.get_srcSystem())
            self.bringup.request_land(time.monotonic())
            self._poll_bringup()
        ack = d.MAVLink_command_ack_message(
            msg.command, d.MAV_RESULT_ACCEPTED if ok else d.MAV_RESULT_UNSUPPORTED, 0, 0,
            msg.get_srcSystem(), msg.get_srcComponent())
        if addr is None:  # routed to us by the autopilot: answered on its link
            self._send_autopilot(ack)
        else:
            self._send(ack, addr)

    # -- sending what the tracking protocol decided ---------------------------------

    def _flush(self) -> None:
        for out in self.tracking.drain():
            match out:
                case Emit():
                    self._emit(out)
                case Parts():
                    self._emit_parts(out)
                case Alarm(verdict=v):
                    self._on_verdict(v)
                case Timer(key=key, delay_s=delay):
                    if self._timer is not None:
                        self._timer.cancel()
                    self._timer = asyncio.get_running_loop().call_later(delay, self._grace, key)
                case Notice(text=text):
                    self._to_ground(d.MAVLink_statustext_message(
                        d.MAV_SEVERITY_WARNING, text.encode("ascii")[:50], 0, 0))
                case Restarted():
                    self.bringup.restart(time.monotonic())

    def _grace(self, key: tuple[float, int]) -> None:
        self._timer = None
        self.tracking.grace(key)
        self._flush()

    def _emit(self, e: Emit) -> None:
        est = e.message
        raws = packed_estimate.encode_round(self.codec, est, e.flags, self.sc.dt_s,
                                            self.sc.fusion.encoding,
                                            now_s=time.time() if self.key else None)
        self.links.send_round(raws, est.is_final)
        self.counters["sent"] += len(raws)
        if self.cpu_at_first_tick_s is None:
            self.cpu_at_first_tick_s = time.process_time()
            self.switches_at_first_tick = context_switches()
        if e.obs_wall is not None:
            if est.is_final:
                self.latency_s.append(time.perf_counter() - e.obs_wall)
            elif e.first:
                self.local_latency_s.append(time.perf_counter() - e.obs_wall)
        if not est.is_final:
            return
        assert isinstance(est, Estimate)
        self.counters["published"] += 1
        self._guide()
        if self.telemetry is not None:
            self.telemetry.state(self, est)

    def _emit_parts(self, p: Parts) -> None:
        """A track set's parts (a round, or the step's published tracks), batched."""
        now_s = time.time() if self.key else None
        raws = mc.batch([self.codec.encode(m, now_s=now_s) for m in p.msgs])
        self.links.send_round(raws, p.final)
        self.counters["sent"] += len(raws)
        if self.cpu_at_first_tick_s is None:
            self.cpu_at_first_tick_s = time.process_time()
            self.switches_at_first_tick = context_switches()
        if p.final:
            self.counters["published"] += 1
            self._guide()
            if self.telemetry is not None and self.follower.final is not None:
                self.telemetry.state(self, self.follower.final, p.tracks, p.health)

    def _guide(self) -> None:
        """The guidance's messages for this estimate (the slot's setpoints, FOLLOW_TARGET);
        with a bearing sensor the setpoints turn the vehicle to look at the target."""
        yaw = None if self.detector is None else self.detector.yaw
        for msg in self.guidance.messages(self.follower, self.bringup.wants_setpoints, yaw):
            self.link.send(self.guidance_codec.encode(
                msg, now_s=time.time() if self.key else None))
            self.counters["sent"] += 1

    def _on_verdict(self, v: Verdict) -> None:
        self.verdicts.append(v)
        log.info("verdict t=%.2f %s %s subject=%d peer=%d", v.t_s, v.kind.name, v.state.name,
                 v.subject, v.peer)
        self._to_ground(mc.verdict_to_msg(v))
        if self.telemetry is not None:
            self.telemetry.event(self, v)
