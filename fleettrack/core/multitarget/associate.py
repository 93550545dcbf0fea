"""Data association: which detection of a scan belongs to which track. Pure.

An associator turns one scan's gating (`gating.Gating`) into association weights
beta (n, m): beta_ij is the probability that detection j is track i's, and
1 - sum_j beta_ij that track i was not detected. The tracker applies one update to
every kind of weights (`tracker.Tracker`): one-hot rows are a Kalman update with the
chosen detection, spread rows the probabilistic data association update. So a new
associator is one class with `associate`, registered in `ASSOCIATORS`.

- `GNN`, global nearest neighbour: the assignment of detections to tracks, each at most
  once and only inside a gate, of the least total cost -ln N(r; 0, S) (scipy's
  `linear_sum_assignment`), one-hot weights.
- `JPDA`, joint probabilistic data association over clusters of tracks that share gated
  detections: exact enumeration of the cluster's joint events while their count (bounded
  by the product over its tracks of gated detections + 1) is at most `max_hypotheses`;
  beyond, Fitzgerald's cheap JPDA for that cluster (beta_ij = G_ij / (T_i + M_j - G_ij +
  B), G the likelihood ratios, T_i and M_j their row and column sums, B the miss weight).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from fleettrack.core.multitarget.gating import BoolArray, Gating
from fleettrack.core.types import FloatArray

FORBIDDEN_COST = 1e12
"""The assignment cost of a pair outside the gate (never chosen over a gated one)."""
MIN_CLUTTER_DENSITY = 1e-12
"""Clutter density (per m^2) used where a sensor reports none: the likelihood ratios
stay finite."""


@dataclass(frozen=True, slots=True, eq=False)
class Association:
    """Weights beta (n, m) of one scan, rows summing to at most 1, and which detections
    the tracks claim (m,): an unclaimed detection may start a new track."""

    beta: FloatArray
    claimed: BoolArray


class Associator(Protocol):
    """What the tracker asks of an association rule."""

    def associate(self, g: Gating, p_detect: float, p_gate: float,
                  clutter_density: float) -> Association: ...


def _log_ratios(g: Gating, p_detect: float, p_gate: float, clutter_density: float
                ) -> tuple[FloatArray, float]:
    """ln(p_D N(r; 0, S) / kappa) per pair and ln(1 - p_D P_G), the miss."""
    kappa = max(clutter_density, MIN_CLUTTER_DENSITY)
    miss = math.log(max(1.0 - p_detect * p_gate, 1e-300))
    return g.log_likelihood + math.log(p_detect) - math.log(kappa), miss


@dataclass(frozen=True, slots=True)
class GNN:
    """Global nearest neighbour: the least-cost one-to-one assignment inside the gates."""

    def associate(self, g: Gating, p_detect: float, p_gate: float,
                  clutter_density: float) -> Association:
        from scipy.optimize import linear_sum_assignment

        gated = g.gated
        in_row, in_col = np.asarray(gated.any(axis=1)), np.asarray(gated.any(axis=0))
        pairs = np.count_nonzero(gated)
        if pairs == np.count_nonzero(in_row) == np.count_nonzero(in_col):
            # no two gated pairs share a track or a detection: every assignment but the
            # one of all of them holds a pair outside the gate, so that one is the least
            return Association(gated.astype(float), in_col)
        n, m = g.d2.shape
        beta = np.zeros((n, m))
        claimed = np.zeros(m, dtype=bool)
        rows = in_row.nonzero()[0]
        cols = in_col.nonzero()[0]
        if rows.size == 0:
            return Association(beta, claimed)
        sub = g.gated[rows][:, cols]
        cost = np.where(sub, -g.log_likelihood[rows][:, cols], FORBIDDEN_COST)
        a, b = linear_sum_assignment(cost)
        ok = sub[a, b]
        beta[rows[a[ok]], cols[b[ok]]] = 1.0
        claimed[cols[b[ok]]] = True
        return Association(beta, claimed)


DEFAULT_MAX_HYPOTHESES = 4096
"""The most joint events JPDA enumerates in one cluster before it approximates."""


@dataclass(frozen=True, slots=True)
class JPDA:
    """Joint probabilistic data association: exact per cluster up to `max_hypotheses`
    joint events, Fitzgerald's cheap JPDA beyond."""

    max_hypotheses: int = DEFAULT_MAX_HYPOTHESES

    def __post_init__(self) -> None:
        if self.max_hypotheses < 1:
            raise ValueError(f"max_hypotheses must be >= 1, got {self.max_hypotheses}")

    def associate(self, g: Gating, p_detect: float, p_gate: float,
                  clutter_density: float) -> Association:
        n, m = g.d2.shape
        beta = np.zeros((n, m))
        claimed: BoolArray = np.asarray(g.gated.any(axis=0))
        if n == 0 or not claimed.any():
            return Association(beta, claimed)
        log_g, log_miss = _log_ratios(g, p_detect, p_gate, clutter_density)
        for tracks, dets in clusters(g.gated):
            L = log_g[np.ix_(tracks, dets)]
            inside = g.gated[np.ix_(tracks, dets)]
            # every joint event holds one entry per track: scaling a track's row (its
            # detections and its miss) by a constant leaves the normalized weights alone
            top = np.maximum(np.where(inside, L, -np.inf).max(axis=1), log_miss)
            G = np.where(inside, np.exp(L - top[:, None]), 0.0)
            B = np.exp(log_miss - top)
            bound = math.prod(int(k) + 1 for k in inside.sum(axis=1))
            if len(tracks) == 1:
                w = G[0] / (G[0].sum() + B[0])
                beta[tracks[0], dets] = w
            elif bound <= self.max_hypotheses:
                beta[np.ix_(tracks, dets)] = _exact(G, B)
            else:  # its column sums mix tracks: one scale for the whole cluster
                s = float(top.max())
                G = np.where(inside, np.exp(L - s), 0.0)
                beta[np.ix_(tracks, dets)] = _cheap(G, np.exp(log_miss - s) * np.ones(len(tracks)))
        return Association(beta, claimed)


def clusters(gated: BoolArray) -> list[tuple[list[int], list[int]]]:
    """The connected components of the gated bipartite graph: (tracks, detections), each
    with at least one gated pair, sorted."""
    n, m = gated.shape
    parent = list(range(n + m))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    ii, jj = np.nonzero(gated)
    for i, j in zip(ii.tolist(), jj.tolist(), strict=True):
        ra, rb = find(i), find(n + j)
        if ra != rb:
            parent[rb] = ra
    groups: dict[int, tuple[list[int], list[int]]] = {}
    for i in sorted(set(ii.tolist())):
        groups.setdefault(find(i), ([], []))[0].append(i)
    for j in sorted(set(jj.tolist())):
        groups.setdefault(find(n + j), ([], []))[1].append(j)
    return list(groups.values())


def _exact(G: FloatArray, B: FloatArray) -> FloatArray:
    """Marginal association weights of a cluster by enumerating every joint event: each
    track takes one of its gated detections (weight G_ij) or none (B_i), no detection
    twice; beta_ij = sum of the events holding (i, j) / sum of all events."""
    k, m = G.shape
    options = [[j for j in range(m) if G[i, j] > 0.0] for i in range(k)]
    marginal = np.zeros((k, m))
    total = 0.0
    chosen = [-1] * k

    def walk(i: int, used: int, w: float) -> None:
        nonlocal total
        if i == k:
            total += w
            for t, j in enumerate(chosen):
                if j >= 0:
                    marginal[t, j] += w
            return
        chosen[i] = -1
        walk(i + 1, used, w * B[i])
        for j in options[i]:
            if not used >> j & 1:
                chosen[i] = j
                walk(i + 1, used | 1 << j, w * G[i, j])
        chosen[i] = -1

    walk(0, 0, 1.0)
    return marginal / total


def _cheap(G: FloatArray, B: FloatArray) -> FloatArray:
    """Fitzgerald's cheap JPDA: beta_ij = G_ij / (T_i + M_j - G_ij + B_i)."""
    T = G.sum(axis=1, keepdims=True)
    M = G.sum(axis=0, keepdims=True)
    beta: FloatArray = G / (T + M - G + B[:, None])
    return beta


ASSOCIATORS: dict[str, Associator] = {"gnn": GNN(), "jpda": JPDA()}
"""The association rules a scenario names (`[targets] tracker`)."""
