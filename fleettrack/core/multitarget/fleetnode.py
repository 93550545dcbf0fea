"""One follower of a multi-target fleet: its tracker and its fusion of tracks, fed back. Pure.

A step, after the follower's tracker took its scan (gating, association, initiation,
deletion: `tracker.Tracker`):
  1. each track goes to the fusion (`fleetfusion.TrackFusion`) with its prior, the
     tracker's state of the last step (as the fusion left it) predicted to now, and the
     detection it used, recovered from the update's information (posterior less prior:
     H'R^-1 H and H'R^-1 z, exact for a Kalman update, the weighted mean for JPDA's);
  2. the rounds (`combine`);
  3. every confirmed track the fleet detected this step goes back into the tracker
     (`Tracker.adopt`): its fused estimate, confirmed, its miss count reset, so that a
     follower that does not see a target (a miss, LOC, a faulty sensor) keeps the
     fleet's track of it and every follower predicts the same prior next step (what
     ICF needs). A confirmed track the fleet did not detect only takes the fused
     estimate; the tracker's own deletion rule drops it, as it drops a dead target's.
The follower reports the fused confirmed tracks under their fleet ids.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from fleettrack.core import fusion, kalman
from fleettrack.core.multitarget import t2t
from fleettrack.core.multitarget.fleetfusion import (
    FdiEvent,
    FusedTrack,
    LocalTrack,
    TrackFusion,
    TrackSetMessage,
)
from fleettrack.core.multitarget.tracker import Tracker
from fleettrack.core.multitarget.types import Scan, Track, TrackStatus
from fleettrack.core.types import FloatArray

MIN_SUPPORT = 0.5
"""A fused track is reported and taken back when at least this fraction of the fleet
detected it this step (the consensus `support`): a target every sensor covers scores
p_D, a track of one follower's clutter about 1/N at its holder and less elsewhere."""
MERGE_ALPHA = 0.01
"""Two fused tracks closer than this chi-square level on the full state are one target."""
DETECTION_INFO_RTOL = 1e-9
"""An update's position information below this fraction of the prior's counts as none."""


def used_detection(prior: tuple[FloatArray, FloatArray], post: tuple[FloatArray, FloatArray]
                   ) -> tuple[FloatArray, FloatArray] | None:
    """The position detection (z, R) an update of `prior` into `post` fused, from the
    difference of their information (None: the update added none)."""
    vp, Vp = fusion.to_information(*prior)
    v, V = fusion.to_information(*post)
    dV = fusion.symmetrize(V[:2, :2] - Vp[:2, :2])
    floor = DETECTION_INFO_RTOL * float(np.trace(Vp[:2, :2]))
    if not (dV[0, 0] > floor and dV[1, 1] > floor and np.linalg.det(dV) > floor * floor):
        return None
    R = fusion.symmetrize(fusion.inverse(dV))
    return R @ (v - vp)[:2], R


def duplicates(fused: Sequence[FusedTrack], gate: float, floor_m2: float = 0.0
               ) -> list[FusedTrack]:
    """The tracks of `fused` that duplicate another one: two whose full states pass
    the track-to-track gate (`gate`, on d2 of every state entry: crossing targets differ
    in velocity, two tracks of one target do not); of each such pair the younger goes
    (its id confirmed later; at equal age the one of less support, then the higher id),
    so that the fleet's id of a target does not change."""
    if len(fused) < 2:
        return []
    order = sorted(fused, key=lambda f: (f.since_s, -f.support, f.track.track_id))
    states = [(f.track.x, f.track.P) for f in order]
    d2 = t2t.distances(states, states, dims=states[0][0].shape[0], floor_m2=floor_m2)
    gone: list[FusedTrack] = []
    kept: list[int] = []
    for i, f in enumerate(order):
        if any(d2[i, j] <= gate for j in kept):
            gone.append(f)
        else:
            kept.append(i)
    return gone


class FusedTracker:
    """A follower's tracker and its side of the fusion of tracks (see the module)."""

    def __init__(self, tracker: Tracker, fusion_node: TrackFusion,
                 min_support: float = MIN_SUPPORT):
        if not 0.0 < min_support <= 1.0:
            raise ValueError(f"min_support must lie in (0, 1], got {min_support}")
        self.tracker = tracker
        self.fusion = fusion_node
        self.min_support = min_support
        self._merge_gate = t2t.gate_threshold(MERGE_ALPHA, dims=4)
        # What a birth assumed beyond its detection: velocity 0 at init_sigma_mps per axis.
        Vb = np.zeros((4, 4))
        Vb[2, 2] = Vb[3, 3] = 1.0 / tracker.config.init_sigma_mps**2
        self._birth = (np.zeros(4), Vb)
        self._last: dict[int, tuple[FloatArray, FloatArray]] = {}
        self._last_t_s: float | None = None

    @property
    def uav(self) -> int:
        return self.fusion.uav

    def begin(self, t_s: float, scanned: bool = True) -> TrackSetMessage:
        """The step's first message, once the tracker took the step's scan (`scanned`
        False: it had none, LOC)."""
        tr = self.tracker
        tr.predict_to(t_s)
        priors: dict[int, tuple[FloatArray, FloatArray]] = {}
        if self._last_t_s is not None:
            dt = t_s - self._last_t_s
            F, Q, Bu = kalman.step_matrices(tr.config.model, dt)
            priors = {i: (F @ x + Bu, F @ P @ F.T + Q) for i, (x, P) in self._last.items()}
        local = []
        for track in tr.tracks(tentative=True):
            prior = priors.get(track.track_id)
            birth = None
            if prior is None:  # born on a detection this step: the detection itself
                det: tuple[FloatArray, FloatArray] | None = (track.x[:2], track.P[:2, :2])
                birth = self._birth
            else:
                det = used_detection(prior, (track.x, track.P))
            local.append(LocalTrack(track, prior, det, birth))
        return self.fusion.begin(t_s, local, scanned=scanned)

    def combine(self, stage: int, messages: Sequence[TrackSetMessage]) -> TrackSetMessage:
        return self.fusion.combine(stage, messages)

    def final(self) -> tuple[Track, ...]:
        """The fused confirmed tracks, fed back into the tracker."""
        out = []
        tr = self.tracker
        fused = [f for f in self.fusion.final_tracks()
                 if f.track.status == TrackStatus.CONFIRMED and f.support >= self.min_support]
        for f in duplicates(fused, self._merge_gate):
            if f.local_id is not None and bool(np.any(tr.ids == f.local_id)):
                tr.drop(f.local_id)
            fused.remove(f)
        for f in fused:
            t = f.track
            if f.support > 0.0:
                tr.adopt(t.track_id if f.local_id is None else f.local_id, t.x, t.P)
            elif f.local_id is not None and bool(np.any(tr.ids == f.local_id)):
                tr.set_state(f.local_id, t.x, t.P)
            else:
                continue
            out.append(t)
        self._last = {int(i): (tr.x[k].copy(), tr.P[k].copy()) for k, i in enumerate(tr.ids)}
        self._last_t_s = tr.t_s
        return tuple(out)


class FleetTracks:
    """The fleet's fusion of tracks over one run: every follower's `FusedTracker`, rounds
    in lockstep (the Monte Carlo's `rule` hook product, `evaluation.mtt.TrackFusion`).

    `delivered(sender, receiver, t_s) -> bool` says whether a message arrives (None: all
    do: a CN fault cuts links); `scanned(uav, t_s) -> bool` whether the follower had a
    scan (None: all had: a LOC fault has none)."""

    def __init__(self, nodes: Sequence[FusedTracker], rounds: int,
                 delivered: Callable[[int, int, float], bool] | None = None,
                 scanned: Callable[[int, float], bool] | None = None):
        if rounds < 1:
            raise ValueError(f"track fusion needs >= 1 round, got {rounds}")
        self.nodes = {node.uav: node for node in nodes}
        self.rounds = rounds
        self.delivered = delivered
        self.scanned = scanned

    def step(self, t_s: float, scans: Sequence[Scan] | None = None
             ) -> list[tuple[Track, ...]]:
        """After every follower's tracker took its scan of `t_s` (`scans`: each
        follower's, in the order the nodes were given, for the trackers to take first):
        each follower's fused confirmed tracks, in that order."""
        if scans is not None:
            for node, scan in zip(self.nodes.values(), scans, strict=True):
                node.tracker.step([scan])
        ok = self.delivered or (lambda s, r, t: True)
        seen = self.scanned or (lambda u, t: True)
        msgs = {u: node.begin(t_s, seen(u, t_s)) for u, node in self.nodes.items()}
        for stage in range(1, self.rounds + 1):
            msgs = {u: node.combine(stage, [msgs[j] for j in node.fusion.weight_of
                                            if j in msgs and ok(j, u, t_s)])
                    for u, node in self.nodes.items()}
        return [node.final() for node in self.nodes.values()]

    def events(self, uav: int) -> list[FdiEvent]:
        return self.nodes[uav].fusion.events
