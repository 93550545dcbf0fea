"""The ground/target simulator process: a thin asyncio shell around pure decisions.

Per step of the simulation clock it advances the simulated autopilots, sends
each follower its observation (FOLLOW_TARGET as the follower's sensor) and its
autopilot's telemetry (the companion's clock tick), and records the truth. Every
follower-to-follower estimate passes through the hub socket, where the link
emulator decides whether and when it reaches each neighbour. Everything sent
and received is written to one tlog.

What the tlog holds, exactly (sim-stats.json reconciles with it): every message
the simulator sent on a follower link (sensors, autopilots, command acks) and
the target's GLOBAL_POSITION_INT to the ground station, every record-only
message (run header, fault labels and commands, link drops, the closing
STATUSTEXT), and every message received and decoded on the hub and autopilot
ports. For each message type, tlog count = sent - sent_unrecorded + received;
`records` is the tlog's record count. `sent_unrecorded` holds the ground-station
copies of the autopilots' HEARTBEAT/GLOBAL_POSITION_INT and the target's
HEARTBEAT (telemetry for a GCS, not part of the run), and the hub's FLEET_SYNC
stage announcements (derivable from the recorded estimates). Estimates the hub forwards
are the received bytes passed on, not recorded again:
forwarded = routed FLEET_ESTIMATEs x 2 neighbours - FLEET_DROP records, where
routed = received FLEET_ESTIMATE - drops["foreign"]. On SIGTERM the run ends
with a closing STATUSTEXT (id `ids.RUN_END_STATUSTEXT_ID`, 4243) and the tlog is flushed
and fsynced; on SIGKILL at most the unflushed last half second is lost and the
file ends on a whole record.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fleettrack.core.autopilot import SimulatedAutopilot
from fleettrack.core.follower import ring_neighbours
from fleettrack.core.link import LinkEmulator, LiveFaults, decide_observation, step_index
from fleettrack.core.types import FINAL_STAGE, FaultKind, Setpoint
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.mavlink.geo import Home
from fleettrack.runtime import resolve_udp, run_until_stopped, scheduling, udp_socket
from fleettrack.scenario import Scenario
from fleettrack.scenario.world import World
from fleettrack.tlog.writer import TlogWriter
from sim.config import SimConfig
from sim.pacing import CATCH_UP_S, Pacer

if TYPE_CHECKING:
    from fleettrack.telemetry.topics import FaultCommand

log = logging.getLogger(__name__)
dialect = mc.dialect


_RELEASED: list[bytes | None] = []
"""Marks a follower's round inputs as sent: later ones go straight through."""

DATAGRAM_BUDGET = 8192
"""Most bytes of MAVLink packets batched into one UDP datagram."""

GLOBAL_POSITION_EVERY = 5
"""GLOBAL_POSITION_INT to the companion every 5th step (2 Hz); LOCAL_POSITION_NED every step."""

LOCKSTEP_MISSES_TO_DROP = 3
"""A follower that misses this many step barriers in a row is no longer waited for."""

MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_NAV_TAKEOFF = 22
COPTER_GUIDED = 4

LIVE_FAULT_KINDS = {"loc": FaultKind.LOC, "cn": FaultKind.CN, "bias": FaultKind.SENSOR}
"""Fault command kinds the live path (`LiveFaults`) can apply; the rest are scheduled only."""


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
        self.cfg = cfg
        self.sc = scenario
        self.world = world
        self.writer = writer
        self.key = signing_key
        self.telemetry = telemetry
        self.n = scenario.n_uavs
        self.dt = scenario.dt_s
        self.steps = world.steps
        self.home = Home(scenario.home.lat_deg, scenario.home.lon_deg, scenario.home.alt_m)
        self.live = LiveFaults()
        self.link = LinkEmulator(world.link_ok[0], self.n, scenario.fusion.rounds,
                                 scenario.links.latency_ms / 1e3, scenario.links.jitter_ms / 1e3,
                                 seed=(cfg.seed or scenario.seed) + 7919 * cfg.run,
                                 live=self.live)
        fleet = ids.fleet_systems(self.n)

        def codec(system: int, component: int, hub: bool = False) -> mc.Codec:
            return mc.Codec(system, component, signing_key=signing_key, allowed_systems=fleet,
                            light_estimates=hub)

        # the hub's: estimates are routed and recorded, their values never read here
        self.ground = codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT, hub=True)
        self.target = codec(ids.TARGET_SYSTEM, ids.TARGET_COMPONENT)
        self.sensors = {i: codec(i, ids.SENSOR_COMPONENT) for i in self._uavs()}
        self.autopilot_codecs = {i: codec(i, ids.AUTOPILOT_COMPONENT) for i in self._uavs()}
        truth0 = world.truth[0, 0]
        self.autopilots = {}
        for i in self._uavs():
            angle = 2.0 * math.pi * (i - 1) / self.n
            start = (truth0[0] + scenario.radius_m * math.cos(angle),
                     truth0[1] + scenario.radius_m * math.sin(angle))
            self.autopilots[i] = SimulatedAutopilot(i, start)
        self.t_s = 0.0
        self.step = -1
        self.joined: dict[int, float] = {}
        self.sent: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self.drops: Counter[str] = Counter()
        self.forwarded = 0
        self.records = 0
        self.unrecordable = 0
        self.sent_unrecorded: Counter[str] = Counter()
        self._ring = {i: ring_neighbours(i, self.n) for i in self._uavs()}
        self._hub: asyncio.DatagramTransport | None = None
        self._ap: dict[int, asyncio.DatagramTransport] = {}
        self._addr: dict[int, tuple[str, int]] = {}
        self._ap_peer: dict[int, Any] = {}
        self._fault_on = [False] * len(scenario.faults)
        self._fault_off = [False] * len(scenario.faults)
        # live faults now applied: key -> (fault_index, command, onset_s); see apply_fault_command
        self.live_faults: dict[tuple[Any, ...], tuple[int, FaultCommand, float]] = {}
        self._live_count = 0
        self.stop = asyncio.Event()
        self.finished = False
        # lockstep: the clock waits for every live follower's final estimate of a step
        self._outbox: dict[tuple[int, tuple[str, int]],
                           tuple[Any, tuple[str, int], list[bytes]]] = {}
        self._flush_scheduled = False
        self._held: dict[int, list[bytes]] = {}
        self._finals: set[int] = set()
        self._stage_seen = {}
        self._stage_synced = set()
        self._stage_dropped: dict[int, set[int]] = {}
        self._barrier = asyncio.Event()
        self._missed: Counter[int] = Counter()
        self._members: set[int] = set()
        self._expected_inputs: dict[int, int] = {}
        # (stage, dst) -> this round's messages for dst decided so far, or _RELEASED
        self._inputs: dict[tuple[int, int], list[bytes | None]] = {}
        self.barrier_timeouts = 0
        self.pacer: Pacer | None = None
        self.wall_s = 0.0
        self.cpu_at_start_s = time.process_time()

    def _uavs(self) -> range:
        return range(1, self.n + 1)

    # -- plumbing ---------------------------------------------------------------

    def _now_us(self) -> int:
        return int(time.time() * 1e6)

    def _record(self, raw: bytes, t_us: int | None = None) -> None:
        try:
            self.writer.write(self._now_us() if t_us is None else t_us, raw, framed=True)
            self.records += 1
        except ValueError:
            self.unrecordable += 1

    def _send(self, codec: mc.Codec, msg: Any, addr: tuple[str, int] | None,
              transport: asyncio.DatagramTransport | None = None, record: bool = True) -> None:
        raw = codec.encode(msg, now_s=time.time() if self.key else None)
        if record:
            self._record(raw)
        else:
            self.sent_unrecorded[msg.get_type()] += 1
        self.sent[msg.get_type()] += 1
        tr = transport or self._hub
        if addr is not None and tr is not None:
            self._queue(tr, addr, raw)

    def _queue(self, tr: asyncio.DatagramTransport, addr: tuple[str, int], raw: bytes) -> None:
        """Send soon: what one turn of the loop sends to one address leaves as one datagram.

        A datagram may hold several MAVLink packets (the receivers parse them all);
        on loopback the syscall per datagram, not the bytes, is what costs.
        """
        key = (id(tr), addr)
        box = self._outbox.get(key)
        if box is None:
            self._outbox[key] = box = (tr, addr, [])
        box[2].append(raw)
        if not self._flush_scheduled:
            self._flush_scheduled = True
            asyncio.get_running_loop().call_soon(self._flush)

    def _flush(self) -> None:
        self._flush_scheduled = False
        boxes, self._outbox = self._outbox, {}
        for box in boxes.values():
            self._send_box(*box)

    @staticmethod
    def _send_box(tr: asyncio.DatagramTransport, addr: tuple[str, int],
                  packets: list[bytes]) -> None:
        chunk: list[bytes] = []
        size = 0
        for raw in packets:
            if size + len(raw) > DATAGRAM_BUDGET and chunk:
                tr.sendto(b"".join(chunk), addr)
                chunk, size = [], 0
            chunk.append(raw)
            size += len(raw)
        if chunk:
            tr.sendto(b"".join(chunk), addr)

    def _flush_one(self, tr: asyncio.DatagramTransport, addr: tuple[str, int]) -> None:
        """Send now what is queued for `addr` on `tr` (the rest leaves with the loop turn)."""
        box = self._outbox.pop((id(tr), addr), None)
        if box is not None:
            self._send_box(*box)

    def _record_only(self, msg: Any) -> None:
        self._send(self.ground, msg, None)

    async def _resolve(self) -> None:
        for i in self._uavs():
            host = self.cfg.uav_address(i)
            try:
                self._addr[i] = await resolve_udp(host, self.cfg.ports.companion(i), attempts=50)
            except OSError:
                raise OSError(f"cannot resolve companion host {host!r} for UAV {i}") from None

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        await self._resolve()
        self._gcs_addr: tuple[str, int] | None = None
        if self.cfg.gcs is not None:
            # resolved once: a hostname in sendto would be a blocking lookup per datagram
            try:
                self._gcs_addr = await resolve_udp(*self.cfg.gcs, attempts=1)
            except OSError as exc:
                log.warning("ground-station output %s:%d off: cannot resolve (%s)",
                            *self.cfg.gcs, exc)
        bind = self.cfg.bind
        self._hub, _ = await loop.create_datagram_endpoint(
            lambda: _Endpoint(self._on_hub), sock=udp_socket(bind, self.cfg.ports.hub))
        for i in self._uavs():
            tr, _ = await loop.create_datagram_endpoint(
                lambda i=i: _Endpoint(lambda d, a: self._on_autopilot(i, d, a)),
                sock=udp_socket(bind, self.cfg.ports.autopilot(i)))
            self._ap[i] = tr

    def close(self) -> None:
        for tr in [self._hub, *self._ap.values()]:
            if tr is not None:
                tr.close()

    # -- the run ----------------------------------------------------------------

    async def run(self) -> None:
        await self.open()
        tasks = {"clock": self._clock}
        if self.telemetry is not None:
            tasks["telemetry"] = self.telemetry.run
        try:
            self._write_header()
            await run_until_stopped(self.stop, tasks)
        finally:
            self._finish()
            self.close()

    def _write_header(self) -> None:
        info = {
            "fleettrack": 1,
            "scenario": self.sc.name,
            "scenario_toml": Path(self.cfg.scenario_path).read_text(encoding="utf-8"),
            "seed": self.cfg.seed if self.cfg.seed is not None else self.sc.seed,
            "run": self.cfg.run,
            "speed": self.cfg.speed,
            "duration_s": self.steps * self.dt,
            "target_from": self.cfg.target_from,
            "target_sysid": self.cfg.target_sysid,
        }
        text = json.dumps(info, separators=(",", ":"))
        chunks = [text[i:i + 50] for i in range(0, len(text), 50)]
        for seq, chunk in enumerate(chunks):
            msg = dialect.MAVLink_statustext_message(
                6, chunk.encode("utf-8"), ids.RUN_INFO_STATUSTEXT_ID, seq)
            self._record_only(msg)
        end = dialect.MAVLink_statustext_message(6, b"", ids.RUN_INFO_STATUSTEXT_ID, len(chunks))
        self._record_only(end)

    async def _wait_followers(self) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.cfg.wait_followers_s
        while len(self.joined) < self.n and loop.time() < deadline and not self.stop.is_set():
            await asyncio.sleep(0.05)
        missing = [i for i in self._uavs() if i not in self.joined]
        if missing:
            log.warning("starting without UAV %s (no heartbeat yet)", missing)
        else:
            log.info("all %d followers joined", self.n)

    def _barrier_members(self) -> set[int]:
        """Followers the clock waits for: joined, and not silent for several steps running."""
        return {i for i in self.joined if self._missed[i] < LOCKSTEP_MISSES_TO_DROP}

    async def _clock(self) -> None:
        await self._wait_followers()
        loop = asyncio.get_running_loop()
        start = loop.time()
        self.cpu_at_start_s = time.process_time()
        period = self.dt / self.cfg.speed
        # lockstep: a slow stretch is made up (the asked speed holds on average), a long
        # wait for a silent follower is not; free-running: the world keeps wall time
        self.pacer = Pacer(period, start, CATCH_UP_S if self.cfg.lockstep else None)
        for k in range(self.steps):
            wait = self.pacer.wait(loop.time())
            if wait > 0:
                await asyncio.sleep(wait)
            self._finals = set()
            self._stage_seen: dict[int, set[int]] = {}
            self._stage_synced: set[int] = set()
            self._stage_dropped: dict[int, set[int]] = {}
            self._barrier.clear()
            self._members = self._barrier_members()  # whom this step's stages wait for
            self._expected_inputs = {i: sum(j in self._members for j in self._ring[i])
                                     for i in self._uavs()}
            self._inputs = {}
            self._tick(k)
            if self.cfg.lockstep:
                await self._await_finals(k)
        self.wall_s = loop.time() - start
        self.finished = True
        # let the last estimates arrive before the recorder closes
        await asyncio.sleep(min(1.0, max(0.05, 3 * period)))
        self.stop.set()

    async def _await_finals(self, k: int) -> None:
        members = self._members  # as the step began: a follower joining now waits a step
        if not members or members <= self._finals:
            return
        try:
            async with asyncio.timeout(self.cfg.lockstep_timeout_s):
                while not members <= self._finals:
                    self._barrier.clear()
                    await self._barrier.wait()
        except TimeoutError:
            self.barrier_timeouts += 1
        for i in members:
            if i in self._finals:
                self._missed[i] = 0
            else:
                self._missed[i] += 1
                if self._missed[i] == LOCKSTEP_MISSES_TO_DROP:
                    log.warning("UAV %d silent for %d steps: the clock no longer waits for it",
                                i, LOCKSTEP_MISSES_TO_DROP)

    def _tick(self, k: int) -> None:
        t = float(self.world.t_s[k])
        dt = t - self.t_s
        self.t_s = t
        self.step = k
        self._labels(t)
        truth = self.world.truth[0, k]
        self._record_only(mc.truth_msg(t, self._truth4(truth), self.home))
        for i in self._uavs():
            ap = self.autopilots[i]
            for _ in range(2):
                ap.step(dt / 2.0, t)
            for raw in self._held.pop(i, ()):  # last step's finals, ahead of the tick
                self._queue(self._ap[i], self._addr[i], raw)
            z = decide_observation(bool(self.world.delivered[0, k, i - 1]),
                                   tuple(self.world.z[0, k, i - 1]), i, self.live)
            if z is not None:
                lat, lon, alt = self.home.from_enu(z[0], z[1], 0.0)
                var = tuple(float(v) for v in self.world.var_m2[i - 1])
                msg = mc.follow_target_msg(t, lat, lon, alt, var)
                # leaves with the autopilot's telemetry, in one datagram, ahead of the tick
                self._send(self.sensors[i], msg, self._addr[i], self._ap[i])
            self._autopilot_telemetry(i, t, k)
            # off at once: follower i starts its step on the other core while the
            # simulator builds the next follower's
            self._flush_one(self._ap[i], self._addr[i])
        rate_steps = max(1, round(1.0 / (self.cfg.gcs_rate_hz * self.dt)))
        if self.cfg.gcs is not None and k % rate_steps == 0:
            self._gcs(t, k, truth)
        if self.telemetry is not None:
            self.telemetry.truth(t, self._truth4(truth), self.live)

    @staticmethod
    def _truth4(x: Any) -> list[float]:
        return [float(x[0]), float(x[1]), float(x[2]) if len(x) > 2 else 0.0,
                float(x[3]) if len(x) > 3 else 0.0]

    def _autopilot_telemetry(self, i: int, t: float, k: int) -> None:
        ap = self.autopilots[i]
        c = self.autopilot_codecs[i]
        addr = self._addr[i]
        tr = self._ap[i]
        ms = int(round(t * 1000))
        if k % 10 == 0:
            self._send(c, self._heartbeat(ap), addr, tr)
        (e, n), (ve, vn) = ap.position_m, ap.velocity_mps
        alt = ap.limits.altitude_m
        if k % GLOBAL_POSITION_EVERY == 0:
            lat, lon, a = self.home.from_enu(e, n, alt)
            self._send(c, mc.global_position_int_msg(t, lat, lon, a, relative_alt_m=alt,
                                                     vel_ned_mps=(vn, ve, 0.0)), addr, tr)
        self._send(c, dialect.MAVLink_local_position_ned_message(ms, n, e, -alt, vn, ve, 0.0),
                   addr, tr)

    @staticmethod
    def _heartbeat(ap: SimulatedAutopilot) -> Any:
        base = 1 | (128 if ap.armed else 0) | (8 if ap.guided else 0)  # custom, armed, guided
        return dialect.MAVLink_heartbeat_message(
            dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
            COPTER_GUIDED if ap.guided else 0, dialect.MAV_STATE_ACTIVE, 3)

    def _gcs(self, t: float, k: int, truth: Any) -> None:
        gcs = self._gcs_addr
        if gcs is None:
            return
        for i in self._uavs():
            ap = self.autopilots[i]
            c = self.autopilot_codecs[i]
            if k % 10 == 0:
                self._send(c, self._heartbeat(ap), gcs, record=False)
            (e, n), (ve, vn) = ap.position_m, ap.velocity_mps
            lat, lon, a = self.home.from_enu(e, n, ap.limits.altitude_m)
            self._send(c, mc.global_position_int_msg(
                t, lat, lon, a, relative_alt_m=ap.limits.altitude_m, vel_ned_mps=(vn, ve, 0.0)),
                gcs, record=False)
        if k % 10 == 0:
            hb = dialect.MAVLink_heartbeat_message(dialect.MAV_TYPE_GROUND_ROVER,
                                                   dialect.MAV_AUTOPILOT_INVALID, 0, 0,
                                                   dialect.MAV_STATE_ACTIVE, 3)
            self._send(self.target, hb, gcs, record=False)
        lat, lon, a = self.home.from_enu(float(truth[0]), float(truth[1]), 0.0)
        vel = (float(truth[3]), float(truth[2]), 0.0) if len(truth) > 2 else (0.0, 0.0, 0.0)
        self._send(self.target, mc.global_position_int_msg(t, lat, lon, a, vel_ned_mps=vel),
                   gcs)

    def _labels(self, t: float) -> None:
        for idx, f in enumerate(self.sc.faults):
            if not self._fault_on[idx] and t >= f.start_s - 1e-9:
                self._fault_on[idx] = True
                self._label(t, idx, f.kind, mc.FaultLabelState.START, f, mc.FaultSource.SCHEDULED)
            if self._fault_on[idx] and not self._fault_off[idx] and t >= f.end_s - 1e-9:
                self._fault_off[idx] = True
                self._label(t, idx, f.kind, mc.FaultLabelState.END, f, mc.FaultSource.SCHEDULED)

    def _label(self, t: float, idx: int, kind: FaultKind, state: Any, f: Any, source: Any) -> None:
        peer = f.uavs[1] if f.type == "cn" else 0
        detail = f.type if f.type != "cn" else f"cn:{f.direction}"
        if len(f.uavs) > 2 or (f.type != "cn" and len(f.uavs) > 1):
            detail = f"{f.type}:" + ",".join(str(u) for u in f.uavs)
        self._record_only(mc.fault_label_msg(t, idx, kind, state, f.uavs[0], peer=peer,
                                             source=source, magnitude=float(f.x_m or f.p),
                                             detail=detail[:24]))

    # -- live fault commands ----------------------------------------------------

    def apply_fault_command(self, cmd: FaultCommand) -> tuple[bool, str]:
        """Apply a live fault command (inject or clear) to `self.live` at once.

        Only what `LiveFaults` can express is applied: loc (observations stop),
        cn (both directions cut, or peer->uav only with `oneway`) and bias; other
        kinds are refused with the reason. An applied command is recorded as
        FLEET_FAULT_COMMAND (at the current step's time) and the fault as
        FLEET_FAULT_LABEL START/END with source LIVE at the time of the next step,
        the first one it changes, as a scheduled fault is labelled at the first
        step it affects. Live fault indexes follow the scheduled ones, so every
        label of a run has its own index. Returns (ok, reason).
        """
        if cmd.kind == "all":  # clear all
            keys = list(self.live_faults)
            for key in keys:
                self._end_live_fault(key)
            return True, f"cleared {len(keys)} live fault(s)"
        if cmd.kind not in LIVE_FAULT_KINDS:
            return False, (f"kind: a {cmd.kind} fault cannot be applied live (only "
                           f"{', '.join(LIVE_FAULT_KINDS)}); schedule it in the scenario")
        a = int(cmd.uav or 0)
        if not 1 <= a <= self.n:
            return False, f"uav: UAV {a} is not in this fleet of {self.n}"
        edges: frozenset[tuple[int, int]] = frozenset()
        if cmd.kind == "cn":
            b = int(cmd.peer or 0)
            if not 1 <= b <= self.n:
                return False, f"peer: UAV {b} is not in this fleet of {self.n}"
            if b not in ring_neighbours(a, self.n):
                return False, f"peer: UAV {a} and UAV {b} are not ring neighbours: no link to cut"
            edges = frozenset({(b, a)}) if cmd.oneway else frozenset({(a, b), (b, a)})
        if cmd.action == "clear":
            if cmd.kind == "cn":
                pair = {(a, int(cmd.peer or 0)), (int(cmd.peer or 0), a)}
                keys = [k for k in self.live_faults if k[0] == "cn"
                        and (k[1] == edges if cmd.oneway else k[1] <= pair)]
            else:
                keys = [k for k in self.live_faults if k == (cmd.kind, a)]
            if not keys:
                return False, (f"no live {cmd.kind} fault on UAV {a} to clear "
                               f"(scheduled faults cannot be cleared live)")
            for key in keys:
                self._end_live_fault(key)
            return True, ""
        key: tuple[Any, ...] = ("cn", edges) if cmd.kind == "cn" else (cmd.kind, a)
        if any(k == key or (k[0] == "cn" == key[0] and k[1] & edges) for k in self.live_faults):
            return False, f"a live {cmd.kind} fault on UAV {a} is already active; clear it first"
        if cmd.kind == "loc":
            self.live.loc.add(a)
        elif cmd.kind == "cn":
            self.live.cut |= edges
        else:
            self.live.bias_m[a] = (float(cmd.x), float(cmd.y))
        index = len(self.sc.faults) + self._live_count
        self._live_count += 1
        onset = self._next_step_s()
        self.live_faults[key] = (index, cmd, onset)
        self._record_live(cmd, mc.FaultAction.INJECT)
        self._live_label(onset, index, cmd, mc.FaultLabelState.START)
        log.info("live fault %d: inject %s", index, cmd.params())
        return True, ""

    def _end_live_fault(self, key: tuple[Any, ...]) -> None:
        index, cmd, _ = self.live_faults.pop(key)
        if cmd.kind == "loc":
            self.live.loc.discard(int(cmd.uav or 0))
        elif cmd.kind == "cn":
            self.live.cut -= key[1]
        else:
            self.live.bias_m.pop(int(cmd.uav or 0), None)
        self._record_live(cmd, mc.FaultAction.CLEAR)
        self._live_label(self._next_step_s(), index, cmd, mc.FaultLabelState.END)
        log.info("live fault %d: clear %s", index, cmd.params())

    def _next_step_s(self) -> float:
        k = self.step + 1
        return float(self.world.t_s[k]) if k < self.steps else self.t_s + self.dt

    def _record_live(self, cmd: FaultCommand, action: Any) -> None:
        self._record_only(mc.fault_command_msg(
            self.t_s, action, LIVE_FAULT_KINDS[cmd.kind], int(cmd.uav or 0),
            peer=int(cmd.peer or 0), value_x=float(cmd.x), value_y=float(cmd.y)))

    def _live_label(self, t: float, index: int, cmd: FaultCommand, state: Any) -> None:
        uav, peer, detail = int(cmd.uav or 0), int(cmd.peer or 0), cmd.kind
        if cmd.kind == "cn":
            # "cn:forward" cuts uav -> peer (the scenario's direction), "cn:both" both ways
            detail = "cn:forward" if cmd.oneway else "cn:both"
            if cmd.oneway:  # the command's oneway cuts peer -> uav
                uav, peer = peer, uav
        magnitude = math.hypot(cmd.x, cmd.y) if cmd.kind == "bias" else 0.0
        self._record_only(mc.fault_label_msg(t, index, LIVE_FAULT_KINDS[cmd.kind], state, uav,
                                             peer=peer, source=mc.FaultSource.LIVE,
                                             magnitude=magnitude, detail=detail))

    # -- receiving --------------------------------------------------------------

    def _on_hub(self, data: bytes, addr: Any) -> None:
        now_us = self._now_us()  # one arrival time for the datagram's messages
        for msg in self.ground.decode(data, now_s=now_us / 1e6 if self.key else None):
            name = msg.get_type()
            self.received[name] += 1
            raw = bytes(msg.get_msgbuf())
            self._record(raw, now_us)
            src = msg.get_srcSystem()
            if name == "FLEET_ESTIMATE":
                self._route(msg, raw, src)
            elif name == "HEARTBEAT" and src in self.autopilots and src not in self.joined:
                self.joined[src] = self.t_s
                log.info("UAV %d joined at t=%.1f s", src, self.t_s)
            elif self.telemetry is not None and name == "FLEET_VERDICT":
                self.telemetry.verdict(msg)

    def _route(self, msg: Any, raw: bytes, src: int) -> None:
        if msg.uav_id != src or src not in self.autopilots:
            self.drops["foreign"] += 1
            return
        step = step_index(msg.time_usec / 1e6, self.dt)
        if msg.stage == FINAL_STAGE and step == self.step:
            self._finals.add(src)
            self._missed[src] = 0
            if self._members <= self._finals:
                self._barrier.set()  # the clock wakes once, when the step is complete
        this_step = self.cfg.lockstep and step == self.step
        this_round = this_step and msg.stage != FINAL_STAGE
        for dst in self._ring[src]:
            decision = self.link.decide(src, dst, msg.stage, step)
            if hasattr(decision, "delay_s"):
                self.forwarded += 1
                addr = self._addr[dst]
                if decision.delay_s > 0:
                    asyncio.get_running_loop().call_later(decision.delay_s, self._forward, raw,
                                                          addr)
                elif this_step and msg.stage == FINAL_STAGE:
                    # needed only when the next step begins: it rides with the next tick
                    self._held.setdefault(dst, []).append(raw)
                elif this_round:
                    self._input(msg.stage, dst, raw)
                else:
                    self._forward(raw, addr)
            else:
                if this_round:
                    self._stage_dropped.setdefault(msg.stage, set()).add(dst)
                    self._input(msg.stage, dst, None)
                self.drops[decision.reason] += 1
                reason = mc.DropReason.CN if decision.reason == "cn" else mc.DropReason.LOSS
                self._record_only(mc.drop_msg(msg.time_usec / 1e6, src, dst,
                                              dialect.MAVLINK_MSG_ID_FLEET_ESTIMATE, reason,
                                              stage=msg.stage))
        if this_round:
            # after this message's forwards: tell everyone once the whole stage is routed
            self._stage_routed(step, msg.stage, src)

    def _input(self, stage: int, dst: int, raw: bytes | None) -> None:
        """One of `dst`'s inputs of this round is decided (`raw` None: dropped).

        Lockstep: a follower fuses a round once it has all its neighbours' messages,
        so they wait here and leave together, one datagram and one wake-up instead of
        one per neighbour, as soon as the last one is decided.
        """
        key = (stage, dst)
        held = self._inputs.get(key)
        if held is None:
            held = self._inputs[key] = []
        elif held is _RELEASED:
            if raw is not None:
                self._forward(raw, self._addr[dst])
            return
        held.append(raw)
        if len(held) >= self._expected_inputs[dst]:
            self._release(key)

    def _release(self, key: tuple[int, int]) -> None:
        held = self._inputs.get(key)
        if held is None or held is _RELEASED:
            return
        self._inputs[key] = _RELEASED
        addr = self._addr[key[1]]
        for raw in held:
            if raw is not None:
                self._forward(raw, addr)

    def _stage_routed(self, step: int, stage: int, src: int) -> None:
        if step != self.step:
            return
        seen = self._stage_seen.setdefault(stage, set())
        seen.add(src)
        members = self._members
        if stage in self._stage_synced or not members <= seen:
            return
        self._stage_synced.add(stage)
        for key in [k for k in self._inputs if k[0] == stage]:
            self._release(key)
        # only followers that may be waiting: one of their messages was dropped, or a
        # neighbour is not (or no longer) among the followers the clock waits for
        waiting = set(self._stage_dropped.get(stage, ()))
        waiting |= {i for i in self.joined
                    if any(j not in members for j in self._ring[i])}
        waiting &= set(self.joined)
        if not waiting:
            return
        sync = mc.sync_msg(self.t_s, stage)
        delay = self.link.latency_s + self.link.jitter_s
        for i in waiting:
            raw = self.ground.encode(sync, now_s=time.time() if self.key else None)
            if delay > 0:
                asyncio.get_running_loop().call_later(delay, self._forward, raw, self._addr[i])
            else:
                self._forward(raw, self._addr[i])
        self.sent["FLEET_SYNC"] += len(waiting)
        self.sent_unrecorded["FLEET_SYNC"] += len(waiting)  # derivable: not recorded

    def _forward(self, raw: bytes, addr: tuple[str, int]) -> None:
        if self._hub is not None:
            self._queue(self._hub, addr, raw)

    def _on_autopilot(self, i: int, data: bytes, addr: Any) -> None:
        c = self.autopilot_codecs[i]
        now_us = self._now_us()
        for msg in c.decode(data, now_s=now_us / 1e6 if self.key else None):
            name = msg.get_type()
            self.received[name] += 1
            self._record(bytes(msg.get_msgbuf()), now_us)
            if msg.get_srcSystem() != i:
                self.drops["foreign"] += 1
                continue
            ap = self.autopilots[i]
            if name == "SET_POSITION_TARGET_LOCAL_NED":
                if msg.target_system not in (0, i):
                    continue
                sp = Setpoint(msg.time_boot_ms / 1000.0, (msg.y, msg.x), (msg.vy, msg.vx))
                ap.command_setpoint(sp, self.t_s)
            elif name == "SET_POSITION_TARGET_GLOBAL_INT":
                e, n, _ = self.home.to_enu(msg.lat_int / 1e7, msg.lon_int / 1e7, msg.alt)
                sp = Setpoint(msg.time_boot_ms / 1000.0, (e, n), (msg.vy, msg.vx))
                ap.command_setpoint(sp, self.t_s)
            elif name == "COMMAND_LONG":
                result = dialect.MAV_RESULT_ACCEPTED
                if msg.command == MAV_CMD_COMPONENT_ARM_DISARM:
                    ap.armed = msg.param1 >= 0.5
                elif msg.command == MAV_CMD_DO_SET_MODE:
                    ap.guided = int(msg.param2) == COPTER_GUIDED
                elif msg.command != MAV_CMD_NAV_TAKEOFF:
                    result = dialect.MAV_RESULT_UNSUPPORTED
                ack = dialect.MAVLink_command_ack_message(msg.command, result, 0, 0,
                                                          msg.get_srcSystem(),
                                                          msg.get_srcComponent())
                self._send(c, ack, addr, self._ap[i])

    # -- the end ----------------------------------------------------------------

    def stats(self) -> dict:
        return {
            "scenario": self.sc.name,
            "cpu_s": time.process_time(),
            "cpu_flying_s": time.process_time() - self.cpu_at_start_s,
            "steps_run": self.step + 1,
            "lockstep": self.cfg.lockstep,
            "speed_requested": self.cfg.speed,
            "wall_s": self.wall_s,
            "speed_achieved": (self.step + 1) * self.dt / self.wall_s if self.wall_s else None,
            "barrier_timeouts": self.barrier_timeouts,
            "pace_resets": self.pacer.resets if self.pacer is not None else 0,
            "scheduling": scheduling(),
            "steps_planned": self.steps,
            "finished": self.finished,
            "joined_at_s": {str(k): v for k, v in sorted(self.joined.items())},
            "missing": [i for i in self._uavs() if i not in self.joined],
            "sent": dict(self.sent),
            "sent_unrecorded": dict(self.sent_unrecorded),
            "received": dict(self.received),
            "forwarded": self.forwarded,
            "drops": dict(self.drops),
            "records": self.records,
            "unrecordable": self.unrecordable,
            "codec": {
                "hub": self.ground.counters.as_dict(),
                "autopilots": {str(i): c.counters.as_dict()
                               for i, c in self.autopilot_codecs.items()},
            },
        }

    def _finish(self) -> None:
        end = json.dumps({"end": "finished" if self.finished else "stopped",
                          "steps": self.step + 1}, separators=(",", ":"))
        self._record_only(dialect.MAVLink_statustext_message(
            6, end.encode("ascii")[:50], ids.RUN_END_STATUSTEXT_ID, 0))
        self.writer.close()
        out = self.cfg.out_dir / "sim-stats.json"
        out.write_text(json.dumps(self.stats(), indent=2) + "\n")
