"""Which fused tracks the formation follows: the target(s) a scenario names, by the tracks
the fleet associates with them (the fleet knows no truth ids).

A named target is known by where and when it starts, and when it ends. Once a confirmed
track exists at or after its birth, the one nearest that start is picked and its fleet id
kept while it stays confirmed; on its loss, the confirmed track nearest where the kept one
was predicted to be is picked. A target past its end is followed no more. Several named
targets (a group) take distinct tracks, the earlier named first; the centre is the mean of
their tracks' positions. Pure: time is an argument.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fleettrack.core.multitarget.types import Track, TrackStatus


@dataclass(frozen=True, slots=True)
class NamedTarget:
    """A target the scenario names: its birth time and its position then (ENU m), and
    when it ends."""

    birth_s: float
    start_m: tuple[float, float]
    death_s: float = math.inf


class TrackFollow:
    def __init__(self, targets: Sequence[NamedTarget]):
        if not targets:
            raise ValueError("TrackFollow needs at least one named target")
        self.targets = tuple(targets)
        self.held: list[int | None] = [None] * len(self.targets)
        self._last: list[Track | None] = [None] * len(self.targets)
        self.reacquired = 0

    def _reference(self, i: int, t_s: float) -> tuple[float, float]:
        last = self._last[i]
        if last is None:
            return self.targets[i].start_m
        dt = t_s - last.t_s  # the CV layout: [east, north, v_east, v_north]
        return float(last.x[0] + last.x[2] * dt), float(last.x[1] + last.x[3] * dt)

    def update(self, t_s: float, tracks: Sequence[Track]) -> tuple[float, float] | None:
        """The formation's centre from the step's fused tracks (None: none followed yet)."""
        confirmed = {tr.track_id: tr for tr in tracks if tr.status is TrackStatus.CONFIRMED}
        # the kept ones first: they hold their ids
        taken = {h for h in self.held if h is not None and h in confirmed}
        for i, target in enumerate(self.targets):
            if t_s >= target.death_s:
                self.held[i] = None
                continue
            h = self.held[i]
            if h is not None and h in confirmed:
                self._last[i] = confirmed[h]
                continue
            if t_s < target.birth_s:
                continue
            free = [tr for tid, tr in confirmed.items() if tid not in taken]
            if not free:
                continue
            ref = np.asarray(self._reference(i, t_s))
            best = min(free, key=lambda tr: float(np.sum((tr.position - ref) ** 2)))
            if self._last[i] is not None:
                self.reacquired += 1
            self.held[i], self._last[i] = best.track_id, best
            taken.add(best.track_id)
        got = [self._last[i] for i, h in enumerate(self.held)
               if h is not None and h in confirmed]
        if not got:
            return None
        centre = np.mean([tr.position for tr in got if tr is not None], axis=0)
        return float(centre[0]), float(centre[1])
