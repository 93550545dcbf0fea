"""The number encoding (`core.encoding`) in the batch engine: a stage's messages, as
arrays of shape (entry, axis, run, follower), rounded as the wire rounds them and
inflated as their receivers inflate them, per axis (`algebra`).

The per-follower core does the same on each message (`core.encoding.through`). A
message's block exponent spans both axes (its group is the whole message), and a
quantized matrix entry's half step counts n = axes x order times in each row's
Gershgorin sum, as the full n x n matrix's row has n entries (the cross-axis ones, zero
here, among them).
"""

from __future__ import annotations

import numpy as np

from fleettrack.core.encoding import Encoding, round_matrix, round_vector
from fleettrack.evaluation import algebra as al

_GROUP = (0, 1)  # a message's entries: (entry, axis) of (entry, axis, run, follower)


def _row_sums(half: np.ndarray, o: int, n_full: int, encoding: Encoding) -> list[np.ndarray]:
    """Each diagonal entry's Gershgorin sum r_i (`core.encoding.gershgorin`) per axis."""
    if encoding == "quantized":
        return [half[0] * n_full] * o
    if o == 1:
        return [half[0]]
    return [half[0] + half[1], half[1] + half[2]]


def _rounded(ops: al.AxisOps, x: np.ndarray, m: np.ndarray, encoding: Encoding
             ) -> tuple[al.Vec, al.Sym, al.Vec, list[np.ndarray]]:
    o = ops.order
    xr, hx = round_vector(x, encoding, _GROUP)
    mr, hm = round_matrix(m, encoding, _GROUP)
    var_x = tuple(h * h / 3.0 for h in hx)  # (2 h)^2 / 12
    return tuple(xr), tuple(mr), var_x, _row_sums(hm, o, o * x.shape[1], encoding)


def through_information(ops: al.AxisOps, msg: np.ndarray, encoding: Encoding) -> np.ndarray:
    """Information-form messages (v, V) stacked (o + len(V), A, R, N), after the wire."""
    if encoding == "float64":
        return msg
    o = ops.order
    v, V = tuple(msg[:o]), tuple(msg[o:])
    x = np.stack(ops.matvec(ops.inv(V), v))
    xr, Vr, var_x, r = _rounded(ops, x, msg[o:], encoding)
    Yc = list(Vr)
    Yc[0] = Yc[0] - r[0]
    if o == 2:
        Yc[2] = Yc[2] - r[1]
    Pc = list(ops.inv(tuple(Yc)))
    Pc[0] = Pc[0] + var_x[0]
    if o == 2:
        Pc[2] = Pc[2] + var_x[1]
    Y = ops.inv(tuple(Pc))
    return np.stack(ops.matvec(Y, xr) + Y)


def through_covariance(ops: al.AxisOps, x: al.Vec, P: al.Sym, encoding: Encoding
                       ) -> tuple[al.Vec, al.Sym]:
    """Covariance-form messages (x, P) after the wire."""
    if encoding == "float64":
        return x, P
    o = ops.order
    xr, Pr, var_x, r = _rounded(ops, np.stack(x), np.stack(P), encoding)
    Pi = list(Pr)
    Pi[0] = Pi[0] + r[0] + var_x[0]
    if o == 2:
        Pi[2] = Pi[2] + r[1] + var_x[1]
    return xr, tuple(Pi)


def finals_heard(ops: al.AxisOps, x: al.Vec, P: al.Sym, encoding: Encoding) -> np.ndarray:
    """The finals (x, P) stacked (o + len(P), A, R, N) as the neighbours read them."""
    hx, hP = through_covariance(ops, x, P, encoding)
    return np.stack(hx + hP)
