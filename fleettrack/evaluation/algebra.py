"""Per-axis small-matrix algebra on arrays, for the vectorized engine.

Both motion models are axis-separable and the sensor observes position with a
diagonal covariance, so a follower's 2-D problem is two independent per-axis
problems of order 1 (position) or 2 (position, velocity). A per-axis vector is
a tuple of arrays, a symmetric matrix the tuple of its upper triangle
(order 1: `(p00,)`, order 2: `(p00, p01, p11)`), each array of shape
(axis, ...): axis first, so that masks over (run, follower) broadcast along
the long inner loop. Elementwise closed forms beat batched matmul and
inversion on 2x2 blocks by an order of magnitude.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from fleettrack.core import models

Vec = tuple[np.ndarray, ...]
Sym = tuple[np.ndarray, ...]


class AxisOps(Protocol):
    order: int

    def predict(self, x: Vec, P: Sym, dt: float) -> tuple[Vec, Sym]: ...
    def predict_age(self, x: Vec, P: Sym, age: np.ndarray) -> tuple[Vec, Sym]: ...
    def predict_pos(self, x: Vec, P: Sym, age: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`predict_age`'s position and its variance only (x[0], P[0]), bit for bit."""
        ...

    def inv(self, P: Sym, out: Sym | None = None) -> Sym:
        """P^-1; into `out` (arrays sharing no memory with P) when given."""
        ...

    def matvec(self, P: Sym, x: Vec, out: Vec | None = None) -> Vec:
        """P x; into `out` (sharing no memory with P or x) when given."""
        ...

    def update(self, x: Vec, P: Sym, z: np.ndarray, r: np.ndarray) -> tuple[Vec, Sym]: ...

    def update_info(self, x: Vec, P: Sym, info: np.ndarray, b: np.ndarray
                    ) -> tuple[Vec, Sym]:
        """The update with position observations given as their summed information `info`
        (1/r, 0 where there are none) and information-weighted sum `b` (sum z/r): the same
        filter as `update(x, P, b / info, 1 / info)` up to rounding, and no change where
        info is 0, with no masks and no division by the information."""
        ...

    def predict_update_info(self, x: Vec, P: Sym, dt: float, info: np.ndarray, b: np.ndarray,
                            out: tuple[np.ndarray, ...] | None = None,
                            tmp: tuple[np.ndarray, ...] | None = None) -> tuple[Vec, Sym]:
        """`update_info(*predict(x, P, dt), info, b)` up to rounding. The results go into
        `out` (the state's then the covariance's arrays, sharing no memory with the inputs)
        when given, with `tmp` (two arrays of the covariance's shape, two of the state's) as
        scratch; either may be ignored: use the returned arrays."""
        ...


class Gather:
    """Neighbour slot s of follower i is follower `sides[s][i]`: `gather(a, s)` is
    `np.take(a, sides[s], axis=-1)`. A slot that is a cyclic shift of the followers (every
    slot of the ring, ring-k and the complete graph) is two slice copies, three to four times
    faster than `take` on these shapes; any other slot falls back to `take`."""

    def __init__(self, sides: tuple[np.ndarray, ...]) -> None:
        self.sides = sides
        n = len(sides[0]) if sides else 0
        ids = np.arange(n)
        self.shift: list[int | None] = []
        for idx in sides:
            c = int(idx[0]) if n else 0
            self.shift.append(c if np.array_equal(idx, (ids + c) % n) else None)

    def gather(self, a: np.ndarray, side: int, out: np.ndarray | None = None) -> np.ndarray:
        c = self.shift[side]
        if c is None:
            return np.take(a, self.sides[side], axis=-1, out=out)
        if out is None:
            out = np.empty_like(a)
        n = a.shape[-1]
        out[..., : n - c] = a[..., c:]
        out[..., n - c :] = a[..., :c]
        return out


def where_vec(mask: np.ndarray, a: Vec, b: Vec) -> Vec:
    return tuple(np.where(mask, ai, bi) for ai, bi in zip(a, b, strict=True))


def scale(s: float | np.ndarray, a: Vec) -> Vec:
    return tuple(s * ai for ai in a)


class CVOps:
    """Order 2, F = [[1, dt], [0, 1]], Q = q_a [[dt^3/3, dt^2/2], [dt^2/2, dt]]."""

    order = 2

    def __init__(self, q_a: float):
        self.q = q_a

    def predict(self, x: Vec, P: Sym, dt: float) -> tuple[Vec, Sym]:
        return self.predict_age(x, P, dt)  # type: ignore[arg-type]

    def predict_age(self, x: Vec, P: Sym, age: np.ndarray | float) -> tuple[Vec, Sym]:
        # x' = F x;  P' = F P F' + Q, written out for F = [[1, a], [0, 1]]
        a = age
        q = self.q
        x0, x1 = x
        p00, p01, p11 = P
        n01 = p01 + a * p11
        return (x0 + a * x1, x1), (
            p00 + a * p01 + a * n01 + q * (a * a * a / 3.0),
            n01 + q * (a * a / 2.0),
            p11 + q * a,
        )

    def predict_pos(self, x: Vec, P: Sym, age: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = age
        p00, p01, p11 = P
        n01 = p01 + a * p11
        return x[0] + a * x[1], p00 + a * p01 + a * n01 + self.q * (a * a * a / 3.0)

    def inv(self, P: Sym, out: Sym | None = None) -> Sym:
        p00, p01, p11 = P
        det = p00 * p11
        det -= p01 * p01
        if out is None:
            return p11 / det, -p01 / det, p00 / det
        np.divide(p11, det, out=out[0])
        np.negative(p01, out=out[1])
        np.divide(out[1], det, out=out[1])
        np.divide(p00, det, out=out[2])
        return out

    def matvec(self, P: Sym, x: Vec, out: Vec | None = None) -> Vec:
        p00, p01, p11 = P
        if out is None:
            return p00 * x[0] + p01 * x[1], p01 * x[0] + p11 * x[1]
        np.multiply(p00, x[0], out=out[0])
        np.add(out[0], p01 * x[1], out=out[0])
        np.multiply(p01, x[0], out=out[1])
        np.add(out[1], p11 * x[1], out=out[1])
        return out

    def update(self, x: Vec, P: Sym, z: np.ndarray, r: np.ndarray) -> tuple[Vec, Sym]:
        # Scalar position measurement: K = P H' / S, S = p00 + r; Joseph form
        # P = (I - K H) P (I - K H)' + K r K' keeps P symmetric positive definite.
        # In place on a few temporaries, each product and sum in the order of
        #   n00 = a a p00 + k0 k0 r,  n01 = a (p01 - k1 p00) + k0 k1 r,
        #   n11 = p11 - 2 k1 p01 + k1 k1 p00 + k1 k1 r,  a = 1 - k0
        # (left to right), so the result is bit for bit that of the written-out forms.
        p00, p01, p11 = P
        k1 = p00 + r  # S
        k0 = p00 / k1
        np.divide(p01, k1, out=k1)
        y = z - x[0]
        nx0 = k0 * y
        nx0 += x[0]
        nx1 = np.multiply(k1, y, out=y)
        nx1 += x[1]
        a = 1.0 - k0
        n00 = a * a
        n00 *= p00
        t = k0 * k0
        t *= r
        n00 += t
        n01 = np.multiply(k1, p00, out=t)
        np.subtract(p01, n01, out=n01)
        n01 *= a
        np.multiply(k0, k1, out=a)
        a *= r
        n01 += a
        np.multiply(k1, 2.0, out=k0)
        k0 *= p01
        n11 = p11 - k0
        np.multiply(k1, k1, out=a)
        np.multiply(a, p00, out=k0)
        n11 += k0
        a *= r
        n11 += a
        return (nx0, nx1), (n00, n01, n11)

    def update_info(self, x: Vec, P: Sym, info: np.ndarray, b: np.ndarray
                    ) -> tuple[Vec, Sym]:
        # with c = 1 / (1 + p00 I): K = P H' I c, K (z - x0) = P H' c (b - I x0) and
        # (I - K H) P = [[p00 c, p01 c], [., p11 - p01 p01 I c]] (upper triangle: symmetric;
        # its determinant is c det P, so it stays positive); c = 1 and nothing moves at I = 0
        p00, p01, p11 = P
        x0, x1 = x
        c = p00 * info
        c += 1.0
        np.divide(1.0, c, out=c)
        y = info * x0
        np.subtract(b, y, out=y)
        y *= c  # c (b - I x0)
        nx0 = p00 * y
        nx0 += x0
        nx1 = np.multiply(p01, y, out=y)
        nx1 += x1
        n00 = p00 * c
        n01 = p01 * c
        c *= info
        c *= p01
        c *= p01
        n11 = np.subtract(p11, c, out=c)
        return (nx0, nx1), (n00, n01, n11)

    def predict_update_info(self, x: Vec, P: Sym, dt: float, info: np.ndarray, b: np.ndarray,
                            out: tuple[np.ndarray, ...] | None = None,
                            tmp: tuple[np.ndarray, ...] | None = None) -> tuple[Vec, Sym]:
        # predict's and update_info's forms, every operation into a given array (a new array
        # per operation costs as much as the operation again on these sizes); the state is
        # updated with the new covariance's first column: K (z - x0) = P+ H' (b - I x0)
        x0, x1 = x
        p00, p01, p11 = P
        if out is None:
            ps = np.broadcast_shapes(p00.shape, info.shape)
            out = (np.empty_like(x0), np.empty_like(x1), np.empty(ps), np.empty(ps),
                   np.empty(ps))
        if tmp is None:
            tmp = (np.empty(out[2].shape), np.empty(out[2].shape), np.empty_like(x0),
                   np.empty_like(x0))
        ox0, ox1, o00, o01, o11 = out
        h0, h1, f0, f1 = tmp
        q = self.q
        np.multiply(p11, dt, out=h0)
        h0 += p01  # n01 = p01 + dt p11
        np.multiply(p01, dt, out=h1)
        h1 += p00
        np.multiply(h0, dt, out=o00)
        o00 += h1
        o00 += q * (dt * dt * dt / 3.0)  # predicted p00
        h0 += q * (dt * dt / 2.0)  # predicted p01
        np.add(p11, q * dt, out=h1)  # predicted p11
        np.multiply(o00, info, out=o01)
        o01 += 1.0
        np.divide(1.0, o01, out=o01)  # c = 1 / (1 + p00 I)
        np.multiply(o01, info, out=o11)
        o11 *= h0
        o11 *= h0
        np.subtract(h1, o11, out=o11)  # p11 - p01 p01 I c
        o00 *= o01  # p00 c
        np.multiply(h0, o01, out=o01)  # p01 c
        np.multiply(x1, dt, out=f0)
        f0 += x0  # predicted x0
        np.multiply(info, f0, out=f1)
        np.subtract(b, f1, out=f1)  # b - I x0
        np.multiply(o00, f1, out=ox0)
        ox0 += f0
        np.multiply(o01, f1, out=ox1)
        ox1 += x1
        return (ox0, ox1), (o00, o01, o11)


class LTIOps:
    """Order 1, x' = a x + b dt, a = (1 - gamma)^(dt/dt0), Q = q dt/dt0."""

    order = 1

    def __init__(self, model: models.PaperLTI):
        self.model = model

    def predict(self, x: Vec, P: Sym, dt: float) -> tuple[Vec, Sym]:
        m = self.model
        a = float(m.F1(dt)[0, 0])
        q = float(m.Q1(dt)[0, 0])
        u = np.array([m.b_mps[0] * dt, m.b_mps[1] * dt]).reshape((2,) + (1,) * (x[0].ndim - 1))
        return (a * x[0] + u,), (a * P[0] * a + q,)

    def predict_age(self, x: Vec, P: Sym, age: np.ndarray) -> tuple[Vec, Sym]:
        m = self.model
        a = np.where(age == m.dt0_s, 1.0 - m.gamma, (1.0 - m.gamma) ** (age / m.dt0_s))
        q = m.q_m2 * age / m.dt0_s
        b = np.array(m.b_mps).reshape((2,) + (1,) * (x[0].ndim - 1))
        return (a * x[0] + b * age,), (a * P[0] * a + q,)

    def predict_pos(self, x: Vec, P: Sym, age: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        (px,), (pP,) = self.predict_age(x, P, age)
        return px, pP

    def inv(self, P: Sym, out: Sym | None = None) -> Sym:
        if out is None:
            return (1.0 / P[0],)
        np.divide(1.0, P[0], out=out[0])
        return out

    def matvec(self, P: Sym, x: Vec, out: Vec | None = None) -> Vec:
        if out is None:
            return (P[0] * x[0],)
        np.multiply(P[0], x[0], out=out[0])
        return out

    def update(self, x: Vec, P: Sym, z: np.ndarray, r: np.ndarray) -> tuple[Vec, Sym]:
        p00 = P[0]
        k0 = p00 / (p00 + r)
        a = 1.0 - k0
        return (x[0] + k0 * (z - x[0]),), (a * a * p00 + k0 * k0 * r,)

    def update_info(self, x: Vec, P: Sym, info: np.ndarray, b: np.ndarray
                    ) -> tuple[Vec, Sym]:
        # c = 1 / (1 + p00 I): x0 + p00 c (b - I x0), p00 c (see CVOps.update_info)
        p00 = P[0]
        c = 1.0 / (1.0 + p00 * info)
        return (x[0] + p00 * (c * (b - info * x[0])),), (p00 * c,)

    def predict_update_info(self, x: Vec, P: Sym, dt: float, info: np.ndarray, b: np.ndarray,
                            out: tuple[np.ndarray, ...] | None = None,
                            tmp: tuple[np.ndarray, ...] | None = None) -> tuple[Vec, Sym]:
        return self.update_info(*self.predict(x, P, dt), info, b)


def axis_ops(model: models.MotionModel) -> AxisOps:
    if isinstance(model, models.ConstantVelocity):
        return CVOps(model.q_a)
    if isinstance(model, models.AdaptiveCV):
        return CVOps(model.q_modes[0])  # the fixed part; `BatchModes` adds the rest
    if isinstance(model, models.PaperLTI):
        return LTIOps(model)
    raise TypeError(f"no vectorized kernel for {type(model).__name__}")


class BatchModes:
    """`models.ModeProbabilities` on arrays: one belief and one bank of per-level CV
    filters per (run, follower), levels first ((M, AXES, *shape) for the bank), in the
    closed forms of `CVOps`.

    A bank's covariance does not depend on the observations, only on which were used
    and their variances. While both axes start alike and see equal variances, their
    covariances stay equal, so the bank keeps one axis of them ((M, 1, *shape)) and the
    means broadcast against it; the first step whose axes differ makes it two."""

    def __init__(self, model: models.AdaptiveCV, prior: tuple[Vec, Sym]) -> None:
        self.model = model
        self.q_modes = np.array(model.q_modes)
        x, P = prior  # per axis, (AXES, *shape)
        M = len(model.q_modes)
        shape = x[0].shape[1:]
        self.ops = CVOps(self.q_modes.reshape((M,) + (1,) * x[0].ndim))  # type: ignore[arg-type]
        self.x: Vec = tuple(np.broadcast_to(a, (M, *a.shape)).copy() for a in x)
        alike = all(np.array_equal(a[0], a[1]) for a in P)
        kept = tuple(a[:1] if alike else a for a in P)
        self.P: Sym = tuple(np.broadcast_to(a, (M, *a.shape)).copy() for a in kept)
        self.mu = np.full((M, *shape), 1.0 / M)
        self.q_last = np.full(shape, float(model.q_modes[0]))
        self.dt_last = 0.0

    def step(self, z: np.ndarray, var: np.ndarray, use: np.ndarray, dt: float) -> None:
        """`advance` with observations z of variances var ((AXES, *shape)) where `use`."""
        shared = self.P[0].shape[1] == 1
        if shared and not np.array_equal(var[0], var[1]):
            self.P = tuple(np.repeat(p, models.AXES, axis=1) for p in self.P)
            shared = False
        r = var[:1] if shared else var
        x, P = self.ops.predict(self.x, self.P, dt)
        if use.any():
            y = z - x[0]
            s = P[0] + r
            if shared:
                ll = -0.5 * (models.AXES * np.log(s[:, 0]) + (y * y).sum(axis=1) / s[:, 0])
            else:
                ll = -0.5 * (np.log(s) + y * y / s).sum(axis=1)
            ux, uP = self.ops.update(x, P, z, r)
            if use.all():  # every follower observed: nothing to keep of the prediction
                self.mu = models.mode_weights(self.mu, ll)
                x, P = ux, uP
            else:
                self.mu = np.where(use, models.mode_weights(self.mu, ll), self.mu)
                x, P = where_vec(use, ux, x), where_vec(use, uP, P)
        self.x, self.P = x, P
        self.mu = models.mode_transition(self.mu, self.model.leave_probability(dt))
        self.q_last = models.level_of(self.mu, self.q_modes)
        self.dt_last = dt

    def inflate(self, P: Sym) -> Sym:
        """P plus the step's inflation, (q - q_modes[0]) times the unit CV noise of dt."""
        a = self.dt_last
        dq = self.q_last - self.q_modes[0]
        p00, p01, p11 = P
        return p00 + dq * (a**3 / 3.0), p01 + dq * (a**2 / 2.0), p11 + dq * a


def batch_modes(model: models.MotionModel, prior: tuple[Vec, Sym]) -> BatchModes | None:
    """The vectorized process-noise estimate of a model that has one (None: fixed), its
    bank starting at `prior` (per axis, (AXES, *shape))."""
    if isinstance(model, models.AdaptiveCV):
        return BatchModes(model, prior)
    return None


def trace_pos(P: Sym) -> np.ndarray:
    """Trace of the position block: the per-axis p00 summed over the axis dimension."""
    return P[0][0] + P[0][1]


def to_full(x: Vec, P: Sym, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis tuples (A, ...) -> full derivative-major x (..., n) and P (..., n, n)."""
    x = tuple(np.moveaxis(a, 0, -1) for a in x)
    P = tuple(np.moveaxis(a, 0, -1) for a in P)
    lead = x[0].shape[:-1]
    n = 2 * order
    X = np.zeros((*lead, n))
    PP = np.zeros((*lead, n, n))
    for i in range(order):
        X[..., 2 * i : 2 * i + 2] = x[i]
    idx = [(0, 0)] if order == 1 else [(0, 0), (0, 1), (1, 1)]
    for (i, j), p in zip(idx, P, strict=True):
        for a in range(2):
            PP[..., 2 * i + a, 2 * j + a] = p[..., a]
            PP[..., 2 * j + a, 2 * i + a] = p[..., a]
    return X, PP
