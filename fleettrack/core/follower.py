"""One follower's whole core: filter, fusion, FDI, formation. Sans-IO.

A step runs in stages. `begin_step(t, observation)` predicts, runs the FDI
checks and returns the first outgoing message. The follower then takes its
neighbours' messages with `receive()`, and each `advance()` runs one fusion
round over what has arrived and returns the next message; the last one is the
step's published estimate (stage FINAL_STAGE), which also goes to the
neighbours, whose sensor tests predict it forward. Under information-weighted
fusion the round messages are `Contribution`s, packed as the wire carries
them, and a round averages them entry by entry. Nothing here reads a clock
or touches a socket: the shell decides when a round is over (all expected
neighbours heard, or the next tick came).

The sensor test is a collaborator (`fdi.SENSOR_TESTS`, by `FdiConfig.sensor_test`).
The neighbour-observation test reads the neighbours' observations of this step
out of their first-round messages (`fusion.observation_of`: a message minus the
neighbour's prior, which is its last final predicted to now); its decision takes
effect from the next step. With it, a follower also watches for a lost track
(`_lost_track_test`) and re-initialises its final estimate from the step's
observations, so every follower's prior stays its last final, predicted.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fleettrack.core import fusion, models, rules
from fleettrack.core.admission import NeighbourAdmission, inconsistent
from fleettrack.core.fdi import (
    SENSOR_TESTS,
    TIME_EPS_S,
    FdiConfig,
    NeighbourObservation,
    TimeoutDetector,
    WindowedChiSquare,
    mahalanobis2,
)
from fleettrack.core.formation import Formation
from fleettrack.core.kalman import TrackFilter, predict_state, predicted_position
from fleettrack.core.rules import FUSION_RULES, RoundMessage
from fleettrack.core.topology import Graph, TopologySpec, mh_weight, topology_of
from fleettrack.core.types import (
    FINAL_STAGE,
    Detection,
    Estimate,
    FaultKind,
    FloatArray,
    Observation,
    Setpoint,
    Verdict,
    VerdictState,
)
from fleettrack.rules.lagsum.core import LagSumMessage
from fleettrack.rules.relay.core import RelayMessage

FusionRuleName = str
"""A key of `rules.FUSION_RULES` ("icf", "ci", "local", ...)."""


@dataclass(frozen=True, slots=True)
class FusionConfig:
    rule: FusionRuleName = "icf"
    iterations: int = 3
    lags: int = 0
    """lagsum only: the window's steps before the current one, at most (0: the graph's
    largest delay, the bound; fewer: a message of a size that does not grow with N)."""
    encoding: rules.Encoding = "float64"  # the estimates' numbers on the wire (core.encoding)

    def __post_init__(self) -> None:
        if self.rule not in FUSION_RULES:
            raise ValueError(f"fusion rule must be one of {', '.join(FUSION_RULES)}, "
                             f"got {self.rule!r}")
        rules.check_lags(FUSION_RULES[self.rule], self.lags)
        if not 0 <= self.lags <= 254:
            raise ValueError(f"fusion.lags must be 0..254 (0: the graph's largest delay), "
                             f"got {self.lags}")
        FUSION_RULES[self.rule].check(self.iterations, False)
        rules.check_encoding(FUSION_RULES[self.rule], self.encoding)

    @property
    def kind(self) -> rules.FusionRule:
        """The rule object (`rules.FUSION_RULES`)."""
        return FUSION_RULES[self.rule]

    @property
    def rounds(self) -> int:
        """Message rounds per step before the final estimate."""
        return FUSION_RULES[self.rule].rounds(self.iterations)


@dataclass(frozen=True, slots=True)
class FollowerConfig:
    uav: int
    n: int
    model: models.MotionModel
    dt_s: float
    fusion: FusionConfig = FusionConfig()
    fdi: FdiConfig = FdiConfig()
    radius_m: float = 30.0
    topology: TopologySpec = TopologySpec()

    def __post_init__(self) -> None:
        if self.n < 3:
            raise ValueError(f"a fleet needs n >= 3 followers, got {self.n}")
        if not 1 <= self.uav <= self.n:
            raise ValueError(f"uav must be 1..{self.n}, got {self.uav}")
        topology_of(self)  # an impossible graph (ring-k with 2k >= n) fails here
        rules.check_model(self.fusion.kind, self.model)
        if not SENSOR_TESTS[self.fdi.sensor_test].needs_predictions:
            try:
                self.fusion.kind.check(self.fusion.iterations, True)
            except ValueError as exc:
                raise ValueError(f"sensor test {self.fdi.sensor_test!r} {exc}") from None

    @property
    def prior_weight(self) -> float:
        """First-round messages carry the prior's information divided by this (ICF: N)."""
        return self.fusion.kind.prior_weight(self.n)

    @property
    def graph(self) -> Graph:
        return topology_of(self)

    @property
    def neighbours(self) -> tuple[int, ...]:
        return topology_of(self).neighbours(self.uav)



@dataclass(slots=True)
class FollowerCounters:
    steps: int = 0
    observations_used: int = 0
    observations_isolated: int = 0
    observations_late: int = 0
    messages_in: int = 0
    messages_stale: int = 0
    messages_foreign: int = 0
    messages_implausible: int = 0  # refused by `admission` (state, covariance or time)
    messages_inconsistent: int = 0  # refused by the consistency gate (`admission`)
    messages_wrong_step: int = 0  # fused in a round of another time: must stay 0
    reinitialised: int = 0


Message = RoundMessage | RelayMessage | LagSumMessage
"""What followers exchange: the rule's round messages (ICF's contributions, CI's estimates,
relay's observations) and every step's final estimate."""


@dataclass(frozen=True, slots=True)
class StepStart:
    message: Message
    verdicts: tuple[Verdict, ...]


@dataclass(slots=True)
class _Round:
    """Per-step scratch: which round we are in and what has arrived for it."""

    t_s: float
    stage: int
    inbox: dict[int, dict[int, Message]] = field(default_factory=dict)
    state: Any = None  # the fusion rule's round state (immutable: see `rules`)


@dataclass(frozen=True, slots=True)
class RoundCheckpoint:
    """A round's state before an `advance()` (see `Follower.checkpoint`)."""

    round: _Round
    stage: int
    state: Any
    carry: Any
    inbox: dict[int, dict[int, Message]]
    x: FloatArray
    P: FloatArray
    final: Estimate | None


_NOTHING: dict[int, Message] = {}


class Follower:
    def __init__(self, config: FollowerConfig, x0: FloatArray, P0: FloatArray, t0_s: float = 0.0):
        self.config = config
        self.rule = config.fusion.kind
        self._rounds = config.fusion.rounds
        graph = config.graph
        self._weight = graph.uniform_weight(config.uav)  # consensus weight (MH), one per link
        self._weights = dict(zip(graph.neighbours(config.uav),
                                 graph.neighbour_weights(config.uav), strict=True))
        self.filter = TrackFilter(config.model, x0, P0, t0_s)
        self.formation = Formation(config.n, config.radius_m)
        fdi = config.fdi
        self.loc = TimeoutDetector(fdi.loc_timeout_s, last_heard_s=t0_s)
        self.cn = {
            j: TimeoutDetector(fdi.cn_timeout_s, last_heard_s=t0_s) for j in config.neighbours
        }
        self._neighbours = config.neighbours  # the slot graph's (a property: computed once)
        self._in_force = frozenset(config.neighbours)  # the links of the graph in force
        self.sensor_test = SENSOR_TESTS[fdi.sensor_test](fdi, config.neighbours)
        self.admission = NeighbourAdmission(config.uav, config.neighbours, config.dt_s)
        self._gate = fdi.neighbour_gate  # the consistency test's threshold (None: off)
        self._pending_isolation: bool | None = None  # decided in a round, applied next step
        self.lost_test = WindowedChiSquare(fdi.window, fdi.thresholds(fdi.lost_alpha),
                                           fdi.min_samples)
        self.lost_track = False
        self._reinit = False  # this step's final is re-initialised from the observations
        self._round_obs: list[NeighbourObservation | None] = []
        self._P0 = np.array(P0, dtype=float)
        self._x0 = np.array(x0, dtype=float)
        self._carry: Any = None  # the fusion rule's last final round state (`rules`)
        self._prev_t_s = t0_s
        self.isolated = False
        self.neighbour_finals: dict[int, Estimate] = {}
        self.counters = FollowerCounters()
        self.final: Estimate | None = None
        self._round: _Round | None = None
        self._last_obs_s = -np.inf
        self._own_obs: NeighbourObservation | None = None
        self._detection: Detection | None = None

    # -- the graph in force (a range topology: it follows the positions) -----------

    def set_links(self, t_s: float, graph: Graph) -> None:
        """The graph in force from step `t_s` on (`topology.in_force`), before its
        `begin_step`: the consensus weights become its Metropolis-Hastings weights; a link
        out of range is not waited for and its CN timeout is held off (heard at `t_s`: it
        is not silent, it is away); with no link in force the follower is a fleet of one
        (`n` is 1: information-weighted consensus is then its local filter)."""
        uav = self.config.uav
        nb = graph.neighbours(uav)
        self._set_in_force(t_s, nb, graph.neighbour_weights(uav))

    def set_neighbours(self, t_s: float, degrees: Mapping[int, int]) -> None:
        """`set_links` from this follower's own view of the graph in force: its neighbours
        in force and their degrees (what a live companion is told each step); the same
        weights, w_ij = 1 / (1 + max(d_i, d_j)) with d_i the number of them."""
        unknown = set(degrees) - set(self.cn)
        if unknown:
            raise ValueError(f"uav {self.config.uav}: {sorted(unknown)} are not among its "
                             f"slot neighbours {self.config.neighbours}")
        own = len(degrees)
        nb = tuple(j for j in self.config.neighbours if j in degrees)
        self._set_in_force(t_s, nb, tuple(mh_weight(own, degrees[j]) for j in nb))

    def _set_in_force(self, t_s: float, nb: tuple[int, ...],
                      weights: tuple[float, ...]) -> None:
        if self._round is not None:
            raise RuntimeError("set_links inside a step")
        self._in_force = frozenset(nb)
        self._weights = dict(zip(nb, weights, strict=True))
        w = set(weights)
        self._weight = w.pop() if len(w) == 1 else None
        for j, det in self.cn.items():
            if j not in self._in_force:
                det.heard(t_s)

    # -- the step ---------------------------------------------------------------

    @property
    def t_s(self) -> float:
        return self.filter.t_s

    @property
    def pair_tests(self) -> dict[int, WindowedChiSquare]:
        """The paper's per-neighbour windows (the prediction sensor test only)."""
        return getattr(self.sensor_test, "pairs", {})

    @property
    def in_step(self) -> bool:
        return self._round is not None

    @property
    def stage(self) -> int:
        return self._round.stage if self._round else FINAL_STAGE

    def begin_step(self, t_s: float, observation: Observation | Detection | None) -> StepStart:
        if self._round is not None:
            raise RuntimeError("begin_step before the previous step was finished")
        if t_s <= self.filter.t_s and self.counters.steps > 0:
            raise ValueError(f"step time {t_s} does not move past {self.filter.t_s}")
        self.counters.steps += 1
        verdicts: list[Verdict] = []

        if observation is not None and not self._fresh(observation, t_s):
            self.counters.observations_late += 1
            observation = None
        if observation is not None:
            self.loc.heard(observation.t_s)
            self._last_obs_s = observation.t_s
        self._timeouts(t_s, verdicts)
        verdicts.extend(self.admission.verdicts(t_s))

        self._prev_t_s = self.filter.t_s
        self.filter.predict_to(t_s)
        z = R = None
        self._detection = None
        if isinstance(observation, Detection):
            # a relative detection goes to the rule's EKF update; the sensor and lost-track
            # tests, and a model's process-noise estimate, take positions: not this one
            rules.check_observation(self.rule, "relative")
            self._detection = observation
        elif observation is not None:
            z = np.array(observation.z_m)
            v0, v1 = observation.var_m2
            R = np.array([[v0, 0.0], [0.0, v1]])  # np.diag(var_m2), at a third of its cost
        self._own_obs = None if z is None or R is None else (z, R)
        self._round_obs = []
        self._sensor_test(t_s, z, R, verdicts)
        self._lost_track_test(t_s, verdicts)
        seen = z is not None or self._detection is not None
        use = seen and not self.isolated
        if seen and not use:
            self.counters.observations_isolated += 1
        if use:
            self.counters.observations_used += 1
        self.filter.adapt(z if use else None, R)

        rnd = _Round(t_s=t_s, stage=0)
        self._round = rnd
        message, rnd.state = self.rule.begin(self, t_s, use, z, R, self._carry)
        if self._rounds == 0:
            message = self._finish(*self.rule.final(self, rnd.state))
        return StepStart(message, tuple(verdicts))

    # -- what a fusion rule sees (`rules.RuleHost`) --------------------------------

    @property
    def uav(self) -> int:
        return self.config.uav

    @property
    def n(self) -> int:
        """The fleet size the rule sees: 1 when no link is in force (`set_links`)."""
        return self.config.n if self._in_force else 1

    @property
    def initial(self) -> tuple[FloatArray, FloatArray]:
        return self._x0, self._P0

    @property
    def detection(self) -> Detection | None:
        return self._detection

    def consensus(self, own: Sequence[float], neighbours: Sequence[RoundMessage],
                  values: Sequence[Sequence[float]]) -> tuple[float, ...]:
        """a += sum_j w_ij (a_j - a) over the neighbours heard, with the graph's
        Metropolis-Hastings weights (one eps when they are equal: the ring's 1/3)."""
        if self._weight is not None:
            return fusion.consensus_packed(own, values, self._weight)
        return fusion.consensus_weighted(own, values, [self._weights[m.uav] for m in neighbours])

    def receive(self, estimate: Message) -> None:
        """Take a neighbour's message (any stage); unknown senders, stale rounds and
        messages whose numbers cannot be (`admission`: the sender is flagged) are counted."""
        j = estimate.uav
        if j not in self.cn:
            self.counters.messages_foreign += 1
            return
        if not self.admission.admit(estimate, self.filter.t_s, self.counters.steps > 0):
            self.counters.messages_implausible += 1
            return
        if self._gate is not None and self.counters.steps > 0 and not (
                self.isolated or self.lost_track):
            f = self.filter
            reason = inconsistent(estimate, f.t_s, f.x, f.P, self.config.model, self._gate)
            if reason is not None and self.admission.doubt(estimate, reason, self._round):
                return  # put to the round's vote when it is advanced
            if reason is not None and not self.admission.excused(estimate):
                self.admission.refuse(j, f.t_s, reason)
                self.counters.messages_inconsistent += 1
                return
        self.counters.messages_in += 1
        self.cn[j].heard(estimate.t_s)
        if isinstance(estimate, Estimate) and estimate.is_final:  # (a Contribution never is)
            prev = self.neighbour_finals.get(j)
            if prev is None or estimate.t_s > prev.t_s:
                self.neighbour_finals[j] = estimate
            return
        rnd = self._round
        if rnd is None or abs(estimate.t_s - rnd.t_s) > TIME_EPS_S or estimate.stage < rnd.stage:
            self.counters.messages_stale += 1
            return
        rnd.inbox.setdefault(estimate.stage, {})[j] = estimate

    def expected(self) -> tuple[int, ...]:
        """Neighbours whose message for the current round is worth waiting for."""
        return tuple(j for j, det in self.cn.items() if not det.active and j in self._in_force)

    def round_complete(self) -> bool:
        rnd = self._round
        if rnd is None:
            return True
        got = rnd.inbox.get(rnd.stage, _NOTHING)
        for j, det in self.cn.items():  # noqa: SIM110 - expected(), without building it
            if j not in got and not det.active and j in self._in_force:
                return False
        return True

    def advance(self) -> Message:
        """Run one fusion round over what has arrived; return the next message."""
        rnd = self._round
        if rnd is None:
            raise RuntimeError("advance outside a step")
        got = rnd.inbox.pop(rnd.stage, {})
        seen = got  # what the sensor test reads: a tie's refusals too (`admission.tied`)
        if self._gate is not None:  # the gate's doubts on this round, put to its vote
            through, kept, refused = self.admission.judge(rnd, got, self._in_force)
            self.counters.messages_inconsistent += refused
            self.counters.messages_in += len(through)
            for m in through:
                self.cn[m.uav].heard(m.t_s)
                got.setdefault(m.uav, m)
            seen = {**{m.uav: m for m in kept}, **got} if kept else got
        neighbours = [got[j] for j in self._neighbours if j in got and j in self._in_force]
        self.counters.messages_wrong_step += sum(
            abs(m.t_s - rnd.t_s) > TIME_EPS_S for m in neighbours)
        if rnd.stage == 0 and not self.sensor_test.needs_predictions:
            self._round_sensor_test(seen)
        rnd.state = self.rule.combine(self, rnd.state, rnd.stage, neighbours)
        rnd.stage += 1
        if rnd.stage < self._rounds:
            message: Message = self.rule.message(self, rnd.state, rnd.t_s, rnd.stage)
            return message
        return self._finish(*self.rule.final(self, rnd.state))

    def finish_step(self) -> Estimate:
        """Run the remaining rounds with what has arrived (the shell's deadline passed)."""
        while self._round is not None:
            self.advance()
        assert self.final is not None
        return self.final

    def setpoint(self) -> Setpoint:
        """This follower's formation slot around its latest published estimate."""
        if self.final is None:
            raise RuntimeError("no estimate published yet")
        x = self.final.x
        vel = models.velocity_of(self.config.model, x, self.config.dt_s)
        return self.formation.setpoint(self.config.uav, self.final.t_s, (x[0], x[1]), vel)

    def checkpoint(self) -> RoundCheckpoint:
        """Everything the next `advance()` changes, so the round can be tried again with
        fewer of its messages (`restore`): for tools that replay a recorded run."""
        rnd = self._round
        if rnd is None:
            raise RuntimeError("checkpoint outside a step")
        return RoundCheckpoint(rnd, rnd.stage, rnd.state, self._carry,
                               {s: dict(d) for s, d in rnd.inbox.items()},
                               self.filter.kf.x, self.filter.kf.P, self.final)

    def restore(self, ckpt: RoundCheckpoint, keep: Collection[int]) -> None:
        """Back to `ckpt`, with only the messages from `keep` in that round's inbox."""
        rnd = ckpt.round
        rnd.stage, rnd.state, self._carry = ckpt.stage, ckpt.state, ckpt.carry
        rnd.inbox = {s: dict(d) for s, d in ckpt.inbox.items()}
        got = rnd.inbox.get(ckpt.stage, {})
        rnd.inbox[ckpt.stage] = {j: e for j, e in got.items() if j in keep}
        self.filter.kf.x, self.filter.kf.P, self.final = ckpt.x, ckpt.P, ckpt.final
        self._round = rnd

    # -- internals --------------------------------------------------------------

    def _finish(self, x: FloatArray, P: FloatArray) -> Estimate:
        assert self._round is not None
        if self._reinit:
            x, P = self._reinitialised(x)
        extra = self.filter.inflation()
        if extra is not None:
            P = P + extra
        self.filter.set_state(x, P)
        self._carry = self._round.state
        final = Estimate(self.config.uav, self._round.t_s, FINAL_STAGE, x.copy(), P.copy())
        self.final = final
        self._round = None
        return final

    def _fresh(self, obs: Observation | Detection, t_s: float) -> bool:
        """An observation belongs to this step and is newer than the last one used."""
        return abs(obs.t_s - t_s) <= TIME_EPS_S and obs.t_s > self._last_obs_s + TIME_EPS_S

    def _timeouts(self, t_s: float, verdicts: list[Verdict]) -> None:
        uav = self.config.uav
        change = self.loc.check(t_s)
        if change is not None:
            state = VerdictState.DETECTED if change else VerdictState.CLEARED
            verdicts.append(Verdict(t_s, uav, FaultKind.LOC, state, uav))
        for j, det in self.cn.items():
            change = det.check(t_s)
            if change is not None:
                state = VerdictState.DETECTED if change else VerdictState.CLEARED
                verdicts.append(Verdict(t_s, uav, FaultKind.CN, state, uav, peer=j))

    def _sensor_test(
        self, t_s: float, z: FloatArray | None, R: FloatArray | None, verdicts: list[Verdict]
    ) -> None:
        """The sensor test's begin-of-step hook, and a decision from the last step's round."""
        cfg = self.config
        own = None if z is None or R is None else (z, R)
        change = self._pending_isolation
        self._pending_isolation = None
        if self.sensor_test.needs_predictions:
            predicted: dict[int, NeighbourObservation | None] = {}
            for j in self._neighbours:
                prev = self.neighbour_finals.get(j)
                p = None
                if own is not None and prev is not None:
                    age = t_s - prev.t_s
                    if TIME_EPS_S < age <= cfg.fdi.cn_timeout_s + TIME_EPS_S:
                        p = predicted_position(cfg.model, prev.x, prev.P, age)
                predicted[j] = p
            change = self.sensor_test.at_begin(self.isolated, own, predicted)
        self._set_isolation(t_s, change, verdicts)

    def _round_sensor_test(self, got: dict[int, Message]) -> None:
        """The neighbours' observations of this step, from their first-round messages."""
        cfg = self.config
        rnd = self._round
        assert rnd is not None
        seen: list[NeighbourObservation | None] = []
        for j in self._neighbours:
            m = got.get(j)
            prev = self.neighbour_finals.get(j)
            obs = None
            if (m is not None and prev is not None
                    and not isinstance(m, RelayMessage | LagSumMessage)
                    and abs(prev.t_s - self._prev_t_s) <= TIME_EPS_S):
                xp, Pp = predict_state(cfg.model, prev.x, prev.P, rnd.t_s - prev.t_s)
                obs = fusion.observation_of(m, xp, Pp, cfg.prior_weight)
            seen.append(obs)
        self._round_obs = seen
        own = self._own_obs
        change = self.sensor_test.at_round(self.isolated, own, seen)
        if change is not None and change != self.isolated:
            self._pending_isolation = change

    def _lost_track_test(self, t_s: float, verdicts: list[Verdict]) -> None:
        """Does the estimate still explain the own observations? A windowed innovation test
        of the own observation against the own prediction (with the sensor vouched for by
        the neighbours: otherwise it is the sensor test's business). When it fails, this
        step's final estimate is re-initialised from the observations of the step (own and
        neighbours'), and a TRACK verdict says so; cleared once the test is quiet again."""
        self._reinit = False
        if not self.sensor_test.tells_lost_track:
            return
        own = self._own_obs
        d2 = None
        if own is not None and not self.isolated:
            z, R = own
            x, P = self.filter.x, self.filter.P
            d2 = mahalanobis2(float(z[0] - x[0]), float(z[1] - x[1]), P[:2, :2] + R)
        test = self.lost_test
        test.push(d2)
        uav = self.config.uav
        if d2 is not None and test.alarm and not self.sensor_test.own_sensor_suspect():
            self._reinit = True
            test.reset()
            self.counters.reinitialised += 1
            if not self.lost_track:
                self.lost_track = True
                verdicts.append(Verdict(t_s, uav, FaultKind.TRACK, VerdictState.DETECTED, uav))
        elif self.lost_track and test.ready and not test.alarm:
            self.lost_track = False
            verdicts.append(Verdict(t_s, uav, FaultKind.TRACK, VerdictState.CLEARED, uav))

    def _reinitialised(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """A fresh start at the information-weighted mean of this step's observations (own
        and neighbours'), with the prior's velocity uncertainty; the velocity is kept."""
        obs = [o for o in [self._own_obs, *self._round_obs] if o is not None]
        info = np.zeros((2, 2))
        iz = np.zeros(2)
        for z, R in obs:
            Ri = np.linalg.inv(R)
            info += Ri
            iz += Ri @ z
        Pz = np.linalg.inv(info)
        x = x.copy()
        x[:2] = Pz @ iz
        P = self._P0.copy()
        P[:2, :] = 0.0
        P[:, :2] = 0.0
        P[:2, :2] = Pz
        return x, P

    def _set_isolation(self, t_s: float, change: bool | None, verdicts: list[Verdict]) -> None:
        if change is None or change == self.isolated:
            return
        uav = self.config.uav
        self.isolated = change
        if change:
            verdicts.append(Verdict(t_s, uav, FaultKind.SENSOR, VerdictState.DETECTED, uav, 0,
                                    self.sensor_test.statistic()))
        else:
            verdicts.append(Verdict(t_s, uav, FaultKind.SENSOR, VerdictState.CLEARED, uav))
