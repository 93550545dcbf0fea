"""The per-follower filter: filterpy's KalmanFilter with timestamps.

The filter owns its time `t_s`. `predict_to(t)` derives dt from timestamps
(variable dt); an observation older than the filter's time is refused, never
fused as if it were new.
"""

from __future__ import annotations

import functools
import math
from typing import Any, cast

import numpy as np

from fleettrack.core import bearing, models
from fleettrack.core.types import Detection, FloatArray


class LateObservationError(ValueError):
    """An observation timestamp lies before the filter's current time."""


class TrackFilter:
    """A Kalman filter over one motion model, driven by message timestamps."""

    def __init__(self, model: models.MotionModel, x0: FloatArray, P0: FloatArray, t0_s: float):
        n = models.AXES * model.order
        if x0.shape != (n,) or P0.shape != (n, n):
            raise ValueError(f"x0 {x0.shape} / P0 {P0.shape} do not fit a state of size {n}")
        self.model = model
        # Imported here: filterpy imports scipy.stats (~0.6 s), which only a live filter needs.
        from filterpy.kalman import KalmanFilter

        self.kf = KalmanFilter(dim_x=n, dim_z=models.AXES)
        self.kf.x = np.array(x0, dtype=float)
        self.kf.P = np.array(P0, dtype=float)
        self.kf.H = models.position_H(model.order)
        self.kf.inv = inv_2x2  # filterpy's hook for S^-1: S is 2x2 (a position observation)
        self._B = np.eye(n)
        self.t_s = float(t0_s)
        self._step: tuple[float, tuple[FloatArray, FloatArray, FloatArray]] | None = None
        self.modes = model.adaptation(self.kf.x, self.kf.P)
        """The model's own process-noise estimate, when it has one (`models.AdaptiveCV`)."""
        self._dt = 0.0
        self._ekf: Any = None

    @property
    def x(self) -> FloatArray:
        return cast(FloatArray, self.kf.x)

    @property
    def P(self) -> FloatArray:
        return cast(FloatArray, self.kf.P)

    def set_state(self, x: FloatArray, P: FloatArray) -> None:
        self.kf.x = np.array(x, dtype=float)
        self.kf.P = np.array(P, dtype=float)

    def matrices(self, dt: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """`step_matrices` of this filter's model; the last step's kept (a fleet steps by
        one dt: no cache lookup, which hashes the model, a step)."""
        last = self._step
        if last is not None and last[0] == dt:
            return last[1]
        mats = step_matrices(self.model, dt)
        self._step = (dt, mats)
        return mats

    def predict_to(self, t_s: float) -> None:
        """Propagate the state to `t_s`: x = F x + B u, P = F P F' + Q."""
        dt = t_s - self.t_s
        if dt < 0:
            raise LateObservationError(f"t={t_s} is before the filter time {self.t_s}")
        if dt > 0:
            F, Q, Bu = self.matrices(dt)
            self.kf.predict(u=Bu, B=self._B, F=F, Q=Q)
            self.t_s = t_s
            self._dt = dt

    def adapt(self, z: FloatArray | None, R: FloatArray | None) -> None:
        """The step's turn of the process-noise estimate (a model without one: nothing),
        with the observation the step uses (`z`, None for none): once per step, after
        `predict_to` (`models.ModeProbabilities.advance`)."""
        if self.modes is not None:
            self.modes.advance(z, R, self._dt)

    def inflation(self) -> FloatArray | None:
        """What the step's final covariance gains (`models.ModeProbabilities.inflation`),
        None for a model without a process-noise estimate."""
        if self.modes is None:
            return None
        return models.full_matrix(self.modes.inflation())

    def update(self, z: FloatArray, R: FloatArray) -> None:
        """Measurement update (filterpy's Joseph form, kept for numerical symmetry)."""
        self.kf.update(z, R=R)

    def update_detection(self, det: Detection, scale: float = 1.0) -> None:
        """Measurement update with a relative detection (`core.bearing`), its noise divided
        by `scale`: filterpy's ExtendedKalmanFilter, linearized at the prediction."""
        if self._ekf is None:
            from filterpy.kalman import ExtendedKalmanFilter

            self._ekf = ExtendedKalmanFilter(dim_x=self.kf.x.shape[0], dim_z=1)
        ekf = self._ekf
        z, R = bearing.measured(det)
        ekf.dim_z = z.shape[0]
        ekf.x = self.kf.x
        ekf.P = self.kf.P
        ekf.update(z, bearing.jacobian, bearing.h, R=R / scale, args=(det,), hx_args=(det,),
                   residual=bearing.residual)
        self.kf.x = ekf.x
        self.kf.P = 0.5 * (ekf.P + ekf.P.T)


def inv_2x2(S: FloatArray) -> FloatArray:
    """The inverse of a 2x2 matrix in closed form (numpy's inv costs 4x more on it)."""
    if S.shape != (2, 2):
        return cast(FloatArray, np.linalg.inv(S))
    (a, b), (c, d) = S.tolist()
    det = a * d - b * c
    if det == 0.0 or not math.isfinite(det):
        raise np.linalg.LinAlgError(f"cannot invert the 2x2 matrix {S.tolist()}")
    return np.array([[d / det, -b / det], [-c / det, a / det]])


@functools.lru_cache(maxsize=512)
def step_matrices(
    model: models.MotionModel, dt: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(F, Q, B u) for a step of dt, cached: a fleet runs at a few distinct steps."""
    mats = (models.F(model, dt), models.Q(model, dt), models.u(model, dt))
    for m in mats:
        m.flags.writeable = False
    return mats


def predict_state(
    model: models.MotionModel, x: FloatArray, P: FloatArray, dt: float
) -> tuple[FloatArray, FloatArray]:
    """Predict any (x, P) by dt without a filter object (a neighbour's estimate, say)."""
    F, Q, Bu = step_matrices(model, dt)
    return F @ x + Bu, F @ P @ F.T + Q


@functools.lru_cache(maxsize=512)
def _position_prediction(
    model: models.MotionModel, dt: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The position rows of (F, Q, B u): what a predicted observation needs."""
    F, Q, Bu = step_matrices(model, dt)
    n = models.AXES
    return F[:n], Q[:n, :n], Bu[:n]


def innovation_d2(model: models.MotionModel, x: FloatArray, P: FloatArray, dt: float,
                  z: FloatArray, R: FloatArray) -> float:
    """Squared Mahalanobis distance of a position observation z (covariance R) from the
    estimate (x, P) predicted by dt: r' S^-1 r with r = z - H x', S = H P' H' + R.

    The observation matrix selects the position (`models.position_H`), so only the
    position rows of the prediction are formed, and the 2x2 S is inverted in closed form.
    """
    Fp, Qp, up = _position_prediction(model, dt)
    r0, r1 = (z - (Fp @ x + up)).tolist()
    (a, b), (c, d) = (Fp @ P @ Fp.T + Qp + R).tolist()
    return float((d * r0 * r0 - (b + c) * r0 * r1 + a * r1 * r1) / (a * d - b * c))


def predicted_position(model: models.MotionModel, x: FloatArray, P: FloatArray, dt: float
                       ) -> tuple[FloatArray, FloatArray]:
    """The position an estimate (x, P) predicts after dt, with its 2x2 covariance."""
    Fp, Qp, up = _position_prediction(model, dt)
    return Fp @ x + up, Fp @ P @ Fp.T + Qp
