"""One follower's process: a thin asyncio shell around `fleettrack.core.follower.Follower`.

Inputs (one UDP socket): FOLLOW_TARGET observations from this follower's sensor
(system = our id, component 100) or GLOBAL_POSITION_INT from the target system;
the autopilot's LOCAL_POSITION_NED, whose time_boot_ms is the run's clock and
ticks the filter; neighbours' FLEET_ESTIMATE messages, routed by the link hub.
Outputs: FLEET_ESTIMATE (each fusion round and the step's final estimate) and
FLEET_VERDICT to the hub, SET_POSITION_TARGET_LOCAL_NED to the autopilot,
HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER, component 191) to both.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import signal
import time
from typing import Any

import numpy as np

from companion.config import CompanionConfig
from fleettrack.core.follower import Follower
from fleettrack.core.types import Estimate, Observation, Verdict
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.mavlink.geo import Home
from fleettrack.runtime import udp_socket
from fleettrack.scenario import Scenario

log = logging.getLogger(__name__)
dialect = mc.dialect

TYPE_MASK_POS_VEL = 64 | 128 | 256 | 1024 | 2048  # ignore accel, yaw, yaw rate
MAV_FRAME_LOCAL_NED = 1
GRACE_FRACTION = 0.3
"""A fusion round waits this fraction of a tick period for a missing neighbour ..."""
GRACE_MIN_S = 0.02
"""... but never less than this: under load a late message is likelier than a lost one."""


class _Socket(asyncio.DatagramProtocol):
    def __init__(self, node: CompanionNode):
        self.node = node

    def datagram_received(self, data: bytes, addr: Any) -> None:
        try:
            self.node.on_datagram(data, addr)
        except Exception:  # a bug must not kill the flight loop: count it and go on
            self.node.internal_errors += 1
            log.exception("error handling a datagram")

    def error_received(self, exc: Exception) -> None:
        log.debug("udp error: %s", exc)


class CompanionNode:
    def __init__(self, cfg: CompanionConfig, scenario: Scenario, signing_key: bytes | None = None,
                 telemetry: Any = None):
        self.cfg = cfg
        self.sc = scenario
        self.uav = cfg.uav
        if cfg.uav > scenario.n_uavs:
            raise ValueError(f"--id {cfg.uav} is outside the scenario's fleet of {scenario.n_uavs}")
        x0, P0 = scenario.prior()
        self.follower = Follower(scenario.follower_config(cfg.uav), x0, P0, 0.0)
        self.home = Home(scenario.home.lat_deg, scenario.home.lon_deg, scenario.home.alt_m)
        self.key = signing_key
        allowed = ids.fleet_systems(scenario.n_uavs) | {cfg.target_sysid, ids.GROUND_SYSTEM}
        self.codec = mc.Codec(cfg.uav, ids.COMPANION_COMPONENT, signing_key=signing_key,
                              allowed_systems=frozenset(allowed))
        self.telemetry = telemetry
        self.var = (scenario.sensor.sigma_m**2, scenario.sensor.sigma_m**2)
        self.pending: Observation | None = None
        self.pending_wall = 0.0
        self.step_obs_wall: float | None = None
        self.last_tick_s = -1.0
        self.last_tick_wall: float | None = None
        self.tick_period_wall = 0.05
        self.counters: collections.Counter[str] = collections.Counter()
        self.internal_errors = 0
        self.latency_s: collections.deque[float] = collections.deque(maxlen=200_000)
        self.verdicts: list[Verdict] = []
        self.active_faults: set[tuple[int, int]] = set()
        self.acked: set[int] = set()
        self._transport: asyncio.DatagramTransport | None = None
        self._hub: tuple[str, int] | None = None
        self._autopilot: tuple[str, int] | None = None
        self._grace: asyncio.TimerHandle | None = None
        self.stop = asyncio.Event()

    # -- plumbing ---------------------------------------------------------------

    def _send(self, msg: Any, addr: tuple[str, int] | None) -> None:
        if addr is None or self._transport is None:
            return
        raw = self.codec.encode(msg, now_s=time.time() if self.key else None)
        self._transport.sendto(raw, addr)
        self.counters["sent"] += 1

    async def _resolve(self, host: str, port: int) -> tuple[str, int]:
        loop = asyncio.get_running_loop()
        delay = 0.1
        while True:
            try:
                info = await loop.getaddrinfo(host, port, type=2)
                return info[0][4][:2]
            except OSError:
                log.info("waiting for %s to resolve", host)
                await asyncio.sleep(delay)
                delay = min(delay * 2, 2.0)

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _Socket(self), sock=udp_socket(self.cfg.bind, self.cfg.ports.companion(self.uav)))
        self._hub = await self._resolve(*self.cfg.hub_address())
        self._autopilot = await self._resolve(*self.cfg.autopilot_address())

    # -- the process ------------------------------------------------------------

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self.stop.set)
        await self.open()
        try:
            async with asyncio.TaskGroup() as tg:
                tasks = [
                    tg.create_task(self._heartbeat(), name="heartbeat"),
                    tg.create_task(self._arm(), name="arm"),
                ]
                if self.telemetry is not None:
                    tasks.append(tg.create_task(self.telemetry.run(), name="telemetry"))
                await self.stop.wait()
                for task in tasks:
                    task.cancel()
        finally:
            if self._transport is not None:
                self._transport.close()
            self._write_stats()

    async def _heartbeat(self) -> None:
        hb = dialect.MAVLink_heartbeat_message(
            dialect.MAV_TYPE_ONBOARD_CONTROLLER, dialect.MAV_AUTOPILOT_INVALID, 0, 0,
            dialect.MAV_STATE_ACTIVE, 3)
        while True:
            self._send(hb, self._hub)
            self._send(hb, self._autopilot)
            self._send_counters()
            await asyncio.sleep(1.0)

    async def _arm(self) -> None:
        """GUIDED and armed, as a companion does with ArduPilot; retried until acknowledged."""
        wanted = ((dialect.MAV_CMD_DO_SET_MODE, 1.0, 4.0), (dialect.MAV_CMD_COMPONENT_ARM_DISARM,
                                                          1.0, 0.0))
        for attempt in range(600):
            missing = [(c, p1, p2) for c, p1, p2 in wanted if c not in self.acked]
            if not missing:
                return
            for cmd, p1, p2 in missing:
                self._send(dialect.MAVLink_command_long_message(
                    self.uav, ids.AUTOPILOT_COMPONENT, cmd, min(attempt, 255), p1, p2,
                    0, 0, 0, 0, 0), self._autopilot)
            await asyncio.sleep(0.5)

    def _send_counters(self) -> None:
        c = self.codec.counters
        msg = mc.counters_msg(self.follower.t_s, self.uav, received=c.received,
                              dropped=c.dropped + self.counters["late"],
                              rejected=c.rejected + self.counters["foreign"],
                              bad_crc=c.bad_crc, unknown=c.unknown_msgid,
                              published=self.counters["published"])
        self._send(msg, self._hub)

    # -- receiving --------------------------------------------------------------

    def on_datagram(self, data: bytes, addr: Any) -> None:
        now = time.perf_counter()
        for msg in self.codec.decode(data, now_s=time.time() if self.key else None):
            name = msg.get_type()
            src, comp = msg.get_srcSystem(), msg.get_srcComponent()
            if name == "FLEET_ESTIMATE":
                self._on_estimate(msg, src, comp)
            elif name == "LOCAL_POSITION_NED":
                if src == self.uav and comp == ids.AUTOPILOT_COMPONENT:
                    self._on_tick(msg.time_boot_ms / 1000.0, now)
                else:
                    self.counters["foreign"] += 1
            elif name == "FOLLOW_TARGET":
                if src == self.uav and comp == ids.SENSOR_COMPONENT:
                    self._on_observation(mc.observation_from_follow_target, msg, now)
                else:
                    self.counters["foreign"] += 1
            elif name == "GLOBAL_POSITION_INT":
                if src == self.cfg.target_sysid:
                    self._on_observation(
                        lambda m, h: mc.observation_from_global_position_int(m, h, self.var),
                        msg, now)
            elif name == "COMMAND_ACK":
                if src == self.uav and msg.result == dialect.MAV_RESULT_ACCEPTED:
                    self.acked.add(msg.command)

    def _on_observation(self, convert: Any, msg: Any, now: float) -> None:
        try:
            obs = convert(msg, self.home)
        except ValueError:
            self.counters["rejected"] += 1
            return
        if obs.t_s <= self.last_tick_s + 1e-9:
            self.counters["late"] += 1  # its step is already under way: not fused as new
            return
        self.counters["observations"] += 1
        self.pending = obs
        self.pending_wall = now

    def _on_estimate(self, msg: Any, src: int, comp: int) -> None:
        if comp != ids.COMPANION_COMPONENT or msg.uav_id != src:
            self.counters["foreign"] += 1
            return
        try:
            est = mc.estimate_from_msg(msg)
        except ValueError:
            self.counters["rejected"] += 1
            return
        self.counters["neighbour_messages"] += 1
        self.follower.receive(est)
        self._pump()

    def _on_tick(self, t_s: float, now: float) -> None:
        if t_s <= self.last_tick_s + 1e-9:
            self.counters["stale_ticks"] += 1
            return
        if self.last_tick_wall is not None:
            period = now - self.last_tick_wall
            self.tick_period_wall += 0.2 * (min(period, 1.0) - self.tick_period_wall)
        self.last_tick_wall = now
        self.last_tick_s = t_s
        f = self.follower
        if f.in_step:  # the last step's rounds did not complete before this tick
            self.counters["rounds_cut"] += 1
            self._publish(f.finish_step())
        obs = self.pending
        self.pending = None
        self.step_obs_wall = None
        if obs is not None and abs(obs.t_s - t_s) > 1e-6:
            self.counters["late"] += 1
            obs = None
        if obs is not None:
            self.step_obs_wall = self.pending_wall
        if t_s <= f.t_s and f.counters.steps > 0:
            return
        start = f.begin_step(t_s, obs)
        for v in start.verdicts:
            self._on_verdict(v)
        self._emit(start.message)
        self._pump()

    # -- the step ---------------------------------------------------------------

    def _pump(self) -> None:
        f = self.follower
        while f.in_step and f.round_complete():
            self._emit(f.advance())
        if f.in_step:
            self._arm_grace()

    def _arm_grace(self) -> None:
        if self._grace is not None:
            self._grace.cancel()
        f = self.follower
        key = (f.t_s, f.stage)
        loop = asyncio.get_running_loop()
        grace = max(GRACE_FRACTION * self.tick_period_wall, GRACE_MIN_S)
        self._grace = loop.call_later(grace, self._on_grace, key)

    def _on_grace(self, key: tuple[float, int]) -> None:
        f = self.follower
        if f.in_step and (f.t_s, f.stage) == key:
            self.counters["rounds_timed_out"] += 1
            self._emit(f.advance())
            self._pump()

    def _emit(self, est: Estimate) -> None:
        if est.is_final:
            self._publish(est)
        else:
            self._send(mc.estimate_to_msg(est), self._hub)

    def _flags(self) -> int:
        f = self.follower
        flags = mc.EstimateFlags.NONE
        if f.isolated:
            flags |= mc.EstimateFlags.OBSERVATION_ISOLATED
        if f.loc.active:
            flags |= mc.EstimateFlags.LOC_ACTIVE
        if any(d.active for d in f.cn.values()):
            flags |= mc.EstimateFlags.CN_ACTIVE
        return int(flags)

    def _publish(self, est: Estimate) -> None:
        self._send(mc.estimate_to_msg(est, self._flags()), self._hub)
        self.counters["published"] += 1
        if self.step_obs_wall is not None:
            self.latency_s.append(time.perf_counter() - self.step_obs_wall)
            self.step_obs_wall = None
        sp = self.follower.setpoint()
        alt = 20.0
        msg = dialect.MAVLink_set_position_target_local_ned_message(
            int(round(sp.t_s * 1000)), self.uav, ids.AUTOPILOT_COMPONENT, MAV_FRAME_LOCAL_NED,
            TYPE_MASK_POS_VEL, sp.position_m[1], sp.position_m[0], -alt,
            sp.velocity_mps[1], sp.velocity_mps[0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._send(msg, self._autopilot)
        if self.telemetry is not None:
            self.telemetry.state(self, est)

    def _on_verdict(self, v: Verdict) -> None:
        self.verdicts.append(v)
        log.info("verdict t=%.2f %s %s subject=%d peer=%d", v.t_s, v.kind.name, v.state.name,
                 v.subject, v.peer)
        self._send(mc.verdict_to_msg(v), self._hub)
        if self.telemetry is not None:
            self.telemetry.event(self, v)

    # -- the end ----------------------------------------------------------------

    def stats(self) -> dict:
        lat = np.array(self.latency_s) * 1e3
        return {
            "uav": self.uav,
            "steps": self.follower.counters.steps,
            "counters": dict(self.counters),
            "core": {k: getattr(self.follower.counters, k)
                     for k in self.follower.counters.__dataclass_fields__},
            "codec": self.codec.counters.as_dict(),
            "internal_errors": self.internal_errors,
            "latency_ms": {
                "samples": int(lat.size),
                "p50": float(np.percentile(lat, 50)) if lat.size else None,
                "p99": float(np.percentile(lat, 99)) if lat.size else None,
                "max": float(lat.max()) if lat.size else None,
            },
            "verdicts": [
                {"t_s": v.t_s, "kind": v.kind.name, "state": v.state.name, "subject": v.subject,
                 "peer": v.peer} for v in self.verdicts
            ],
        }

    def _write_stats(self) -> None:
        if self.cfg.stats_path is None:
            return
        try:
            self.cfg.stats_path.write_text(json.dumps(self.stats(), indent=2) + "\n")
        except OSError as exc:
            log.error("cannot write stats to %s: %s", self.cfg.stats_path, exc)
