"""Gating: each track's predicted position against each detection of a scan. Pure.

The observation is the position (`models.position_H`), so the innovation of track i and
detection j is r_ij = z_j - x_i[:2] with covariance S_i = P_i[:2, :2] + R; the gate keeps
the pairs whose squared Mahalanobis distance d2_ij = r_ij' S_i^-1 r_ij lies below the
chi-square quantile of 2 degrees of freedom at the gate probability P_G, which has the
closed form -2 ln(1 - P_G).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fleettrack.core.types import FloatArray

BoolArray = NDArray[np.bool_]


def gate_threshold(p_gate: float) -> float:
    """The chi-square (2 dof) quantile at `p_gate`: d2 below it is inside the gate."""
    if not 0.0 < p_gate < 1.0:
        raise ValueError(f"the gate probability must lie in (0, 1), got {p_gate}")
    return -2.0 * math.log1p(-p_gate)


@dataclass(frozen=True, slots=True, eq=False)
class Gating:
    """n tracks against m detections: innovations r (n, m, 2), their covariances S
    (n, 2, 2) and inverses, d2 (n, m), the gate mask (n, m) and the Gaussian
    log-likelihood log N(r; 0, S) (n, m)."""

    r: FloatArray
    S: FloatArray
    S_inv: FloatArray
    d2: FloatArray
    gated: BoolArray
    log_likelihood: FloatArray


def gate(x: FloatArray, P: FloatArray, z: FloatArray, R: FloatArray, threshold: float
         ) -> Gating:
    """Gate n predicted states x (n, 4) with covariances P (n, 4, 4) against detections
    z (m, 2) of noise R (2, 2), squared distance below `threshold`."""
    S = P[:, :2, :2] + R
    a, b, c, d = S[:, 0, 0], S[:, 0, 1], S[:, 1, 0], S[:, 1, 1]
    det = a * d - b * c
    # S^-1 in closed form (2 x 2, one per track)
    i00, i01, i10, i11 = d / det, -b / det, -c / det, a / det
    S_inv = np.empty_like(S)
    S_inv[:, 0, 0], S_inv[:, 0, 1], S_inv[:, 1, 0], S_inv[:, 1, 1] = i00, i01, i10, i11
    r = z[None, :, :] - x[:, None, :2]
    d2 = _d2(i00, i01 + i10, i11, r)
    # log N(r; 0, S) = -d2 / 2 - ln(2 pi) - ln(det S) / 2
    log_likelihood = -0.5 * d2 - math.log(2.0 * math.pi) - 0.5 * np.log(det)[:, None]
    return Gating(r, S, S_inv, d2, d2 < threshold, log_likelihood)


def gated_rows(x: FloatArray, P: FloatArray, z: FloatArray, R: FloatArray, threshold: float
               ) -> int:
    """How many of the n tracks have a detection inside their gate (`gate`'s
    `gated.any(axis=1)`, counted, with the same arithmetic and nothing else)."""
    S = P[:, :2, :2] + R
    a, b, c, d = S[:, 0, 0], S[:, 0, 1], S[:, 1, 0], S[:, 1, 1]
    det = a * d - b * c
    r = z[None, :, :] - x[:, None, :2]
    d2 = _d2(d / det, -b / det + -c / det, a / det, r)
    return int(np.count_nonzero((d2 < threshold).any(axis=1)))


def _d2(i00: FloatArray, i_cross: FloatArray, i11: FloatArray, r: FloatArray) -> FloatArray:
    """d2 = r' S^-1 r for (n, m) pairs at once, S^-1 given by its entries per track
    (`i_cross` the sum of the two off-diagonal ones)."""
    r0, r1 = r[..., 0], r[..., 1]
    d2: FloatArray = (i00[:, None] * r0 * r0 + i_cross[:, None] * r0 * r1
                      + i11[:, None] * r1 * r1)
    return d2
