"""Track ids against the truth: id switches (SIAP-style) and the fleet's agreement on ids.

Each step, truths and estimates are paired by the GOSPA assignment (`multitarget.gospa`,
pairs closer than c). A truth's *id switch* is a step at which it is paired with an
estimate whose id differs from the id it was last paired with (SIAP's track-id changes,
counted per truth, as the basis of its R figure). The fleet *agrees* on a truth at a step
when every follower pairs it with an estimate and all those estimates carry one id.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from fleettrack.evaluation.multitarget import gospa


@dataclass(frozen=True, slots=True)
class Labelled:
    """One step's set: positions (n, d) and their ids (n,)."""

    positions: ArrayLike
    ids: Sequence[int]


def _pairs(truth: Labelled, est: Labelled, c: float) -> dict[int, int]:
    """truth id -> estimate id, for the step's GOSPA pairs."""
    X = np.asarray(truth.positions, dtype=float).reshape(-1, 2)
    Y = np.asarray(est.positions, dtype=float).reshape(-1, 2)
    g = gospa(X, Y, c)
    return {int(truth.ids[i]): int(est.ids[j])
            for i, j in zip(g.truth_index, g.estimate_index, strict=True)}


def id_switches(truths: Sequence[Labelled], estimates: Sequence[Labelled], c: float) -> int:
    """The id switches of one follower's estimates over the steps (see the module)."""
    if len(truths) != len(estimates):
        raise ValueError(f"steps differ: {len(truths)} of truths, {len(estimates)} of "
                         f"estimates")
    last: dict[int, int] = {}
    switches = 0
    for truth, est in zip(truths, estimates, strict=True):
        for tid, eid in _pairs(truth, est, c).items():
            if tid in last and last[tid] != eid:
                switches += 1
            last[tid] = eid
    return switches


def id_agreement(truths: Sequence[Labelled], fleet: Sequence[Sequence[Labelled]],
                 c: float) -> float:
    """The fraction of (step, truth) that every follower tracks under one id, among
    those every follower tracks (1.0 when there are none)."""
    tracked = agreed = 0
    for t, truth in enumerate(truths):
        per = [_pairs(truth, follower[t], c) for follower in fleet]
        for tid in (int(i) for i in truth.ids):
            ids = [p.get(tid) for p in per]
            if all(i is not None for i in ids):
                tracked += 1
                agreed += len(set(ids)) == 1
    return agreed / tracked if tracked else 1.0
