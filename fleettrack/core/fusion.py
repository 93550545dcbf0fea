"""The fusion rules' math (the rules themselves, one per module, are in `core.rules`).

Information-weighted consensus (ICF, Kamal, Farrell & Roy-Chowdhury 2013):
each follower forms its information contribution from its prior (weighted
1/N) and its own observation, then runs a few consensus iterations with its
neighbours, then scales by N. A follower without observations (LOC) still
receives its neighbours' information and keeps tracking.

Covariance intersection (CI): a convex combination of information matrices,
consistent for any (unknown) cross-correlation; more conservative.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, cast

import numpy as np

from fleettrack.core.types import (
    Contribution,
    Estimate,
    FloatArray,
    symmetric_index,
    upper_triangle,
)

_umath_linalg: Any
try:  # the kernel np.linalg.inv runs after its checks (a third of its cost on a 4x4)
    from numpy.linalg import _umath_linalg
except ImportError:  # pragma: no cover - a numpy without it: the public function
    _umath_linalg = None


def symmetrize(P: FloatArray) -> FloatArray:
    return 0.5 * (P + P.T)


def inverse(A: FloatArray) -> FloatArray:
    """np.linalg.inv(A) of a float matrix, bit for bit (the same LAPACK kernel), without
    the checks around it, which cost twice the inversion of a 4x4 (a follower inverts
    two a step). A singular or non-finite A goes the public way: LinAlgError."""
    if _umath_linalg is not None and A.dtype == np.float64 and A.ndim == 2:
        try:
            out = cast(FloatArray, _umath_linalg.inv(A, signature="d->d"))
        except RuntimeWarning:  # singular, with warnings raised as errors
            return cast(FloatArray, np.linalg.inv(A))
        if math.isfinite(sum(out.ravel().tolist())):
            return out
    return cast(FloatArray, np.linalg.inv(A))


def to_information(x: FloatArray, P: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(x, P) -> (v, V) with V = P^-1, v = V x."""
    V = symmetrize(inverse(P))
    return V @ x, V


def from_information(v: FloatArray, V: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(v, V) -> (x, P) with P = V^-1, x = P v."""
    P = symmetrize(inverse(V))
    return P @ v, P


def pack_information(v: FloatArray, V: FloatArray) -> tuple[float, ...]:
    """(v, V) -> v, then V's upper triangle row by row (`Contribution.values`)."""
    return (*v.tolist(), *V[upper_triangle(v.shape[0])].tolist())


def unpack_information(values: Sequence[float], n: int) -> tuple[FloatArray, FloatArray]:
    """`pack_information` undone: (v, V) with V symmetric."""
    a = np.array(values)
    return a[:n], a[n:][symmetric_index(n)]


def contribution_values(message: Estimate | Contribution) -> tuple[float, ...]:
    """A neighbour's round message as packed information, whatever form it came in
    (a Contribution; an Estimate in information form; or, from a peer that sends
    covariances, an Estimate of x and P)."""
    if isinstance(message, Contribution):
        return message.values
    if message.information:
        return pack_information(message.x, message.P)
    return pack_information(*to_information(message.x, message.P))


OBSERVATION_INFO_RTOL = 1e-6
"""Observation information below this fraction of the message's own counts as none."""


def observation_of(message: Estimate | Contribution, prior_x: FloatArray, prior_P: FloatArray,
                   weight_n: float) -> tuple[FloatArray, FloatArray] | None:
    """The position observation (z, R) a neighbour fused into its first-round message,
    recovered from the message and the neighbour's prior (its last final estimate,
    predicted to now: every follower's prior is exactly that).

    A first-round message is, in information form, the prior's information scaled by
    1 / weight_n (ICF: 1/N; CI: 1) plus the observation's, H'R^-1 H and H'R^-1 z, so
    the difference of the two is the observation. None when the neighbour fused none
    (no observation, or its sensor isolated).
    """
    n = prior_x.shape[0]
    v, V = unpack_information(contribution_values(message), n)
    Vp = symmetrize(inverse(weight_n * prior_P))
    dV = V[:2, :2] - Vp[:2, :2]
    floor = OBSERVATION_INFO_RTOL * (abs(V[0, 0]) + abs(V[1, 1]))
    if not (dV[0, 0] > floor and dV[1, 1] > floor):
        return None
    dv = v[:2] - (Vp @ prior_x)[:2]
    R = symmetrize(inverse(dV))
    return R @ dv, R


def consensus_packed(
    own: Sequence[float],
    neighbours: Sequence[Sequence[float]],
    epsilon: float,
) -> tuple[float, ...]:
    """`consensus_iteration` on packed information (`pack_information`): the same step,
    a += eps * sum_j (a_j - a), entry by entry and in the same order of operations, so
    the result is the packing of `consensus_iteration`'s to the last bit. `epsilon` is
    the one weight every link of this follower carries (`Graph.uniform_weight`; 1/3 on
    the ring)."""
    if not neighbours:
        return tuple(own)
    k = len(neighbours)
    sums = map(sum, zip(*neighbours, strict=True))
    return tuple([a + epsilon * (s - k * a) for a, s in zip(own, sums, strict=True)])


def consensus_weighted(
    own: Sequence[float],
    neighbours: Sequence[Sequence[float]],
    weights: Sequence[float],
) -> tuple[float, ...]:
    """One consensus step with a weight per link: a += sum_j w_j (a_j - a), for a
    follower whose links carry different weights (`Graph.neighbour_weights`)."""
    out = list(own)
    for w, values in zip(weights, neighbours, strict=True):
        out = [a + w * (b - a0) for a, a0, b in zip(out, own, values, strict=True)]
    return tuple(out)


def consensus_iteration(
    v: FloatArray,
    V: FloatArray,
    neighbours: Sequence[tuple[FloatArray, FloatArray]],
    epsilon: float,
) -> tuple[FloatArray, FloatArray]:
    """One average-consensus step: a_i += eps * sum_j (a_j - a_i) for a in (v, V)."""
    if not neighbours:
        return v, V
    k = len(neighbours)
    sv = sum((vj for vj, _ in neighbours[1:]), neighbours[0][0])
    sV = sum((Vj for _, Vj in neighbours[1:]), neighbours[0][1])
    return v + epsilon * (sv - k * v), V + epsilon * (sV - k * V)


def covariance_intersection(
    estimates: Sequence[tuple[FloatArray, FloatArray]], position_dims: int = 2
) -> tuple[FloatArray, FloatArray]:
    """Fast CI: P^-1 = sum w_k P_k^-1, x = P sum w_k P_k^-1 x_k, w_k ∝ 1/tr(P_k pos).

    The weights sum to one, so the result is consistent whatever the
    correlation between the inputs (Niehsen's closed-form weights).
    """
    inv_tr = np.array([1.0 / np.trace(P[:position_dims, :position_dims]) for _, P in estimates])
    w = inv_tr / inv_tr.sum()
    n = estimates[0][0].shape[0]
    V = np.zeros((n, n))
    v = np.zeros(n)
    for wk, (xk, Pk) in zip(w, estimates, strict=True):
        Vk = np.linalg.inv(Pk)
        V += wk * Vk
        v += wk * (Vk @ xk)
    return from_information(v, V)
