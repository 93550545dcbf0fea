"""One follower's process: a thin asyncio shell around `fleettrack.core.follower.Follower`.

Inputs (one UDP socket): FOLLOW_TARGET observations from this follower's sensor
(system = our id, component 100) or GLOBAL_POSITION_INT from the target system;
the autopilot's LOCAL_POSITION_NED, whose time_boot_ms is the run's clock and
ticks the filter; neighbours' FLEET_ESTIMATE messages, routed by the link hub.
Outputs: FLEET_ESTIMATE (each fusion round and the step's final estimate) and
FLEET_VERDICT to the hub, SET_POSITION_TARGET_LOCAL_NED to the autopilot,
HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER, component 191) to both.

Process faults. A companion started (or restarted) while the run is under way
starts its filter from the scenario prior predicted, step by step of the
scenario's dt, to its first clock tick, and its timeout detectors from that
tick, so a late start raises no LOC/CN alarm of its own and the fusion pulls it
in within a few steps. When the clock stops (no tick for `SIM_LOST_S` wall
seconds: the simulator died) the companion sends no new setpoint, so the
autopilot holds the last one; it counts `sim_lost`, logs it and reports a
FLEET_VERDICT kind PROCESS (and a STATUSTEXT) to the hub; the first tick after
that counts `sim_resumed` and clears the verdict. A restarted simulator re-runs
the scenario from t = 0: `CLOCK_RESET_TICKS` increasing ticks in a row more than
`CLOCK_RESET_S` below the last one are a clock reset (`clock_resets`): the
follower restarts from the prior and the autopilot is armed again. A lone stale
or replayed tick is only counted (`stale_ticks`).
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import time
from typing import Any

import numpy as np

from companion.config import CompanionConfig
from fleettrack.core.follower import Follower
from fleettrack.core.kalman import predict_state
from fleettrack.core.types import (
    Contribution,
    Estimate,
    FaultKind,
    Observation,
    Verdict,
    VerdictState,
)
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.mavlink.geo import Home
from fleettrack.runtime import resolve_udp, run_until_stopped, scheduling, udp_socket
from fleettrack.scenario import Scenario

log = logging.getLogger(__name__)
dialect = mc.dialect

TYPE_MASK_POS_VEL = 64 | 128 | 256 | 1024 | 2048  # ignore accel, yaw, yaw rate
MAV_FRAME_LOCAL_NED = 1
GRACE_FRACTION = 0.3
"""A fusion round waits this fraction of a tick period for a missing neighbour ..."""
GRACE_MIN_S = 0.02
"""... but never less than this: under load a late message is likelier than a lost one."""
LOCKSTEP_GRACE_S = 0.25
"""Under a lockstep simulator (FLEET_SYNC seen) the hub says when a stage is over; the
timer only guards against a hub that died."""
SIM_LOST_S = 1.5
"""Wall seconds without a clock tick (once ticks have come) after which the simulator is lost."""
WATCHDOG_PERIOD_S = 0.1
CLOCK_RESET_S = 1.0
"""A tick this far (simulation seconds) below the last one may be a restarted simulator ..."""
CLOCK_RESET_TICKS = 3
"""... when this many such ticks arrive in a row, increasing: then the follower is reset."""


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
        self.follower = self._new_follower(0.0)
        self.home = Home(scenario.home.lat_deg, scenario.home.lon_deg, scenario.home.alt_m)
        self.key = signing_key
        allowed = ids.fleet_systems(scenario.n_uavs) | {cfg.target_sysid, ids.GROUND_SYSTEM}
        self.codec = mc.Codec(cfg.uav, ids.COMPANION_COMPONENT, signing_key=signing_key,
                              allowed_systems=frozenset(allowed), light_estimates=True)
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
        self.vehicle_m: tuple[float, float] | None = None  # own autopilot's position, E/N m
        self.latency_s: collections.deque[float] = collections.deque(maxlen=200_000)
        # observation in -> this follower's own first estimate message out (its processing)
        self.local_latency_s: collections.deque[float] = collections.deque(maxlen=200_000)
        self.verdicts: list[Verdict] = []
        self.active_faults: set[tuple[int, int]] = set()
        self.acked: set[int] = set()
        self._transport: asyncio.DatagramTransport | None = None
        self._hub: tuple[str, int] | None = None
        self._autopilot: tuple[str, int] | None = None
        self._grace: asyncio.TimerHandle | None = None
        self._grace_key: tuple[float, int] | None = None
        self.lockstep = False
        self.cpu_at_first_tick_s: float | None = None
        self._reset_run: list[float] = []
        self.sim_lost = False
        self.clock_wall: float | None = None  # wall time of the last clock tick, stale or not
        self.stop = asyncio.Event()

    def _new_follower(self, t_first_s: float) -> Follower:
        """A follower whose first tick is `t_first_s`: the prior predicted to one dt before it.

        The prediction composes steps of the scenario's dt (one long step is not the same
        for the paper's discrete model), so a late start sees what a follower that ran
        from t = 0 without any input would have.
        """
        sc = self.sc
        cfg = sc.follower_config(self.uav)
        x, P = sc.prior()
        steps = max(0, int((t_first_s + 1e-9) // sc.dt_s) - 1)
        for _ in range(steps):
            x, P = predict_state(cfg.model, x, P, sc.dt_s)
        t0 = steps * sc.dt_s
        if t0 > 0:
            log.info("first clock tick at t=%.2f s: filter starts from the prior at %.2f s",
                     t_first_s, t0)
        return Follower(cfg, x, P, t0)

    # -- plumbing ---------------------------------------------------------------

    def _send(self, msg: Any, addr: tuple[str, int] | None) -> None:
        if addr is None or self._transport is None:
            return
        self._send_raw(self.codec.encode(msg, now_s=time.time() if self.key else None), addr)

    def _send_raw(self, raw: bytes, addr: tuple[str, int] | None) -> None:
        if addr is None or self._transport is None:
            return
        self._transport.sendto(raw, addr)
        self.counters["sent"] += 1

    def _send_estimate(self, est: Estimate | Contribution, flags: int = 0) -> None:
        self._send_raw(self.codec.encode_estimate(
            est, flags, now_s=time.time() if self.key else None), self._hub)

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _Socket(self),
            sock=udp_socket(self.cfg.bind, self.cfg.ports.companion(self.uav)))
        self._hub = await resolve_udp(*self.cfg.hub_address())
        self._autopilot = await resolve_udp(*self.cfg.autopilot_address())

    # -- the process ------------------------------------------------------------

    async def run(self) -> None:
        await self.open()
        tasks = {"heartbeat": self._heartbeat, "arm": self._arm, "watchdog": self._watchdog}
        if self.telemetry is not None:
            tasks["telemetry"] = self.telemetry.run
        try:
            await run_until_stopped(self.stop, tasks)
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
        attempt = 0
        while True:  # acks are cleared when the simulator restarts: arm again then
            missing = [(c, p1, p2) for c, p1, p2 in wanted if c not in self.acked]
            if not missing:
                attempt = 0
                await asyncio.sleep(0.5)
                continue
            attempt += 1
            for cmd, p1, p2 in missing:
                self._send(dialect.MAVLink_command_long_message(
                    self.uav, ids.AUTOPILOT_COMPONENT, cmd, min(attempt, 255), p1, p2,
                    0, 0, 0, 0, 0), self._autopilot)
            await asyncio.sleep(0.5)

    async def _watchdog(self) -> None:
        while True:
            await asyncio.sleep(WATCHDOG_PERIOD_S)
            self.check_clock(time.perf_counter())

    def check_clock(self, now: float) -> None:
        """Declare the simulator lost when its clock ticks stopped `SIM_LOST_S` ago."""
        if self.sim_lost or self.clock_wall is None:
            return
        if now - self.clock_wall > SIM_LOST_S:
            self.sim_lost = True
            self.counters["sim_lost"] += 1
            log.warning("simulator lost: no clock tick for %.1f s (last t=%.2f s); holding the "
                        "last setpoint", now - self.clock_wall, self.last_tick_s)
            self._process_verdict(VerdictState.DETECTED, self.follower.t_s)
            self._status(f"uav{self.uav}: simulator lost, holding setpoint")

    def _process_verdict(self, state: VerdictState, t_s: float) -> None:
        self._on_verdict(Verdict(t_s, self.uav, FaultKind.PROCESS, state, self.uav,
                                 peer=ids.GROUND_SYSTEM))

    def _status(self, text: str) -> None:
        self._send(dialect.MAVLink_statustext_message(
            dialect.MAV_SEVERITY_WARNING, text.encode("ascii")[:50], 0, 0), self._hub)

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
        estimates = False
        for msg in self.codec.decode(data, now_s=time.time() if self.key else None):
            name = msg.get_type()
            src, comp = msg.get_srcSystem(), msg.get_srcComponent()
            if name == "FLEET_ESTIMATE":
                estimates |= self._on_estimate(msg, src, comp)
            elif name == "LOCAL_POSITION_NED":
                if src == self.uav and comp == ids.AUTOPILOT_COMPONENT:
                    self.vehicle_m = (msg.y, msg.x)  # east, north (for the ground's view)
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
                elif not (src == self.uav and comp == ids.AUTOPILOT_COMPONENT):
                    self.counters["foreign"] += 1  # own autopilot's GPS is not the target
            elif name == "FLEET_SYNC":
                if src == ids.GROUND_SYSTEM:
                    self._on_sync(msg.time_usec / 1e6, msg.stage)
            elif (name == "COMMAND_ACK" and src == self.uav
                  and msg.result == dialect.MAV_RESULT_ACCEPTED):
                self.acked.add(msg.command)
        if estimates:  # a round's inputs come bundled: fuse once they are all in
            self._pump()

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

    def _on_estimate(self, msg: Any, src: int, comp: int) -> bool:
        """Hand a neighbour's message to the core; True if it took it."""
        if comp != ids.COMPANION_COMPONENT or msg.uav_id != src:
            self.counters["foreign"] += 1
            return False
        try:
            est = mc.message_from_msg(msg, decoded=True)
        except ValueError:
            self.counters["rejected"] += 1
            return False
        self.counters["neighbour_messages"] += 1
        self.follower.receive(est)
        return True

    def _on_tick(self, t_s: float, now: float) -> None:
        self.clock_wall = now
        if self.sim_lost:
            self.sim_lost = False
            self.counters["sim_resumed"] += 1
            log.warning("simulator back: clock tick t=%.2f s", t_s)
            self._process_verdict(VerdictState.CLEARED, t_s)
        if t_s <= self.last_tick_s + 1e-9:
            if not self._clock_reset(t_s):
                self.counters["stale_ticks"] += 1
                return
            self._reset(t_s)
        else:
            self._reset_run.clear()
        if self.follower.counters.steps == 0 and t_s > 1.5 * self.sc.dt_s \
                and self.follower.t_s == 0.0:
            self.follower = self._new_follower(t_s)  # started late: join the run where it is
        if self.last_tick_wall is not None:
            period = now - self.last_tick_wall
            self.tick_period_wall += 0.2 * (min(period, 1.0) - self.tick_period_wall)
        if self.last_tick_wall is None:
            self.cpu_at_first_tick_s = time.process_time()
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
        self._emit(start.message)  # the neighbours wait for this one: it goes first
        if self.step_obs_wall is not None:
            self.local_latency_s.append(time.perf_counter() - self.step_obs_wall)
        for v in start.verdicts:
            self._on_verdict(v)
        self._pump()

    def _clock_reset(self, t_s: float) -> bool:
        """True once `CLOCK_RESET_TICKS` increasing ticks far below the last one came in a row."""
        if t_s > self.last_tick_s - CLOCK_RESET_S:
            self._reset_run.clear()
            return False
        run = self._reset_run
        if run and t_s <= run[-1] + 1e-9:
            run.clear()
        run.append(t_s)
        return len(run) >= CLOCK_RESET_TICKS

    def _reset(self, t_s: float) -> None:
        """The simulator restarted its run: start over from the prior, arm again."""
        log.warning("clock went back from t=%.2f s to t=%.2f s: simulator restarted, "
                    "filter reset", self.last_tick_s, t_s)
        self.counters["clock_resets"] += 1
        if self._grace is not None:
            self._grace.cancel()
            self._grace = None
        self.follower = self._new_follower(t_s)
        self.pending = None
        self.step_obs_wall = None
        self.last_tick_s = -1.0
        self.last_tick_wall = None
        self.acked.clear()
        self._reset_run.clear()
        self._status(f"uav{self.uav}: clock reset to {t_s:.1f} s, filter restarted")

    # -- the step ---------------------------------------------------------------

    def _pump(self) -> None:
        f = self.follower
        while f.in_step and f.round_complete():
            self._emit(f.advance())
        if f.in_step:
            self._arm_grace()

    def _arm_grace(self) -> None:
        f = self.follower
        # lockstep: one timer a step (it only guards against a dead hub); else one a round
        key = (f.t_s, -1 if self.lockstep else f.stage)
        if self._grace is not None:
            if self._grace_key == key:
                return  # this round's timer is already running
            self._grace.cancel()
        self._grace_key = key
        loop = asyncio.get_running_loop()
        grace = (LOCKSTEP_GRACE_S if self.lockstep
                 else max(GRACE_FRACTION * self.tick_period_wall, GRACE_MIN_S))
        self._grace = loop.call_later(grace, self._on_grace, key)

    def _on_sync(self, t_s: float, stage: int) -> None:
        """Lockstep simulator: every message of this stage has been routed; stop waiting."""
        self.lockstep = True
        f = self.follower
        if f.in_step and abs(f.t_s - t_s) < 1e-6 and f.stage == stage:
            self.counters["rounds_synced"] += 1
            self._emit(f.advance())
            self._pump()

    def _on_grace(self, key: tuple[float, int]) -> None:
        self._grace = None
        f = self.follower
        if f.in_step and f.t_s == key[0] and key[1] in (-1, f.stage):
            self.counters["rounds_timed_out"] += 1
            self._emit(f.advance())
            self._pump()

    def _emit(self, est: Estimate | Contribution) -> None:
        if est.is_final:
            self._publish(est)
        else:
            self._send_estimate(est)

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
        self._send_estimate(est, self._flags())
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
            # CPU seconds of this process, and those spent since the run's first tick
            "cpu_s": time.process_time(),
            "cpu_flying_s": (time.process_time() - self.cpu_at_first_tick_s
                             if self.cpu_at_first_tick_s is not None else 0.0),
            "steps": self.follower.counters.steps,
            "counters": dict(self.counters),
            "core": {k: getattr(self.follower.counters, k)
                     for k in self.follower.counters.__dataclass_fields__},
            "codec": self.codec.counters.as_dict(),
            "internal_errors": self.internal_errors,
            "scheduling": scheduling(),
            # observation in -> published (fused) estimate out: includes the 3 consensus rounds
            "latency_ms": _percentiles(lat),
            # observation in -> own estimate message out: the companion's processing alone
            "local_latency_ms": _percentiles(np.array(self.local_latency_s) * 1e3),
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


def _percentiles(ms: np.ndarray) -> dict:
    return {
        "samples": int(ms.size),
        "p50": float(np.percentile(ms, 50)) if ms.size else None,
        "p99": float(np.percentile(ms, 99)) if ms.size else None,
        "max": float(ms.max()) if ms.size else None,
    }
