"""The companion's protocol for a multi-target scenario flown by relaying scans
(`fusion.rule = "relay"`): the pure `ScanRelayNode` (`core.multitarget.scanrelay`, built
as the Monte Carlo's fleet builds it) in the lockstep shell of `MultiTracking`.

Per clock tick: the step's own scan (FLEET_DETECTIONS, whole; none: LOC) begins the
step, and the round-0 message (the own scan, and those learned in the last round of the
step before) goes out as FLEET_SCAN_RELAY parts; each round takes every neighbour's
message of the round before (or what the hub's FLEET_SYNC says is all), in the graph's
order, and sends the scans first learned from them; after `fusion.iterations` rounds the
follower's tracker steps on every scan it knows and its confirmed tracks go to the ground
as a stage-255 FLEET_TRACK set, as `MultiTracking`'s fused tracks do (so `score` reads
them unchanged). Track ids are the one numbering every follower's tracker gives from the
same scans. A scan's detection probability and clutter density are the scenario's for
its origin.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from companion.mttracking import KINDS, TIME_EPS_S, MultiTracking, Parts
from companion.tracking import Alarm
from fleettrack.core.multitarget.fleetfusion import MultiTargetFdiConfig
from fleettrack.core.multitarget.scanrelay import ScanMessage, ScanRelayNode
from fleettrack.core.multitarget.types import Scan
from fleettrack.core.types import FINAL_STAGE, FaultKind, FloatArray, Verdict, VerdictState
from fleettrack.mavlink import scanrelay_wire, tracks_wire

MESSAGE = "FLEET_SCAN_RELAY"


class RelayTracking(MultiTracking):
    """One follower of the relay of scans; the shell's face is `MultiTracking`'s."""

    def _build_fusion(self) -> None:
        spec, sc = self.spec, self.sc
        fdi = MultiTargetFdiConfig(loc_timeout_s=sc.fdi.loc_timeout_s,
                                   cn_timeout_s=sc.fdi.cn_timeout_s, p_detect=spec.p_detect)
        self.neighbours = tuple(sc.graph.neighbours(self.uav))
        self.relay = ScanRelayNode(self.uav, self.neighbours,
                                   spec.tracker_config(first_id=1), fdi)
        self._relay_inbox: dict[int, ScanMessage] = {}
        self._relay_early: list[ScanMessage] = []
        self._relay_ahead: list[ScanMessage] = []

    def scan_of(self, origin: int, t_s: float, z: FloatArray, var: float) -> Scan:
        """A scan as the tracker takes it: its origin's detection probability."""
        return Scan(t_s, z, var * np.eye(2), self.spec.p_detect_of(origin - 1), self.density)

    # -- inputs -----------------------------------------------------------------

    def neighbour(self, msg: Any, now: float) -> bool:
        """A neighbour's FLEET_SCAN_RELAY part; True when it completed a round message."""
        if msg.get_type() != MESSAGE:
            published = msg.get_type() == "FLEET_TRACK" and msg.stage == FINAL_STAGE
            # a neighbour's picture (a part of it): the ground's, not ours
            self.counters["neighbour_published_parts" if published else "foreign"] += 1
            return False
        whole = self.parts.add(msg.uav_id, msg.time_usec, msg.stage, msg.part, msg.parts, msg)
        if whole is None:
            return False
        try:
            m = scanrelay_wire.scan_message_from_parts(whole, self.sc.n_uavs, self.scan_of)
        except ValueError:
            self.counters["scans_malformed"] += 1
            return False
        if m.uav not in self.neighbours:
            self.counters["foreign"] += 1
            return False
        self.counters["neighbour_messages"] += 1
        if m.t_s > self.t_s + TIME_EPS_S or not self.in_step:
            if m.t_s > self.t_s + TIME_EPS_S and len(self._relay_early) < 256:
                self.counters["held_early"] += 1
                self._relay_early.append(m)
            else:
                self.counters["late_neighbour"] += 1
            return False
        self._take_scans(m)
        return True

    def _take_scans(self, m: ScanMessage) -> None:
        if abs(m.t_s - self.t_s) <= TIME_EPS_S and m.stage >= self.stage:
            # a round ahead (its sender's inputs came first): held for its round
            self.counters["held_ahead"] += 1
            self._relay_ahead.append(m)
            return
        if abs(m.t_s - self.t_s) > TIME_EPS_S or m.stage != self.stage - 1:
            self.counters["late_neighbour"] += 1
            self.relay.fdi.heard(m.uav, m.t_s)  # heard: the link is alive
            return
        self._relay_inbox[m.uav] = m

    # -- the step ---------------------------------------------------------------

    def step(self, t_s: float, now: float) -> None:
        if self.in_step:
            self.counters["rounds_cut"] += 1
            while self.in_step:
                self._advance()
        if t_s <= self.t_s + 1e-9:
            return
        self.t_s, self.stage, self._relay_inbox, self._relay_ahead = t_s, 1, {}, []
        self._begin_centre(t_s)
        own = next(((z, var) for ts, z, var in self.pending.values()
                    if abs(ts - t_s) < 1e-6), None)
        self.pending = {k: v for k, v in self.pending.items() if v[0] > t_s + 1e-6}
        scan = None if own is None else self.scan_of(self.uav, t_s, *own)
        first = self.relay.begin(t_s, scan)
        self.in_step = True
        self._out.append(Parts(scanrelay_wire.scan_message_msgs(first), False, t_s))
        early, self._relay_early = self._relay_early, []
        for m in early:
            if m.t_s > t_s + TIME_EPS_S:
                self._relay_early.append(m)
            else:
                self._take_scans(m)
        self.pump()

    def round_complete(self) -> bool:
        return self.in_step and all(j in self._relay_inbox for j in self.neighbours)

    def _advance(self) -> None:
        """The round with what is in; the next message, or the step's end."""
        msgs = [self._relay_inbox[j] for j in self.neighbours if j in self._relay_inbox]
        m = self.relay.combine(self.stage, msgs)
        self._relay_inbox = {}
        if self.stage < self.rounds:
            self.stage += 1
            self._out.append(Parts(scanrelay_wire.scan_message_msgs(m), False, self.t_s))
            ahead, self._relay_ahead = self._relay_ahead, []
            for a in ahead:
                self._take_scans(a)
            return
        self.in_step = False
        tracks = self.relay.final()
        self.published = tracks
        self._end_centre(self.t_s, tracks)
        self._out.append(Parts(tracks_wire.published_msgs(self.uav, self.t_s, tracks), True,
                               self.t_s, tracks, self.relay.fdi))
        events = self.relay.events
        for e in events[self._events:]:
            kind = KINDS[e.kind]
            subject, peer = (self.uav, e.about) if kind is FaultKind.CN else (e.about, 0)
            self._out.append(Alarm(Verdict(e.t_s, self.uav, kind,
                                           VerdictState.DETECTED if e.active
                                           else VerdictState.CLEARED, subject, peer)))
        self._events = len(events)
