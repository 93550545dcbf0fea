"""The companion's tracking protocol: inputs and time in, what to send out. Sans-IO.

`Tracking` owns the core `Follower`, the step clock and the observations
waiting for their step. The shell feeds it decoded inputs with the wall time
they arrived (`now`, seconds of a monotonic clock) and sends what `drain()`
returns: `Emit` (a round message or the step's final estimate, `obs_wall` set
when it carries an observation that came in at that wall time), `Alarm` (a
verdict), `Timer` (arm the round's grace timer: call `grace(key)` after
`delay_s`), `Notice` (a STATUSTEXT) and `Restarted` (the run restarted: bring the
vehicle up again).

Lockstep (`TickClock`): the autopilot's ticks are the steps; a step takes the
observation of its own time. Free (`FreeClock`): the shell calls `step(t)` when
the clock says; every observation taken by t is carried to t along the
filter's prediction and combined (`fleettrack.core.timestamps`), so one that
came late is fused in the next step, not dropped.

A neighbour's round message is fused in the round of its own time or not at all:
one for a step this follower has not begun yet (its clock is behind the
neighbour's) is held until that step begins (`held_early`); one whose round
is over is counted `late_neighbour` and only heard (the communication-fault
detector), not fused. The core counts any message fused in a round of another
time (`messages_wrong_step`, which stays 0).
"""

from __future__ import annotations

import collections
import functools
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from companion import clock as clk
from fleettrack.core.admission import OneObservationPerInstant, innovation2
from fleettrack.core.follower import Follower
from fleettrack.core.kalman import predict_state
from fleettrack.core.limits import ahead_max_s
from fleettrack.core.timestamps import combine, observation_at
from fleettrack.core.types import (
    Contribution,
    Detection,
    Estimate,
    FaultKind,
    Observation,
    Verdict,
    VerdictState,
)
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import encoding as packed_estimate
from fleettrack.mavlink import ids, round_wire
from fleettrack.mavlink.codec import EstimateFlags, LinksFlags, links_from_msg
from fleettrack.rules.lagsum.core import LagSumMessage
from fleettrack.rules.relay.core import RelayMessage
from fleettrack.scenario import Scenario

log = logging.getLogger(__name__)

GRACE_FRACTION, GRACE_MIN_S = 0.3, 0.02
"""A round waits this fraction of a step for a missing neighbour, never less than the minimum."""
LOCKSTEP_GRACE_S = 0.6
"""Under a lockstep hub (FLEET_SYNC seen) the timer only guards against a dead hub. It is
longer than the simulator's barrier timeout (0.5 s by default, from before the step's tick
went out), so on a starved machine the simulator, which knows what was delivered, ends a
late step, never a companion's timer (which would fuse a delivered message a round late)."""
FREE_LAG_FRACTION = 0.3
"""The free clock runs a step this fraction of dt after its time: its observation is in."""
MAX_OBSERVATION_AGE_S = 1.0
"""An observation older than this at its step is no longer fused (counted `late`)."""
MAX_EARLY = 256
"""Round messages of a step not yet begun held at most (direct links: a neighbour's tick
can come first); more are passed on, and counted stale by the follower."""
TIME_EPS_S = 1e-6
"""Two step times closer than this are the same step."""


RoundMessage = Estimate | Contribution | RelayMessage | LagSumMessage
"""What a follower sends its neighbours (the codec has a wire form for each)."""

WHOLE: dict[str, tuple[str, Callable[[Any, int, float], Any]]] = {
    w.name: (w.rule, w.from_parts) for w in round_wire.forms()}
"""The messages that come in parts (`round_wire`: FLEET_RELAY, FLEET_LAGSUM): their
counters' prefix, and their whole message."""


@dataclass(frozen=True, slots=True)
class Emit:
    message: RoundMessage
    flags: int = 0
    obs_wall: float | None = None
    first: bool = False  # the step's first message (the local latency ends here)


@dataclass(frozen=True, slots=True)
class Alarm:
    verdict: Verdict


@dataclass(frozen=True, slots=True)
class Timer:
    key: tuple[float, int]
    delay_s: float


@dataclass(frozen=True, slots=True)
class Notice:
    text: str


@dataclass(frozen=True, slots=True)
class Restarted:
    t_s: float


Output = Emit | Alarm | Timer | Notice | Restarted


InForce = Callable[[float], Mapping[int, int] | None]
"""The step's neighbours in force and their degrees, told by the links (None: not by them)."""


class Tracking:
    def __init__(self, scenario: Scenario, uav: int, free: bool,
                 counters: collections.Counter[str] | None = None,
                 links_in_force: InForce | None = None,
                 timebase: clk.TimeBase | None = None):
        """`timebase`: what a free clock steps on (default: the data's timestamps)."""
        self.sc, self.uav, self.free = scenario, uav, free
        self.clock: clk.TickClock | clk.FreeClock = (
            clk.FreeClock(scenario.dt_s, FREE_LAG_FRACTION * scenario.dt_s, timebase) if free
            else clk.TickClock())
        self.follower = self._new_follower(0.0)
        # (observation, wall time in)
        self.pending: list[tuple[Observation | Detection, float]] = []
        self.instants = OneObservationPerInstant()  # one observation per instant
        self.counters: collections.Counter[str] = (
            collections.Counter() if counters is None else counters)
        self.links_in_force = links_in_force
        # round messages stamped after our step (a neighbour that began it first): its begin
        self._early: list[RoundMessage] = []
        self.lockstep = False  # a lockstep hub's FLEET_SYNC (or LOCKSTEP FLEET_LINKS) was seen
        self.parts = self._assemblers()  # FLEET_RELAY and FLEET_LAGSUM parts, until whole
        self._obs_wall: float | None = None
        self._timer_key: tuple[float, int] | None = None
        self._links: tuple[float, dict[int, int]] | None = None  # the hub's last FLEET_LINKS
        self._out: list[Output] = []

    def drain(self) -> list[Output]:
        out, self._out = self._out, []
        return out

    def _new_follower(self, t_first_s: float) -> Follower:
        """A follower whose first step is `t_first_s`: the prior predicted, in steps of the
        scenario's dt (one long step differs for the paper's model), to one dt before it."""
        sc = self.sc
        cfg = sc.follower_config(self.uav)
        x, P = sc.prior()
        steps = max(0, int((t_first_s + 1e-9) // sc.dt_s) - 1)
        for _ in range(steps):
            x, P = predict_state(cfg.model, x, P, sc.dt_s)
        if steps:
            log.info("first clock tick at t=%.2f s: filter starts from the prior at %.2f s",
                     t_first_s, steps * sc.dt_s)
        return Follower(cfg, x, P, steps * sc.dt_s)

    # -- inputs -----------------------------------------------------------------

    def observation(self, obs: Observation | Detection, now: float,
                    source: str = "sensor") -> None:
        """An observation from `source` (the sensor, or a target's own position stream);
        two different ones of one instant contest it (`observations_conflicting`): it is
        settled at its step (`_settle`)."""
        c = self.clock
        if isinstance(c, clk.FreeClock):
            if c.saw(obs.t_s, now):
                self.restart(obs.t_s)
        elif obs.t_s <= c.last_s + 1e-9:
            self.counters["late"] += 1  # its step is already under way: not fused as new
            return
        self.counters["observations"] += 1
        if isinstance(obs, Observation) and not self.instants.take(obs.t_s, obs.z_m,
                                                                   obs.var_m2, source):
            kept = [(o, w) for o, w in self.pending if not (
                isinstance(o, Observation) and self.instants.contested(o.t_s, source))]
            self.counters["observations_conflicting"] += 1 + len(self.pending) - len(kept)
            self.pending = kept
            return
        if not self.free:
            self.pending.clear()  # lockstep: the step takes the latest, at its own time
        self.pending.append((obs, now))

    def _assemblers(self) -> dict[str, mc.RelayAssembler]:
        return {name: mc.RelayAssembler(self.counters, prefix)
                for name, (prefix, _) in WHOLE.items()}

    def neighbour(self, msg: Any, now: float) -> bool:
        """A neighbour's decoded FLEET_ESTIMATE, or FLEET_RELAY or FLEET_LAGSUM part; True
        when it completed a message the follower took (bad values are counted `rejected`,
        bad parts `relay_malformed` or `lagsum_malformed`, and dropped)."""
        name = msg.get_type()
        if name in ("FLEET_ESTIMATE", "FLEET_ESTIMATE_PACKED"):
            try:  # a packed one: rounded, its covariance inflated (`mavlink.encoding`)
                self.estimate(mc.message_from_msg(msg, decoded=True) if name == "FLEET_ESTIMATE"
                              else packed_estimate.unpack(msg), now)
            except ValueError:
                self.counters["rejected"] += 1
                return False
            return True
        if name not in WHOLE:  # another kind of fleet's message (a track set)
            self.counters["foreign"] += 1
            return False
        prefix, of_parts = WHOLE[name]
        whole = self.parts[name].add(msg.uav_id, msg.time_usec, msg.stage, msg.part,
                                     msg.parts, msg)
        if whole is None:
            return False
        try:
            message = of_parts(whole, self.sc.n_uavs, self.sc.dt_s)
        except ValueError:
            self.counters[f"{prefix}_malformed"] += 1
            return False
        self.estimate(message, now)
        return True

    def detections(self, msg: Any) -> None:
        """A scan of many targets (FLEET_DETECTIONS): not this one-target follower's."""
        self.counters["foreign"] += 1

    def estimate(self, est: RoundMessage, now: float) -> None:
        c = self.clock
        if isinstance(c, clk.FreeClock) and est.is_final and not c.synced:
            c.saw(est.t_s, now)  # no observation yet (LOC from the start): the neighbours' time
        self.counters["neighbour_messages"] += 1
        f = self.follower
        if (not est.is_final and f.t_s + TIME_EPS_S < est.t_s <= f.t_s + ahead_max_s(self.sc.dt_s)
                and len(self._early) < MAX_EARLY):
            self.counters["held_early"] += 1  # its round is not ours yet: at our step's begin
            self._early.append(est)
            return
        if not est.is_final:
            self._count_late(est, f)
        f.receive(est)

    def _count_late(self, est: RoundMessage, f: Follower) -> None:
        """A round message whose round here is over: too late, heard but not fused."""
        if not f.in_step or abs(est.t_s - f.t_s) > TIME_EPS_S or est.stage < f.stage:
            self.counters["late_neighbour"] += 1

    def links(self, msg: Any) -> None:
        """A range topology: the hub's FLEET_LINKS, this follower's links in force at the
        step about to tick (sent just before it); the step runs on them (`_take_links`)."""
        try:
            t_s, uav, degrees = links_from_msg(msg)
        except ValueError:
            self.counters["rejected"] += 1
            return
        if uav != self.uav:
            self.counters["foreign"] += 1
            return
        if msg.flags & LinksFlags.LOCKSTEP:
            self.lockstep = True  # a lockstep hub: the round timer only guards against its death
        self._links = (t_s, degrees)

    def tick(self, t_s: float, now: float) -> None:
        """Lockstep: the autopilot's LOCAL_POSITION_NED at run time t_s."""
        c = self.clock
        assert isinstance(c, clk.TickClock)
        if c.live.heard(now):
            self.counters["sim_resumed"] += 1
            log.warning("simulator back: clock tick t=%.2f s", t_s)
            self._process_verdict(VerdictState.CLEARED, t_s)
        last = c.last_s
        verdict = c.tick(t_s, now)
        if verdict is clk.Tick.STALE:
            self.counters["stale_ticks"] += 1
            return
        if verdict is clk.Tick.RESET:
            log.warning("clock went back from t=%.2f s to t=%.2f s: simulator restarted",
                        last, t_s)
            self.restart(t_s)
        self.step(t_s, now)

    def check_clock(self, now: float) -> None:
        """Lockstep: the simulator is lost when its ticks stopped `clock.LOST_S` ago."""
        if self.clock.live.check(now):
            self.counters["sim_lost"] += 1
            log.warning("simulator lost: no clock tick for %.1f s; holding the last setpoint",
                        clk.LOST_S)
            self._process_verdict(VerdictState.DETECTED, self.follower.t_s)
            self._out.append(Notice(f"uav{self.uav}: simulator lost, holding setpoint"))

    def restart(self, t_s: float) -> None:
        """The run restarted: the follower starts over from the prior."""
        self.counters["clock_resets"] += 1
        self._timer_key = None
        self.follower = self._new_follower(t_s)
        self.pending.clear()
        self.instants = OneObservationPerInstant()
        self._early.clear()
        self.parts = self._assemblers()  # the old run's newest steps are gone
        self._out.append(Restarted(t_s))
        self._out.append(Notice(f"uav{self.uav}: clock reset to {t_s:.1f} s, filter restarted"))

    def sync(self, t_s: float, stage: int) -> None:
        """Lockstep hub: every message of this stage has been routed; stop waiting."""
        self.lockstep = True
        f = self.follower
        if f.in_step and abs(f.t_s - t_s) < 1e-6 and f.stage == stage:
            self.counters["rounds_synced"] += 1
            self._emit(f.advance())
            self.pump()

    def grace(self, key: tuple[float, int]) -> None:
        """The round's timer ran out: fuse what has arrived."""
        if self._timer_key == key:
            self._timer_key = None
        f = self.follower
        if f.in_step and f.t_s == key[0] and key[1] in (-1, f.stage):
            self.counters["rounds_timed_out"] += 1
            self._emit(f.advance())
            self.pump()

    # -- the step ---------------------------------------------------------------

    def step(self, t_s: float, now: float) -> None:
        f = self.follower
        if f.counters.steps == 0 and t_s > 1.5 * self.sc.dt_s and f.t_s == 0.0:
            self.follower = f = self._new_follower(t_s)  # started late: join the run here
        if f.in_step:  # the last step's rounds did not complete before this one
            self.counters["rounds_cut"] += 1
            self._emit(f.finish_step())
        if t_s <= f.t_s and f.counters.steps > 0:
            return
        obs = self._take_observation(t_s, f)
        self._take_links(t_s, f)
        start = f.begin_step(t_s, obs)
        msg = start.message  # the neighbours wait for this one: it goes first
        if msg.is_final:  # no rounds (local fusion): the step is done
            self._out.append(Emit(msg, self.flags(), self._obs_wall, first=True))
            self._obs_wall = None
        else:
            self._out.append(Emit(msg, obs_wall=self._obs_wall, first=True))
        for v in start.verdicts:
            self._out.append(Alarm(v))
        if self._early:
            early, self._early = self._early, []
            for est in early:  # this step's now; a later step's still held; older: late
                if est.t_s > t_s + TIME_EPS_S:
                    self._early.append(est)
                else:
                    self._count_late(est, f)
                    f.receive(est)
        self.pump()

    def _take_observation(self, t_s: float, f: Follower) -> Observation | Detection | None:
        """Lockstep: the observation of this tick. Free: every one taken by t_s, carried
        to t_s along the filter's prediction and combined."""
        self._obs_wall = None
        self.instants.forget(t_s - MAX_OBSERVATION_AGE_S - 1.0)
        settled = self._settle(t_s, f)
        if not self.free:
            pending: tuple[Observation | Detection, float | None] | None = (
                self.pending[0] if self.pending else None)
            self.pending.clear()
            if pending is None:
                pending = next(((o, w) for o, w in settled if abs(o.t_s - t_s) <= 1e-6), None)
            if pending is not None and abs(pending[0].t_s - t_s) > 1e-6:
                self.counters["late"] += 1
                return None
            if pending is None:
                return None
            self._obs_wall = pending[1]
            return pending[0]
        due = [(o, w) for o, w in self.pending if o.t_s <= t_s + 1e-6] + settled
        if not due:
            return None
        self.pending = [(o, w) for o, w in self.pending if o.t_s > t_s + 1e-6]
        fresh = [(o, w) for o, w in due if t_s - o.t_s <= MAX_OBSERVATION_AGE_S]
        self.counters["late"] += len(due) - len(fresh)
        self.counters["carried_late"] += sum(o.t_s < f.t_s for o, _ in fresh)
        if not fresh:
            return None
        walls = [w for _, w in fresh if w is not None]
        self._obs_wall = min(walls) if walls else None
        x, t_x, model = f.filter.x, f.filter.t_s, f.config.model
        # positions only: the node refuses a free-running bearing sensor
        return combine([observation_at(model, x, t_x, o, t_s) for o, _ in fresh
                        if isinstance(o, Observation)])

    def _settle(self, t_s: float, f: Follower) -> list[tuple[Observation, float | None]]:
        """The contested instants due by `t_s`, settled against the follower's prediction
        (`OneObservationPerInstant.settle`): the one copy it explains, when it rules out the
        others (`observation_contests_kept`), else none (`observation_contests_none`, no
        copy fits; `observation_contests_several`, it cannot tell them apart)."""
        out: list[tuple[Observation, float | None]] = []
        x, P, t_x, model = f.filter.x, f.filter.P, f.filter.t_s, f.config.model
        for source, t in self.instants.unsettled(t_s):
            copy, case = self.instants.settle(
                t, functools.partial(innovation2, model, x, P, t_x, t), source)
            self.counters[f"observation_contests_{case}"] += 1
            if copy is not None:
                out.append((Observation(t, copy[0], copy[1]), None))
        return out

    def _take_links(self, t_s: float, f: Follower) -> None:
        """The step's graph in force, from the hub's last FLEET_LINKS (one of an earlier
        step, if this step's did not come, counted `links_stale`): the Metropolis-Hastings
        weights from the degrees, and the neighbours to wait for."""
        if self._links is None:
            told = None if self.links_in_force is None else self.links_in_force(t_s)
            if told is not None:  # direct links: the neighbours heard lately
                f.set_neighbours(t_s, told)
            return
        t_links, degrees = self._links
        if abs(t_links - t_s) > 1e-6:
            self.counters["links_stale"] += 1
        try:
            f.set_neighbours(t_s, degrees)
        except ValueError:  # a neighbour the slot graph does not hold: not ours to trust
            self.counters["rejected"] += 1
            self._links = None

    def pump(self) -> None:
        """Run every round whose inputs are all in; else ask for the round's timer."""
        f = self.follower
        while f.in_step and f.round_complete():
            self._emit(f.advance())
        if f.in_step:
            # lockstep: one timer a step (it only guards against a dead hub); else one a round
            key = (f.t_s, -1 if self.lockstep else f.stage)
            if key != self._timer_key:
                self._timer_key = key
                delay = (LOCKSTEP_GRACE_S if self.lockstep
                         else max(GRACE_FRACTION * self.clock.period_wall_s, GRACE_MIN_S))
                self._out.append(Timer(key, delay))

    def _emit(self, est: RoundMessage) -> None:
        if est.is_final:
            self._out.append(Emit(est, self.flags(), self._obs_wall))
            self._obs_wall = None
        else:
            self._out.append(Emit(est))

    def flags(self) -> int:
        f = self.follower
        flags = EstimateFlags.NONE
        if f.isolated:
            flags |= EstimateFlags.OBSERVATION_ISOLATED
        if f.loc.active:
            flags |= EstimateFlags.LOC_ACTIVE
        if any(det.active for det in f.cn.values()):
            flags |= EstimateFlags.CN_ACTIVE
        return int(flags)

    def _process_verdict(self, state: VerdictState, t_s: float) -> None:
        self._out.append(Alarm(Verdict(t_s, self.uav, FaultKind.PROCESS, state, self.uav,
                                       peer=ids.GROUND_SYSTEM)))
