"""The glue between the fleet's processes and the telemetry bus: the only place they meet.

- `SimTelemetry` (in the simulator): target truth (at most ~10 Hz of simulation
  time), the faults active now (retained: scheduled and live), the simulator's
  retained status with its last will, and live fault commands from
  ``cmd/fault``: each is parsed, applied at once with `Ground.apply_fault_command`
  (which labels it in the tlog like a scheduled fault) and answered on ``sim/ack``.
- `CompanionTelemetry` (in each companion): the follower's state at the
  configured rate of simulation time (estimate, covariance, active FDI verdicts,
  neighbours heard, link health, counters), FDI events (detected, isolated,
  cleared) at QoS 1, and a retained status whose last will says ``offline`` as
  soon as the broker notices the process is gone.

MQTT is the ground's view, never the flight path. The hooks the shells call on
their hot path (`SimTelemetry.truth`, `CompanionTelemetry.state`, `.event`) only
read a few values and queue a closure; building, validating and encoding the
payload runs in the client's sender task as the message goes out (`_Outbox`; a
message the full queue drops first is never built), and
`TelemetryClient.publish` itself never waits for the network. A broker that is
down, slow or restarting changes nothing the fleet computes.

Rates are in simulation time (the one clock of a run): at ``--speed 10`` a
10 Hz state stream is 100 messages per second of wall time per follower, and
the same run publishes the same sequence numbers at any speed.
"""

from __future__ import annotations

import collections
import functools
import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from fleettrack.core.types import FaultKind, Verdict, VerdictState
from fleettrack.ratelog import RateLimitedLog
from fleettrack.telemetry.mqtt import Received, TelemetryClient
from fleettrack.telemetry.topics import (
    FaultCommand,
    FaultCommandError,
    PayloadError,
    Topics,
    ack_payload,
    decode,
    event_payload,
    faults_payload,
    parse_fault_command,
    state_dict,
    truth_payload,
    verdict_entry,
)

if TYPE_CHECKING:
    from fleettrack.core.fdi import TimeoutDetector
    from fleettrack.core.follower import Follower
    from fleettrack.core.multitarget.types import Track
    from fleettrack.core.types import Estimate
    from fleettrack.mavlink.codec import CodecCounters
    from fleettrack.scenario import Scenario
    from fleettrack.scenario.spec import FaultSpec

log = logging.getLogger(__name__)

TRUTH_RATE_HZ = 10.0
"""Truth messages per second of simulation time (at most one per step)."""

STATE_QOS = 1
"""QoS of the per-follower state stream: confirmed, so a ground subscriber can count losses."""

EVENT_QOS = 1
LINK_LOSS_GAIN = 0.1
"""Weight of the newest step in a neighbour's link-loss average (about a 10-step memory)."""

_TIME_EPS_S = 1e-6


class FaultHost(Protocol):
    """What `SimTelemetry` needs of the simulator: apply a live fault command, and the
    live faults now in force as ``key -> (label index, command, onset s)``."""

    def apply_fault_command(self, cmd: FaultCommand) -> tuple[bool, str]: ...

    @property
    def live_faults(self) -> Mapping[Any, tuple[int, FaultCommand, float]]: ...


class CodecView(Protocol):
    @property
    def counters(self) -> CodecCounters: ...


class HealthView(Protocol):
    """A follower's LOC and CN detectors (`core.fdi.TimeoutDetector`s), as the state reads
    them: the single-target follower's, or a multi-target follower's FDI."""

    @property
    def loc(self) -> TimeoutDetector: ...

    @property
    def cn(self) -> Mapping[int, TimeoutDetector]: ...


class CompanionView(Protocol):
    """What `CompanionTelemetry` reads of a companion node: public, read-only state."""

    @property
    def follower(self) -> Follower: ...

    @property
    def counters(self) -> Mapping[str, int]: ...

    @property
    def codec(self) -> CodecView: ...

    @property
    def internal_errors(self) -> int: ...


def client_id(fleet: str, name: str) -> str:
    """MQTT client id of a process: ``uav-3`` in the default fleet, ``uav-3@alpha`` elsewhere
    (ids must be unique per broker, and fleets may share one)."""
    return name if fleet == "default" else f"{name}@{fleet}"


class _Outbox:
    """Payload closures handed to the client, to be built and encoded as they go out.

    `TelemetryClient.publish` takes the closure itself (a lazy payload): it is called
    by the client's sender task when the message is sent, off the caller's path, and
    never for a message the full queue drops first. A closure that fails
    (`PayloadError`, ValueError: our bug or a non-finite value) is counted in `bad`.
    """

    def __init__(self, client: TelemetryClient) -> None:
        self.client = client
        self.dropped = 0  # the client's queue bound is the only one: kept for the stats

    @property
    def bad(self) -> int:
        return self.client.stats.bad

    def put(self, topic: str, build: Callable[[], Mapping[str, Any]], qos: int = 0,
            retain: bool = False) -> None:
        self.client.publish(topic, build, qos=qos, retain=retain)


def _finite(value: float, bound: float = 1e300) -> float:
    return 0.0 if math.isnan(value) else max(-bound, min(bound, value))


# --------------------------------------------------------------------------- simulator


def scheduled_commands(spec: FaultSpec) -> list[FaultCommand]:
    """A scheduled fault as the fault commands that would describe it (for ``sim/faults``);
    empty for a fault no command kind expresses (e.g. link_loss)."""
    out: list[FaultCommand] = []
    try:
        if spec.type == "cn":
            a, b = spec.uavs[:2]
            if spec.direction == "forward":  # a -> b cut: the command's oneway cuts peer -> uav
                out.append(FaultCommand("inject", "cn", uav=b, peer=a, oneway=True))
            else:
                out.append(FaultCommand("inject", "cn", uav=a, peer=b))
            return out
        for u in spec.uavs:
            if spec.type == "loc":
                out.append(FaultCommand("inject", "loc", uav=u))
            elif spec.type in ("bias", "drift"):
                out.append(FaultCommand("inject", spec.type, uav=u, x=spec.x_m, y=spec.y_m))
            elif spec.type == "stuck":
                out.append(FaultCommand("inject", "stuck", uav=u))
            elif spec.type == "noise":
                out.append(FaultCommand("inject", "noise", uav=u, factor=spec.factor))
            elif spec.type == "intermittent" and spec.p > 0:
                out.append(FaultCommand("inject", "loss", uav=u, p=min(1.0, spec.p)))
    except FaultCommandError:
        return []
    return out


@dataclass(frozen=True, slots=True)
class SimTelemetryStats:
    truths: int
    commands_applied: int
    commands_rejected: int
    bad_commands: int  # malformed payloads (nacked)
    stale_commands: int  # retained commands ignored (they belong to an old session)
    verdicts_seen: int
    outbox_dropped: int
    outbox_bad: int


class SimTelemetry:
    """The simulator's side of the bus; `attach(ground)` before `Ground.run()`.

    The ground calls `truth()` every step and `verdict()` for every FLEET_VERDICT
    it records, and runs `run()` as a task of its TaskGroup.
    """

    def __init__(self, url: str, fleet: str, scenario: Scenario, *,
                 truth_rate_hz: float = TRUTH_RATE_HZ, **client_options: Any) -> None:
        self.topics = Topics(fleet)
        self.scenario = scenario
        self.client = TelemetryClient(url, client_id(fleet, "sim"),
                                      status_topic=self.topics.sim_status,
                                      on_message=self._on_message, **client_options)
        self.client.subscribe(self.topics.cmd_fault, qos=1)
        self.outbox = _Outbox(self.client)
        self.truth_period_s = 1.0 / truth_rate_hz if truth_rate_hz > 0 else math.inf
        self.ground: FaultHost | None = None
        self._last_truth_s = -math.inf
        self._scheduled_now: tuple[int, ...] = ()
        self._t_s = 0.0
        self._answers: collections.OrderedDict[str, tuple[bool, str | None]] = (
            collections.OrderedDict())
        self._truths = 0
        self._applied = 0
        self._rejected = 0
        self._bad = 0
        self._stale = 0
        self._verdicts = 0
        self._log = RateLimitedLog(log)

    def attach(self, ground: FaultHost) -> None:
        """The simulator (`sim.ground.Ground`) whose `apply_fault_command` takes the commands."""
        self.ground = ground

    async def run(self) -> None:
        """Keep the connection until cancelled (one task of the simulator's TaskGroup)."""
        self._publish_faults()  # replaces a previous run's retained list at once
        await self.client.run()

    @property
    def stats(self) -> SimTelemetryStats:
        return SimTelemetryStats(self._truths, self._applied, self._rejected, self._bad,
                                 self._stale, self._verdicts, self.outbox.dropped,
                                 self.outbox.bad)

    # -- hooks the ground calls (no I/O) ----------------------------------------------

    def truth(self, t_s: float, x4: list[float], live: Any = None) -> None:
        """Every step: truth (rate-limited), the end of timed live faults, fault list changes."""
        self._t_s = t_s
        self._expire(t_s)
        active = tuple(i for i, f in enumerate(self.scenario.faults) if f.active(t_s))
        if active != self._scheduled_now:
            self._scheduled_now = active
            self._publish_faults()
        if t_s - self._last_truth_s < self.truth_period_s - _TIME_EPS_S:
            return
        self._last_truth_s = t_s
        self._truths += 1
        sent = time.time()
        self.outbox.put(self.topics.sim_truth, lambda: truth_payload(
            t_s=t_s, x_m=x4[:2], v_mps=x4[2:4], sent_unix_s=sent))

    def verdict(self, msg: Any) -> None:
        """A FLEET_VERDICT the hub received: counted (the companions publish their own events)."""
        self._verdicts += 1

    # -- commands ---------------------------------------------------------------------

    def _on_message(self, message: Received) -> None:
        if message.retain:  # a retained command would replay at every start: refuse it
            self._stale += 1
            self._log.warning("ignoring a retained fault command on %s", message.topic)
            return
        try:
            cmd = parse_fault_command(message.payload)
        except PayloadError as exc:
            self._bad += 1
            self._log.warning("malformed fault command: %s", exc)
            try:
                cid = str(decode(message.payload).get("id", ""))[:64]
            except PayloadError:
                cid = ""
            self._ack(cid, False, str(exc))
            return
        if cmd.id and cmd.id in self._answers:  # a QoS 1 redelivery: answer, do not apply twice
            ok, error = self._answers[cmd.id]
            self._ack(cmd.id, ok, error)
            return
        ok, reason = self.apply(cmd)
        self._remember(cmd.id, ok, None if ok else reason)
        self._ack(cmd.id, ok, None if ok else reason)

    def apply(self, cmd: FaultCommand) -> tuple[bool, str]:
        """Apply one command through the ground; publish the new fault list if it changed."""
        if self.ground is None:
            ok, reason = False, "the simulator is not ready"
        else:
            ok, reason = self.ground.apply_fault_command(cmd)
        if ok:
            self._applied += 1
            self._publish_faults()
        else:
            self._rejected += 1
            log.warning("fault command %s rejected: %s", cmd.params(), reason)
        return ok, reason

    def _expire(self, t_s: float) -> None:
        ground = self.ground
        if ground is None or not ground.live_faults:
            return
        next_s = t_s + self.scenario.dt_s
        for _index, cmd, onset in list(ground.live_faults.values()):
            if cmd.duration_s is not None and next_s >= onset + cmd.duration_s - _TIME_EPS_S:
                self.apply(FaultCommand("clear", cmd.kind, uav=cmd.uav, peer=cmd.peer,
                                        oneway=cmd.oneway, id=cmd.id))

    def _active(self) -> list[FaultCommand]:
        out = [c for i in self._scheduled_now for c in scheduled_commands(self.scenario.faults[i])]
        if self.ground is not None:
            out += [cmd for _index, cmd, _onset in self.ground.live_faults.values()]
        return out

    def _publish_faults(self) -> None:
        active, t_s = self._active(), self._t_s
        self.outbox.put(self.topics.sim_faults,
                        lambda: faults_payload(t_s=t_s, active=active), qos=1, retain=True)

    def _ack(self, command_id: str, ok: bool, error: str | None) -> None:
        self.client.publish(self.topics.sim_ack, ack_payload(command_id, ok, error), qos=1)

    def _remember(self, command_id: str, ok: bool, error: str | None) -> None:
        if not command_id:
            return
        self._answers[command_id] = (ok, error)
        while len(self._answers) > 256:
            self._answers.popitem(last=False)


# --------------------------------------------------------------------------- companion


_KIND_NAMES = {k: k.name.lower() for k in FaultKind}


@dataclass(slots=True)
class _LinkHealth:
    loss: float = 0.0
    last_step_s: float = -math.inf


class CompanionTelemetry:
    """One follower's side of the bus. The node calls `state(node, est)` after every
    published final estimate and `event(node, verdict)` for every verdict, and runs
    `run()` as a task of its TaskGroup.

    Args:
        url, fleet, uav: the broker, the fleet name (topic level) and this follower's id.
        rate_hz: state messages per second of simulation time (0: events only).
        client_options: passed to `TelemetryClient` (queue size, timeouts, backoff).
    """

    def __init__(self, url: str, fleet: str, uav: int, rate_hz: float = 10.0,
                 **client_options: Any) -> None:
        if not rate_hz >= 0:
            raise ValueError(f"state rate must be >= 0 Hz, got {rate_hz!r}")
        self.topics = Topics(fleet)
        self.uav = uav
        self.state_topic = self.topics.uav_state(uav)
        self.event_topic = self.topics.uav_event(uav)
        self.client = TelemetryClient(url, client_id(fleet, f"uav-{uav}"),
                                      status_topic=self.topics.uav_status(uav), **client_options)
        self.outbox = _Outbox(self.client)
        self.period_s = 1.0 / rate_hz if rate_hz > 0 else math.inf
        self._last_state_s = -math.inf
        self._state_seq = 0
        self._event_seq = 0
        self._links: dict[int, _LinkHealth] = {}
        self._since: dict[tuple[str, int], float] = {}

    async def run(self) -> None:
        """Keep the connection until cancelled (one task of the companion's TaskGroup)."""
        await self.client.run()

    # -- hooks the node calls (no I/O: read a few values, queue a closure) ------------

    def state(self, node: CompanionView, est: Estimate, tracks: Sequence[Track] | None = None,
              health: HealthView | None = None) -> None:
        """`tracks`, `health`: a multi-target follower's fused tracks and its FDI (LOC and
        CN detectors); `est` is then its formation's centre."""
        f = node.follower
        h: HealthView = f if health is None else health
        t = est.t_s
        if t < self._last_state_s - _TIME_EPS_S:  # the simulator restarted its run
            self._last_state_s = -math.inf
            self._links.clear()
            self._since.clear()
        for j, det in h.cn.items():  # link health is updated every step, published at the rate
            link = self._links.get(j)
            if link is None:
                link = self._links[j] = _LinkHealth()
            if t > link.last_step_s + _TIME_EPS_S:
                link.last_step_s = t
                heard_now = det.last_heard_s >= t - 0.5 * f.config.dt_s
                link.loss += LINK_LOSS_GAIN * ((0.0 if heard_now else 1.0) - link.loss)
        if t - self._last_state_s < self.period_s - _TIME_EPS_S:
            return
        self._last_state_s = t
        uav = self.uav
        fdi: list[tuple[str, int, int]] = []
        if h.loc.active:
            fdi.append(("loc", uav, 0))
        fdi += [("cn", uav, j) for j, det in h.cn.items() if det.active]
        if health is None and f.isolated:
            fdi.append(("sensor", uav, 0))
        heard = sorted(j for j, det in h.cn.items() if not det.active)
        links = {j: (max(0.0, t - det.last_heard_s), self._links[j].loss)
                 for j, det in h.cn.items()}
        picture = None if tracks is None else [
            {"id": int(tr.track_id), "x": tr.x.tolist(), "P": tr.P.tolist()} for tr in tracks]
        c, cc = node.counters, node.codec.counters
        counters = {
            "obs_rx": c.get("observations", 0),
            "nbr_rx": c.get("neighbour_messages", 0),
            "published": c.get("published", 0),
            "late": c.get("late", 0),
            "rounds_timed_out": c.get("rounds_timed_out", 0),
            "bad_rx": cc.malformed + cc.rejected + c.get("rejected", 0) + c.get("foreign", 0),
            "internal_errors": node.internal_errors,
            "mqtt_dropped": self.client.dropped + self.outbox.dropped,
            # a pilot's mode changes away from guided while the slot was flown
            "pilot_overrides": c.get("pilot_overrides", 0),
        }
        seq = self._state_seq
        self._state_seq += 1
        since = dict(self._since)
        sent = time.time()
        x, P = est.x.tolist(), est.P.tolist()  # now: the payload is built when it goes out
        pos = getattr(node, "vehicle_m", None)
        try:
            slot: tuple[float, float] | None = f.setpoint().position_m
        except (RuntimeError, ValueError):
            slot = None

        def build() -> dict[str, Any]:
            # `topics.state_dict`, without `state_payload`'s conversions and schema check: this
            # runs for every step of every follower (the tests check it against the schema).
            return state_dict(
                uav=uav, seq=seq, t_s=t, x=x, P=P,
                fdi=[verdict_entry(k, s, p, since.get((k, p), t)) for k, s, p in fdi],
                heard=heard,
                link={str(j): {"age_s": age, "loss": min(1.0, max(0.0, loss))}
                      for j, (age, loss) in links.items()},
                counters=counters, sent_unix_s=sent,
                pos_m=None if pos is None else [float(pos[0]), float(pos[1])],
                slot_m=None if slot is None else [float(slot[0]), float(slot[1])],
                tracks=picture)

        self.outbox.put(self.state_topic, build, qos=STATE_QOS)

    def event(self, node: CompanionView, verdict: Verdict) -> None:
        kind = _KIND_NAMES[FaultKind(verdict.kind)]
        key = (kind, int(verdict.peer))
        if verdict.state is VerdictState.DETECTED:
            self._since[key] = verdict.t_s
            names: Iterable[str] = ("detected",)
            # what the follower stops using at once: its own observation, or the silent link
            if verdict.kind in (FaultKind.SENSOR, FaultKind.CN):
                names = ("detected", "isolated")
        else:
            self._since.pop(key, None)
            names = ("cleared",)
        sent = time.time()
        stat = _finite(float(verdict.statistic))
        for name in names:
            seq = self._event_seq
            self._event_seq += 1
            self.outbox.put(self.event_topic, functools.partial(
                event_payload, uav=self.uav, seq=seq, t_s=verdict.t_s, event=name, kind=kind,
                subject=int(verdict.subject), peer=int(verdict.peer), statistic=stat,
                sent_unix_s=sent), qos=EVENT_QOS)
