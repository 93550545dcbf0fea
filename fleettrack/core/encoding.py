"""The number encoding of the estimates the followers exchange, and the covariance
inflation that keeps a rounded estimate honest. Pure: no wire, no clock.

An estimate message (a round's or a final) holds a state vector and a symmetric matrix
(the covariance P, or in information form the information matrix Y). In an encoding
other than "float64" the message carries the *state* x (an information-form message
sends x = Y^-1 y, and its receiver rebuilds y = Y x from what it got) and the matrix's
upper triangle:

- "float64": doubles, exact (FLEET_ESTIMATE, as without an encoding);
- "float32": every number a float32 (a relative error of at most 2^-24);
- "float16": x and the matrix as float16 times 2^e, one block exponent e for each (a
  relative error of at most 2^-11: x's is 0.25 m at 1 km from the home point);
- "quantized": x as int32 in mm (mm/s) from the home point, the origin of the local
  frame both ends know (0.5 mm), the matrix as int16 times 2^e, one block exponent (an
  error of at most 2^-14 of its largest entry).

The block exponent (one signed byte) scales a group so that its largest magnitude is
below 2^14, which keeps float16 away from overflow (an information vector Y x of a
target 1 km out is ~1e5: no float16 holds it) and int16 within its range.

The receiver inflates what it got so that it claims no more than the sender knew:

- each rounded vector entry carries an error of at most half its step, modelled as
  uniform: variance step^2 / 12 is added to that entry's variance;
- the rounded matrix M~ differs from the sent M by E, |E_ij| <= h_ij (half the step of
  entry ij); by Gershgorin, -diag(r) <= E <= diag(r) with r_i = sum_j h_ij. A
  covariance is made P~ + diag(r) (never smaller than P), an information matrix
  Y~ - diag(r) (never larger than Y).

A float entry that arrives exactly 0 is taken as exact (a value 2^40 below its group's
largest that underflowed is not covered); a quantized matrix entry's error is half its
step whatever it reads, so r_i is n h for a state of n.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from fleettrack.core.types import (
    Contribution,
    Estimate,
    FloatArray,
    symmetric_index,
    upper_triangle,
)

Encoding = Literal["float64", "float32", "float16", "quantized"]
ENCODINGS: tuple[Encoding, ...] = ("float64", "float32", "quantized", "float16")
"""`fusion.encoding`, finest first (and largest first): at equal rounds,
`fusion.budget = "radio"` takes the first that fits."""

ESTIMATE_RULES = ("icf", "ci", "local")
"""The rules whose messages are estimates (FLEET_ESTIMATE), which an encoding applies to."""

QUANTUM_X = 1e-3
"""A quantized state entry's step: 1 mm (position), 1 mm/s (velocity)."""
X_INT_MAX = 2**31 - 1
BLOCK_BITS = 14
"""A block-scaled group's largest magnitude is below 2^BLOCK_BITS steps of its scale."""


def check(encoding: str) -> Encoding:
    for e in ENCODINGS:
        if encoding == e:
            return e
    raise ValueError(f"fusion.encoding: {encoding!r} is not one of {', '.join(ENCODINGS)}")


def candidates(encoding: Encoding) -> tuple[Encoding, ...]:
    """The encodings `fusion.budget = "radio"` may choose when `fusion.encoding` is
    `encoding`: it and the finer ones, finest first (the default, float64: doubles only,
    as without an encoding). A float16 state is off by up to 2^-12 of its distance from
    the home point (0.25 m at 1 km), an error more rounds do not average out: on one
    250 kbit/s channel shared by eight followers, six rounds of float16 track worse than
    five of quantized (docs/measurements/2026-12-24-encoding.md); "quantized" is the
    coarsest worth allowing there."""
    return ENCODINGS[:ENCODINGS.index(encoding) + 1]


def block_scale(values: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
    """2^e per group (reduced over `axes`, kept as size-1 dims): the group's largest
    magnitude divided by it is below 2^BLOCK_BITS (1 for a group of zeros)."""
    top = np.max(np.abs(values), axis=axes, keepdims=True)
    _, e = np.frexp(top)  # top < 2^e
    return np.where(top > 0, np.ldexp(1.0, e - BLOCK_BITS), 1.0)


def _float_half_steps(r: np.ndarray, dtype: type[np.floating], scale: np.ndarray | float
                      ) -> np.ndarray:
    """Half the step of each rounded value `r` (0 where it is exactly 0)."""
    q = (r / scale).astype(dtype)
    return np.where(r != 0, np.spacing(np.abs(q)).astype(np.float64) * scale * 0.5, 0.0)


def vector_half_steps(r: np.ndarray, encoding: Encoding, scale: np.ndarray | float = 1.0
                      ) -> np.ndarray:
    """Half the step of each state entry `r` as it arrived (float16: times its block's
    `scale`)."""
    if encoding == "float64":
        return np.zeros_like(r)
    if encoding == "float32":
        return _float_half_steps(r, np.float32, 1.0)
    if encoding == "float16":
        return _float_half_steps(r, np.float16, scale)
    return np.full_like(r, QUANTUM_X / 2)


def matrix_half_steps(r: np.ndarray, encoding: Encoding, scale: np.ndarray | float = 1.0
                      ) -> np.ndarray:
    """Half the step of each matrix entry `r` as it arrived (float16, quantized: times
    its block's `scale`)."""
    if encoding == "quantized":
        return np.broadcast_to(scale * 0.5, r.shape).copy()
    return vector_half_steps(r, encoding, scale)


def vector_scale(x: np.ndarray, encoding: Encoding, axes: tuple[int, ...]
                 ) -> np.ndarray | float:
    """The state's block scale (float16 only; 1 for the others)."""
    return block_scale(x, axes) if encoding == "float16" else 1.0


def matrix_scale(m: np.ndarray, encoding: Encoding, axes: tuple[int, ...]
                 ) -> np.ndarray | float:
    """The matrix's block scale (float16 and quantized; 1 for the others)."""
    return block_scale(m, axes) if encoding in ("float16", "quantized") else 1.0


def round_vector(x: np.ndarray, encoding: Encoding, axes: tuple[int, ...]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """A message's state entries as the receiver reads them, and half each one's step.
    `axes`: the axes of `x` one message's entries span (its block exponent's group)."""
    if encoding == "float64":
        return x, np.zeros_like(x)
    if encoding == "float32":
        r = x.astype(np.float32).astype(np.float64)
        return r, vector_half_steps(r, encoding)
    if encoding == "float16":
        s = block_scale(x, axes)
        r = (x / s).astype(np.float16).astype(np.float64) * s
        return r, vector_half_steps(r, encoding, s)
    q = np.round(x / QUANTUM_X)
    if np.any(np.abs(q) > X_INT_MAX):
        raise ValueError("fusion.encoding \"quantized\": a state entry beyond "
                         f"±{X_INT_MAX * QUANTUM_X:.0f} m (m/s) of the home point")
    return q * QUANTUM_X, vector_half_steps(x, encoding)


def round_matrix(m: np.ndarray, encoding: Encoding, axes: tuple[int, ...]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """A message's matrix entries (its upper triangle) as the receiver reads them, and
    half each one's step; `axes` as `round_vector`'s."""
    if encoding == "float64":
        return m, np.zeros_like(m)
    if encoding == "float32":
        r = m.astype(np.float32).astype(np.float64)
        return r, matrix_half_steps(r, encoding)
    s = block_scale(m, axes)
    if encoding == "float16":
        r = (m / s).astype(np.float16).astype(np.float64) * s
    else:
        r = np.round(m / s) * s
    return r, matrix_half_steps(r, encoding, s)


def gershgorin(half: np.ndarray, n: int) -> np.ndarray:
    """r_i = sum_j h_ij over the full symmetric matrix of the upper triangle's half
    steps `half` (first axis: entries row by row)."""
    full: np.ndarray = half[symmetric_index(n)]  # (n, n, ...)
    out: np.ndarray = full.sum(axis=1)
    return out


def sent(message: Estimate | Contribution) -> tuple[int, bool, np.ndarray, np.ndarray]:
    """What an encoded message carries before rounding: (dim, information form, the
    state x, the matrix's upper triangle)."""
    if isinstance(message, Contribution):
        n = message.dim
        a = np.array(message.values)
        v, M = a[:n], a[n:][symmetric_index(n)]
        return n, True, np.linalg.inv(M) @ v, a[n:]
    n = message.x.shape[0]
    x, M = message.x, message.P
    if message.information:
        x = np.linalg.inv(M) @ x
    return n, message.information, np.asarray(x, dtype=np.float64), M[upper_triangle(n)]


def received(like: Estimate | Contribution, info: bool, xr: np.ndarray, hx: np.ndarray,
             mr: np.ndarray, hm: np.ndarray, encoding: Encoding) -> Estimate | Contribution:
    """The message its receiver takes from the rounded state `xr` and matrix `mr` (upper
    triangle) and half their steps, inflated; of `like`'s kind, sender, time and stage."""
    n = xr.shape[0]
    r = n * hm[0] * np.ones(n) if encoding == "quantized" else gershgorin(hm, n)
    Mr: FloatArray = mr[symmetric_index(n)]
    var_x = hx * hx / 3.0  # (2 h)^2 / 12
    if info:
        P = np.linalg.inv(Mr - np.diag(r)) + np.diag(var_x)
        Y = np.linalg.inv(P)
        Y = 0.5 * (Y + Y.T)
        y = Y @ xr
        if isinstance(like, Contribution):
            values = (*y.tolist(), *Y[upper_triangle(n)].tolist())
            return Contribution(like.uav, like.t_s, like.stage, n, values)
        return Estimate(like.uav, like.t_s, like.stage, y, Y, True)
    P = Mr + np.diag(r + var_x)
    return Estimate(like.uav, like.t_s, like.stage, xr, P, False)


def through(message: Estimate | Contribution, encoding: Encoding
            ) -> Estimate | Contribution:
    """`message` as its receiver takes it after the wire in `encoding`: rounded as the
    wire rounds it, inflated as the receiver inflates it (float64: unchanged)."""
    if encoding == "float64":
        return message
    _, info, x, upper = sent(message)
    xr, hx = round_vector(x, encoding, (0,))
    mr, hm = round_matrix(upper, encoding, (0,))
    return received(message, info, xr, hx, mr, hm, encoding)
