"""One follower of a multi-target fleet: its tracker and its fusion of tracks, fed back. Pure.

A step (`begin`, `combine` per round, `final`):
  1. the tracker predicts its tracks to the step's time (the priors), then takes the own
     scan (gating, association, initiation, deletion: `tracker.Tracker`);
  2. each track goes to the fusion (`fleetfusion.TrackFusion`) with its prior and the
     detection it used, recovered from the update's information (posterior less prior:
     H'R^-1 H and H'R^-1 z, exact for a Kalman update, the weighted mean for JPDA's);
  3. after the rounds, every confirmed track the fleet detected this step goes back into
     the tracker (`Tracker.adopt`): its fused estimate, confirmed, its miss count reset,
     so that a follower that does not see a target (a miss, LOC, a faulty sensor) keeps
     the fleet's track of it and every follower predicts the same prior next step (what
     ICF needs). A confirmed track the fleet did not detect only takes the fused
     estimate; the tracker's own deletion rule drops it, as it drops a dead target's.
The follower reports the fused confirmed tracks under their fleet ids.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fleettrack.core import fusion
from fleettrack.core.multitarget.fleetfusion import LocalTrack, TrackFusion, TrackSetMessage
from fleettrack.core.multitarget.tracker import Tracker
from fleettrack.core.multitarget.types import Scan, Track, TrackStatus
from fleettrack.core.types import FloatArray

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


class FusedTracker:
    """A follower's tracker and its side of the fusion of tracks (see the module)."""

    def __init__(self, tracker: Tracker, fusion_node: TrackFusion):
        self.tracker = tracker
        self.fusion = fusion_node

    @property
    def uav(self) -> int:
        return self.fusion.uav

    def begin(self, t_s: float, scan: Scan | None) -> TrackSetMessage:
        """The step's first message; `scan` None: no scan this step (LOC)."""
        tr = self.tracker
        tr.predict_to(t_s)
        priors = {int(i): (tr.x[k].copy(), tr.P[k].copy()) for k, i in enumerate(tr.ids)}
        tr.step([] if scan is None else [scan])
        local = []
        for track in tr.tracks(tentative=True):
            prior = priors.get(track.track_id)
            if prior is None:  # born on a detection this step: the detection itself
                det: tuple[FloatArray, FloatArray] | None = (track.x[:2], track.P[:2, :2])
            else:
                det = used_detection(prior, (track.x, track.P))
            local.append(LocalTrack(track, prior, det))
        return self.fusion.begin(t_s, local, scanned=scan is not None)

    def combine(self, stage: int, messages: Sequence[TrackSetMessage]) -> TrackSetMessage:
        return self.fusion.combine(stage, messages)

    def final(self) -> tuple[Track, ...]:
        """The fused confirmed tracks, fed back into the tracker."""
        out = []
        for f in self.fusion.final_tracks():
            t = f.track
            if t.status != TrackStatus.CONFIRMED:
                continue
            if f.detected:
                self.tracker.adopt(t.track_id if f.local_id is None else f.local_id, t.x, t.P)
            elif f.local_id is not None and any(self.tracker.ids == f.local_id):
                self.tracker.set_state(f.local_id, t.x, t.P)
            else:
                continue  # a neighbour's track no one detected this step: not taken on
            out.append(t)
        return tuple(out)


def fleet_tracking_step(nodes: dict[int, FusedTracker], t_s: float,
                        scans: dict[int, Scan | None], rounds: int,
                        delivered: object = None) -> dict[int, tuple[Track, ...]]:
    """Every follower's step, rounds in lockstep (the Monte Carlo's driver).
    `delivered(sender, receiver, stage) -> bool`: whether a message arrives (None: all)."""
    if rounds < 1:
        raise ValueError(f"track fusion needs >= 1 round, got {rounds}")
    ok = delivered if callable(delivered) else (lambda s, r, k: True)
    msgs = {u: node.begin(t_s, scans.get(u)) for u, node in nodes.items()}
    for stage in range(1, rounds + 1):
        msgs = {u: node.combine(stage, [msgs[j] for j in node.fusion.weight_of
                                        if j in msgs and ok(j, u, stage)])
                for u, node in nodes.items()}
    return {u: node.final() for u, node in nodes.items()}
