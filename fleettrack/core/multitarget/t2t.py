"""Track-to-track association between two followers whose track sets differ. Pure.

Two estimates a = (x_a, P_a) and b = (x_b, P_b) of one target differ by an error whose
covariance is P_a + P_b - P_ab - P_ab'. The cross-covariance P_ab is unknown (the two
trackers share process noise and, after fusion, information); it is positive for
estimates that share information, so P_a + P_b bounds the difference's covariance from
above and the gate built on it errs on the side of matching. The gate is the
chi-square quantile of the squared Mahalanobis distance of the position difference:

    d2(a, b) = (p_a - p_b)' (P_a,pos + P_b,pos)^-1 (p_a - p_b)  <=  chi2_2(1 - alpha)

Among the pairs inside the gate, one optimal assignment (scipy's
`linear_sum_assignment` on d2, the pairs outside the gate costing more than any
assignment inside it) matches each track of a to at most one of b, minimising the sum
of d2 over the matched pairs. A track left without a partner stays as it is.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from fleettrack.core.chi2 import chi2
from fleettrack.core.types import FloatArray

POSITION_DIMS = 2
DEFAULT_GATE_ALPHA = 1e-3
"""The probability that two estimates of one target fall outside the gate."""

StateCov = tuple[FloatArray, FloatArray]
"""(x, P): a track's state and covariance, in the motion model's layout."""


def gate_threshold(alpha: float = DEFAULT_GATE_ALPHA, dims: int = POSITION_DIMS) -> float:
    """The chi-square quantile a pair's d2 must not exceed (`dims` degrees of freedom)."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"the track-to-track gate's alpha must be in (0, 1), got {alpha}")
    return float(chi2.ppf(1.0 - alpha, dims))


def distances(a: Sequence[StateCov], b: Sequence[StateCov],
              dims: int = POSITION_DIMS, floor_m2: float = 0.0) -> FloatArray:
    """The (len(a), len(b)) matrix of d2 on the first `dims` state entries; `floor_m2`
    is added to the two position variances of every pair's S (see `associate`)."""
    if not a or not b:
        return np.zeros((len(a), len(b)))
    pa = np.array([x[:dims] for x, _ in a])
    pb = np.array([x[:dims] for x, _ in b])
    Ca = np.array([P[:dims, :dims] for _, P in a])
    Cb = np.array([P[:dims, :dims] for _, P in b])
    r = pa[:, None, :] - pb[None, :, :]                  # (m, n, dims)
    S = Ca[:, None, :, :] + Cb[None, :, :, :]            # (m, n, dims, dims)
    if floor_m2 > 0.0:
        S[..., [0, 1], [0, 1]] += floor_m2
    y = np.linalg.solve(S, r[..., None])[..., 0]         # S^-1 r
    d2: FloatArray = np.einsum("mnd,mnd->mn", r, y)
    return d2


@dataclass(frozen=True, slots=True)
class Association:
    """`pairs` (i, j): a's track i is b's track j; the rest of each set is unmatched."""

    pairs: tuple[tuple[int, int], ...]
    unmatched_a: tuple[int, ...]
    unmatched_b: tuple[int, ...]


def associate(a: Sequence[StateCov], b: Sequence[StateCov], gate: float,
              dims: int = POSITION_DIMS, floor_m2: float = 0.0) -> Association:
    """The optimal one-to-one matching of a's tracks to b's within the gate (`gate`:
    `gate_threshold`'s value). `floor_m2` (m^2) widens the difference's position
    variance: fused estimates that claim more than they hold (consensus stopped short
    of its average) still meet the other estimates of their target."""
    d2 = distances(a, b, dims, floor_m2)
    inside = d2 <= gate
    pairs: list[tuple[int, int]] = []
    if inside.any():
        # Outside the gate costs more than every gated pair together, so the optimum
        # takes the most gated pairs first, then the least total d2 among them.
        big = 1.0 + float(d2[inside].sum()) * 2.0
        cost = np.where(inside, d2, big)
        rows, cols = linear_sum_assignment(cost)
        pairs = [(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if inside[i, j]]
    matched_a = {i for i, _ in pairs}
    matched_b = {j for _, j in pairs}
    return Association(
        pairs=tuple(pairs),
        unmatched_a=tuple(i for i in range(len(a)) if i not in matched_a),
        unmatched_b=tuple(j for j in range(len(b)) if j not in matched_b),
    )
