"""The companion's protocol for a multi-target scenario (`[targets]`): scans in, track sets
out. Sans-IO, lockstep; the same face to the shell as `companion.tracking.Tracking`.

Per clock tick (the autopilot's LOCAL_POSITION_NED at the step's time):
  1. the step's scan (its FLEET_DETECTIONS parts, whole; none: LOC) goes to the follower's
     tracker, and the pure `FusedTracker` (`core.multitarget.fleetnode`, built by
     `scenario.mtlive.fused_tracker` as the Monte Carlo's fleet builds it) begins the
     step: its round-0 track set goes out as FLEET_TRACK parts (`Parts`);
  2. each round fuses once every neighbour's message of the round before is in (or the
     lockstep hub's FLEET_SYNC says the rest will not come): `combine`, the next message;
  3. after the scenario's `fusion.iterations` rounds, `final`: the fused confirmed tracks
     under their fleet ids go to the ground as a stage-255 FLEET_TRACK set (which is also
     what the hub's lockstep barrier waits for), and the FDI's new events as verdicts.
A neighbour's message of a step not begun yet is held until it begins; one of a round
already over is counted `late_neighbour`. The formation holds its slots around the
region's centre (where the Monte Carlo's sensors sit): a follower of the region, not of
one target; `anchor` is the single-target follower the guidance flies by, its estimate
the centre. With `targets.follow`, the centre is instead the fused track(s) the pure
`core.multitarget.follow.TrackFollow` associates with the named target(s): the anchor
steps at the step's end, observing that centre (nothing followed yet: predicted).
"""

from __future__ import annotations

import collections
import logging
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from companion import clock as clk
from companion.tracking import Alarm, InForce, Notice, Output, Timer, Tracking
from fleettrack.core.follower import Follower
from fleettrack.core.multitarget.fleetfusion import MultiTargetFdi, TrackSetMessage
from fleettrack.core.multitarget.types import Scan, Track
from fleettrack.core.types import FaultKind, Observation, Verdict, VerdictState
from fleettrack.mavlink import tracks_wire
from fleettrack.mavlink.codec import RelayAssembler
from fleettrack.scenario import Scenario
from fleettrack.scenario.mtlive import RELAY_RULE, fused_tracker, track_follow
from fleettrack.scenario.mtworld import region_area_m2

log = logging.getLogger(__name__)

LOCKSTEP_GRACE_S = 0.6
"""The step's timer only guards against a dead hub (as the single-target lockstep's)."""
TIME_EPS_S = 1e-6
KINDS = {"LOC": FaultKind.LOC, "CN": FaultKind.CN, "SENSOR": FaultKind.SENSOR}


@dataclass(frozen=True, slots=True)
class Parts:
    """MAVLink messages to send as one round (or, `final`, the step's published set)."""

    msgs: list[Any]
    final: bool
    t_s: float
    tracks: tuple[Track, ...] = ()
    health: MultiTargetFdi | None = None  # final: the FDI's LOC and CN (for the telemetry)


class MultiTracking:
    def __init__(self, scenario: Scenario, uav: int, free: bool,
                 counters: collections.Counter[str] | None = None,
                 links_in_force: InForce | None = None, timebase: Any = None):
        if free:
            raise ValueError("--clock free: a scenario with a targets section flies in "
                             "lockstep (--clock lockstep)")
        spec = scenario.targets
        if spec is None:
            raise ValueError(f"{scenario.name}: no [targets] section")
        self.sc, self.uav, self.free = scenario, uav, False
        self.spec = spec
        self.clock = clk.TickClock()
        self.counters: collections.Counter[str] = (
            collections.Counter() if counters is None else counters)
        self._build_fusion()
        self.rounds = scenario.fusion.iterations
        self.density = spec.clutter_rate / region_area_m2(spec)
        self.anchor = self._new_anchor()
        self.follow = track_follow(scenario)
        self.lockstep = True
        self.scans = RelayAssembler(self.counters, "detections")
        self.parts = RelayAssembler(self.counters, "tracks")
        self.pending: dict[int, tuple[float, Any, float]] = {}  # time_usec -> (t_s, z, var)
        self.t_s = -1.0
        self.stage = 0  # the round whose inputs are awaited (messages of stage - 1)
        self.in_step = False
        self._inbox: dict[int, TrackSetMessage] = {}
        self._early: list[TrackSetMessage] = []
        self._events = 0
        self._timer_key: tuple[float, int] | None = None
        self.published: tuple[Track, ...] = ()
        self._out: list[Output | Parts] = []

    def _build_fusion(self) -> None:
        """The pure protocol this follower runs, and its neighbours in the graph's order."""
        self.node = fused_tracker(self.sc, self.uav)
        self.neighbours = tuple(self.node.fusion.weight_of)

    def _new_anchor(self) -> Follower:
        cfg = self.sc.follower_config(self.uav)
        cfg = replace(cfg, fusion=replace(cfg.fusion, rule="local", iterations=1),
                      fdi=replace(cfg.fdi, sensor_test="prediction"))
        x, P = self.sc.prior()
        x = np.zeros_like(x)
        x[:2] = self.spec.centre_m
        return Follower(cfg, x, P, 0.0)

    @property
    def follower(self) -> Follower:
        return self.anchor

    def _begin_centre(self, t_s: float) -> None:
        if self.follow is None:
            self.anchor.begin_step(t_s, None)  # the region's centre, predicted

    def _end_centre(self, t_s: float, tracks: tuple[Track, ...]) -> None:
        """The step's published tracks: the followed ones' centre, for the formation."""
        if self.follow is None:
            return
        centre = self.follow.update(t_s, tracks)
        var = self.sc.sensor.sigma_m ** 2
        self.anchor.begin_step(t_s, None if centre is None else
                               Observation(t_s, centre, (var, var)))

    def drain(self) -> list[Output | Parts]:
        out, self._out = self._out, []
        return out

    # -- inputs -----------------------------------------------------------------

    def detections(self, msg: Any) -> None:
        """A FLEET_DETECTIONS part of the own sensor; the scan is kept once whole."""
        whole = self.scans.add(self.uav, msg.time_usec, 0, msg.part, msg.parts, msg)
        if whole is None:
            return
        try:
            t_s, z, var = tracks_wire.scan_from_parts(whole)
        except ValueError:
            self.counters["detections_malformed"] += 1
            return
        if t_s <= self.t_s + 1e-9:
            self.counters["late"] += 1
            return
        self.counters["observations"] += 1
        self.pending = {k: v for k, v in self.pending.items() if v[0] > self.t_s}
        self.pending[msg.time_usec] = (t_s, z, var)

    def observation(self, obs: Any, now: float, source: str = "sensor") -> None:
        self.counters["foreign"] += 1  # a single target's observation: not ours

    def neighbour(self, msg: Any, now: float) -> bool:
        """A neighbour's FLEET_TRACK part; True when it completed a round message taken."""
        if msg.get_type() != "FLEET_TRACK":
            self.counters["foreign"] += 1
            return False
        whole = self.parts.add(msg.uav_id, msg.time_usec, msg.stage, msg.part, msg.parts, msg)
        if whole is None:
            return False
        if msg.stage == tracks_wire.FINAL_STAGE:
            self.counters["neighbour_published"] += 1  # its picture: the ground's, not ours
            return False
        try:
            m = tracks_wire.track_set_from_parts(whole, self.sc.n_uavs)
        except ValueError:
            self.counters["tracks_malformed"] += 1
            return False
        if m.uav not in self.neighbours:
            self.counters["foreign"] += 1
            return False
        self.counters["neighbour_messages"] += 1
        if m.t_s > self.t_s + TIME_EPS_S or not self.in_step:
            if m.t_s > self.t_s + TIME_EPS_S and len(self._early) < 256:
                self.counters["held_early"] += 1
                self._early.append(m)
            else:
                self.counters["late_neighbour"] += 1
            return False
        self._take(m)
        return True

    def _take(self, m: TrackSetMessage) -> None:
        if abs(m.t_s - self.t_s) > TIME_EPS_S or m.stage != self.stage - 1:
            self.counters["late_neighbour"] += 1
            self.node.fusion.fdi.heard(m.uav, m.t_s)  # heard: the link is alive
            return
        self._inbox[m.uav] = m

    def links(self, msg: Any) -> None:
        self.counters["foreign"] += 1  # a fixed graph (scenario.mtlive)

    def tick(self, t_s: float, now: float) -> None:
        verdict = self.clock.tick(t_s, now)
        if verdict is clk.Tick.STALE:
            self.counters["stale_ticks"] += 1
            return
        if verdict is clk.Tick.RESET:
            log.warning("clock went back to t=%.2f s: the multi-target fleet does not "
                        "restart; ticks ignored", t_s)
            self.counters["clock_resets"] += 1
            return
        self.step(t_s, now)

    def check_clock(self, now: float) -> None:
        if self.clock.live.check(now):
            self.counters["sim_lost"] += 1
            self._out.append(Notice(f"uav{self.uav}: simulator lost, holding setpoint"))

    def sync(self, t_s: float, stage: int) -> None:
        """Lockstep hub: every message of `stage` has been routed."""
        if self.in_step and abs(t_s - self.t_s) < 1e-6 and stage == self.stage - 1:
            self.counters["rounds_synced"] += 1
            self._advance()
            self.pump()

    def grace(self, key: tuple[float, int]) -> None:
        if self._timer_key == key:
            self._timer_key = None
        if self.in_step and abs(key[0] - self.t_s) < 1e-9:
            self.counters["rounds_timed_out"] += 1
            while self.in_step:
                self._advance()

    # -- the step ---------------------------------------------------------------

    def step(self, t_s: float, now: float) -> None:
        if self.in_step:
            self.counters["rounds_cut"] += 1
            while self.in_step:
                self._advance()
        if t_s <= self.t_s + 1e-9:
            return
        self.t_s, self.stage, self._inbox = t_s, 1, {}
        self._begin_centre(t_s)
        scan = next(((z, var) for ts, z, var in self.pending.values()
                     if abs(ts - t_s) < 1e-6), None)
        self.pending = {k: v for k, v in self.pending.items() if v[0] > t_s + 1e-6}
        scanned = scan is not None  # each detection's noise as the sensor says (R = var I)
        z, var = scan if scan is not None else (np.zeros((0, 2)), self.sc.sensor.sigma_m**2)
        self.node.tracker.step([Scan(t_s, z, var * np.eye(2),
                                     self.spec.p_detect_of(self.uav - 1), self.density)])
        first = self.node.begin(t_s, scanned)
        self.in_step = True
        self._out.append(Parts(tracks_wire.track_set_msgs(first), False, t_s))
        early, self._early = self._early, []
        for m in early:
            if m.t_s > t_s + TIME_EPS_S:
                self._early.append(m)
            else:
                self._take(m)
        self.pump()

    def round_complete(self) -> bool:
        return self.in_step and all(j in self._inbox for j in self.neighbours)

    def pump(self) -> None:
        while self.round_complete():
            self._advance()
        if self.in_step:
            key = (self.t_s, -1)
            if key != self._timer_key:
                self._timer_key = key
                self._out.append(Timer(key, LOCKSTEP_GRACE_S))

    def _advance(self) -> None:
        """Fuse the round with what is in; the next message, or the step's end."""
        # in the graph's order, as the in-process fleet fuses them (adoption order, sums)
        msgs = [self._inbox[j] for j in self.neighbours if j in self._inbox]
        m = self.node.combine(self.stage, msgs)
        self._inbox = {}
        if self.stage < self.rounds:
            self.stage += 1
            self._out.append(Parts(tracks_wire.track_set_msgs(m), False, self.t_s))
            return
        self.in_step = False
        tracks = self.node.final()
        self.published = tracks
        self._end_centre(self.t_s, tracks)
        self._out.append(Parts(tracks_wire.published_msgs(self.uav, self.t_s, tracks), True,
                               self.t_s, tracks, self.node.fusion.fdi))
        events = self.node.fusion.events
        for e in events[self._events:]:
            kind = KINDS[e.kind]
            subject, peer = (self.uav, e.about) if kind is FaultKind.CN else (e.about, 0)
            self._out.append(Alarm(Verdict(e.t_s, self.uav, kind,
                                           VerdictState.DETECTED if e.active
                                           else VerdictState.CLEARED, subject, peer)))
        self._events = len(events)

    def flags(self) -> int:
        return 0

    def restart(self, t_s: float) -> None:  # the shell's: not for a multi-target fleet
        self.counters["clock_resets"] += 1


def tracking_of(scenario: Scenario) -> type[Tracking] | type[MultiTracking]:
    """The companion's protocol for `scenario`: many targets (their tracks fused, or
    their scans relayed: fusion.rule "relay"), or the one target."""
    if scenario.targets is None:
        return Tracking
    if scenario.fusion.rule == RELAY_RULE:
        from companion.mtrelay import RelayTracking  # it builds on this module
        return RelayTracking
    return MultiTracking
