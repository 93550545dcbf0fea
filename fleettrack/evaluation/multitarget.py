"""Multi-target distances between a set of truths and a set of estimates: GOSPA and OSPA.

Pure numpy and scipy. A set is an (n, d) array of positions, one row per object
(n = 0 is the empty set; an array of size 0 of any shape is read as empty). The base
distance is Euclidean, d(x, y) = ||x - y||, cut at c:

    d_c(x, y) = min(d(x, y), c)

**GOSPA** (Rahmathullah, García-Fernández, Svensson, "Generalized optimal sub-pattern
assignment metric", FUSION 2017), with alpha = 2, for truths X (|X| = m) and estimates
Y (|Y| = n):

    GOSPA(X, Y) = [ min_gamma  sum_{(i, j) in gamma} d(x_i, y_j)^p
                               + c^p / 2 * (m + n - 2 |gamma|) ]^(1/p)

over the partial assignments gamma of X to Y whose pairs are closer than c. With
alpha = 2 it equals the optimal complete assignment of the smaller set into the larger
under d_c^p, plus c^p / 2 for every object left over: a pair at c or beyond costs c^p
either way, the same as one missed truth (c^p / 2) and one false estimate (c^p / 2).
So one rectangular `scipy.optimize.linear_sum_assignment` on d_c^p gives the optimum,
and the optimal gamma is its pairs closer than c. The sum inside the brackets splits
into three parts, each in units of distance^p (they add up to GOSPA^p):

    localisation = sum_{(i, j) in gamma} d(x_i, y_j)^p
    missed       = c^p / 2 * (m - |gamma|)       truths no estimate is assigned to
    false        = c^p / 2 * (n - |gamma|)       estimates assigned to no truth

Stone Soup's `GOSPAMetric` reports the same parts in the same units
(tests/test_multitarget.py holds the two equal to 1e-9).

**OSPA** (Schuhmacher, Vo, Vo, "A consistent metric for performance evaluation of
multi-object filters", IEEE TSP 2008): for m <= n (else swap the sets; it is symmetric)

    OSPA(X, Y) = [ (1/n) ( min_pi sum_{i=1..m} d_c(x_i, y_pi(i))^p + c^p (n - m) ) ]^(1/p)

with OSPA(empty, empty) = 0 and OSPA = c when exactly one set is empty. Unlike GOSPA it
is normalised by the larger cardinality, so it is a per-object figure bounded by c, and
it does not split into missed and false parts.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from fleettrack.core.types import FloatArray

IntArray = NDArray[np.int64]
"""1-D row indices into a set."""


@dataclass(frozen=True, eq=False)
class GOSPA:
    """One GOSPA evaluation (alpha = 2). The parts are in distance^p and add up to
    `distance ** p`; `truth_index[k]` and `estimate_index[k]` are the k-th assigned pair
    (closer than c), rows of the sets as given. (No `==`: it holds arrays; compare
    the fields.)"""

    distance: float
    localisation: float
    missed: float
    false: float
    n_missed: int
    n_false: int
    truth_index: IntArray
    estimate_index: IntArray

    @property
    def n_assigned(self) -> int:
        return int(self.truth_index.shape[0])


def _as_set(points: ArrayLike, name: str) -> FloatArray:
    """An (n, d) float array; size 0 in any shape is the empty set, (0, 0)."""
    a = np.asarray(points, dtype=np.float64)
    if a.size == 0:
        return np.zeros((0, a.shape[-1] if a.ndim == 2 else 0))
    if a.ndim != 2:
        raise ValueError(f"{name}: a set of positions is an (n, d) array, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: positions must be finite")
    return a


def _check(c: float, p: float) -> None:
    if not (math.isfinite(c) and c > 0):
        raise ValueError(f"c (the cut-off distance) must be > 0 and finite, got {c}")
    if not (math.isfinite(p) and p >= 1):
        raise ValueError(f"p (the order) must be >= 1 and finite, got {p}")


def _pair_costs(X: FloatArray, Y: FloatArray, c: float, p: float) -> tuple[FloatArray, FloatArray]:
    """The Euclidean distances D (m, n) and the cut costs d_c^p = min(D, c)^p."""
    if X.shape[1] != Y.shape[1]:
        raise ValueError(f"the sets' positions differ in dimension: {X.shape[1]} vs {Y.shape[1]}")
    diff = X[:, None, :] - Y[None, :, :]
    D = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    return D, np.minimum(D, c) ** p


def gospa(truths: ArrayLike, estimates: ArrayLike, c: float, p: float = 2.0) -> GOSPA:
    """GOSPA with alpha = 2 between `truths` (m, d) and `estimates` (n, d), cut-off `c`
    (metres, > 0) and order `p` (>= 1); either set may be empty."""
    _check(c, p)
    X, Y = _as_set(truths, "truths"), _as_set(estimates, "estimates")
    m, n = X.shape[0], Y.shape[0]
    half = c**p / 2.0
    none = np.zeros(0, dtype=np.int64)
    if m == 0 or n == 0:
        total = half * (m + n)
        return GOSPA(total ** (1.0 / p), 0.0, half * m, half * n, m, n, none, none)
    D, cost = _pair_costs(X, Y, c, p)
    rows, cols = linear_sum_assignment(cost)
    # A pair at c or beyond is one missed truth and one false estimate (same cost, c^p).
    d = D[rows, cols]
    close = d < c
    rows, cols = rows[close].astype(np.int64), cols[close].astype(np.int64)
    k = int(rows.shape[0])
    localisation = float(np.sum(d[close] ** p))
    missed, false = half * (m - k), half * (n - k)
    total = localisation + missed + false
    return GOSPA(total ** (1.0 / p), localisation, missed, false, m - k, n - k, rows, cols)


def ospa(truths: ArrayLike, estimates: ArrayLike, c: float, p: float = 2.0) -> float:
    """OSPA between `truths` (m, d) and `estimates` (n, d), cut-off `c` (> 0) and order
    `p` (>= 1); 0 for two empty sets, c when exactly one is empty."""
    _check(c, p)
    X, Y = _as_set(truths, "truths"), _as_set(estimates, "estimates")
    m, n = X.shape[0], Y.shape[0]
    if m == 0 and n == 0:
        return 0.0
    if m == 0 or n == 0:
        return float(c)
    _, cost = _pair_costs(X, Y, c, p)
    rows, cols = linear_sum_assignment(cost)
    big = max(m, n)
    # (1/n) (sum of the m assigned d_c^p + c^p for each of the n - m left over), m <= n
    total = (float(np.sum(cost[rows, cols])) + c**p * (big - min(m, n))) / big
    return float(total ** (1.0 / p))


@dataclass(frozen=True, eq=False)
class GOSPASeries:
    """GOSPA at each of T steps: parallel (T,) arrays, the parts in distance^p as in
    `GOSPA`."""

    distance: FloatArray
    localisation: FloatArray
    missed: FloatArray
    false: FloatArray
    n_missed: IntArray
    n_false: IntArray

    def rms(self) -> float:
        """sqrt(mean_t GOSPA_t^2), the figure of García-Fernández's papers (and of the
        issue's goals) over the steps given."""
        return float(np.sqrt(np.mean(self.distance**2))) if self.distance.size else 0.0


def gospa_series(truths: Sequence[ArrayLike], estimates: Sequence[ArrayLike], c: float,
                 p: float = 2.0) -> GOSPASeries:
    """`gospa` at each step: truths[t] against estimates[t], as many steps on each side."""
    if len(truths) != len(estimates):
        raise ValueError(f"steps differ: {len(truths)} of truths, {len(estimates)} of estimates")
    steps = [gospa(X, Y, c, p) for X, Y in zip(truths, estimates, strict=True)]

    def column(name: str, dtype: type) -> NDArray[Any]:
        return np.array([getattr(g, name) for g in steps], dtype=dtype)

    return GOSPASeries(column("distance", np.float64), column("localisation", np.float64),
                       column("missed", np.float64), column("false", np.float64),
                       column("n_missed", np.int64), column("n_false", np.int64))
