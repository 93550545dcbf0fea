"""The follow feed: the estimate a companion sends its autopilot's follow mode.

FLEET_ESTIMATE carries states of 2 or 4 entries, so the fleet fuses position and
velocity and its estimate has no acceleration. AP_Follow projects a FOLLOW_TARGET with
its velocity and acceleration and chases it through its kinematic shaping, so a
constant-velocity estimate's lag in a turn (its velocity error points the way its
position error does) is flown larger than it is sent (docs/follow-mode.md).

The feed runs its own filter, `models.AdaptiveCA` by default (a bank over white-jerk
levels: no per-target PSD), on what the fleet's estimate learned in each step:

- The published estimate (x_k, P_k) and the previous one predicted by the fleet's model
  to t_k, (x', P') (what every follower predicts with: `kalman.predict_state`), differ
  by the step's observations. In information form, Y = P_k^-1 - P'^-1 and
  y = P_k^-1 x_k - P'^-1 x'. For one Kalman filter this is exactly the sum of the
  step's H' R^-1 H and H' R^-1 z; a fusion rule that matches its centralized twin
  (docs/performance.md) gives that sum up to its own error.
- Its position block is one equivalent position observation, z = Y_pp^-1 y_p with
  covariance Y_pp^-1, which the feed's filter takes (its bank weighs its levels on it:
  the whole fleet's information, not one follower's). A step whose Y_pp is not
  positive definite, relative to the prediction's own information, brought nothing.
- A fleet on an adaptive model (`models.AdaptiveCV`) publishes its posterior plus the
  step's inflation (its level above the lowest, times the unit noise). A step without
  observations shows that level exactly (its covariance grew by nothing else), and the
  feed takes it off the following steps' covariance before it reads their information.
- The feed stays with the fleet: when the fleet's position is outside the feed's
  `GATE_D2` gate (a fusion rule's reset, a fleet far from one filter), the feed starts
  again from the fleet's estimate (`restarts`).

Pure: time is the estimates' `t_s`; no clock, no socket.
"""

from __future__ import annotations

from typing import cast

import numpy as np

from fleettrack.core import models
from fleettrack.core.kalman import TrackFilter, predict_state
from fleettrack.core.types import Estimate, FloatArray

GATE_D2 = 18.42
"""The feed restarts from the fleet when the fleet's position is this far from the
feed's in squared Mahalanobis distance (chi-square, 2 degrees of freedom, 99.99 %)."""
INFO_RTOL = 1e-6
"""A step's information below this fraction of the prediction's own carries nothing."""
START_VAR_V = 25.0
"""A new feed's velocity variance (m^2/s^2) when the fleet's model has no velocity."""
START_VAR_A = 1.0
"""A new feed's acceleration variance (m^2/s^4)."""


class FollowFeed:
    """The feed's filter over the fleet's published estimates, one `step` per estimate."""

    def __init__(self, fleet_model: models.MotionModel, model: models.MotionModel | None = None):
        self.fleet_model = fleet_model
        self.model: models.MotionModel = model if model is not None else models.AdaptiveCA()
        self.filter: TrackFilter | None = None
        self.last: Estimate | None = None
        self.restarts = 0
        """Times the feed started again from the fleet's estimate (after the first)."""
        self.observations = 0
        """Steps whose information the feed's filter took."""
        self.inflation = 0.0
        """An adaptive fleet model's level above its lowest (m^2/s^3), from the last step
        without observations, whose published covariance grew by exactly that times the
        unit noise: taken off the next steps' covariance before their information is."""

    def step(self, est: Estimate) -> tuple[FloatArray, FloatArray]:
        """The feed's (x, P) at `est.t_s` from the fleet's published estimate `est`."""
        last, kf = self.last, self.filter
        if kf is not None and last is not None and est.t_s == last.t_s:
            return kf.x.copy(), kf.P.copy()  # the same step again: its output unchanged
        self.last = est
        if kf is None or last is None or est.t_s < last.t_s:
            return self._start(est)
        kf.predict_to(est.t_s)
        obs = self._observation(last, est)
        if obs is not None and self._outside(kf, est):
            self.restarts += 1
            return self._start(est)
        z, R = obs if obs is not None else (None, None)
        kf.adapt(z, R)
        if z is not None and R is not None:
            kf.update(z, R)
            self.observations += 1
        extra = kf.inflation()
        if extra is not None:
            kf.set_state(kf.x, kf.P + extra)
        return kf.x.copy(), kf.P.copy()

    def _observation(self, last: Estimate, est: Estimate
                     ) -> tuple[FloatArray, FloatArray] | None:
        """The step's observations as one position observation (z, R); None for none."""
        dt = est.t_s - last.t_s
        x_pred, P_pred = predict_state(self.fleet_model, last.x, last.P, dt)
        unit = _unit(self.fleet_model, dt)
        try:
            Y_pred = _inv(P_pred)
            if _information(_inv(est.P), Y_pred) is None:
                if unit is not None:  # no observation: the covariance grew by the level
                    D = est.P - P_pred
                    self.inflation = max(0.0, float(np.vdot(D, unit) / np.vdot(unit, unit)))
                return None
            Y_now = _inv(est.P if unit is None else est.P - self.inflation * unit)
        except np.linalg.LinAlgError:
            return None
        Ypp = _information(Y_now, Y_pred)
        if Ypp is None:
            return None
        R = _inv(Ypp)
        yp = (Y_now @ est.x - Y_pred @ x_pred)[:2]
        return R @ yp, 0.5 * (R + R.T)

    @staticmethod
    def _outside(kf: TrackFilter, est: Estimate) -> bool:
        r = est.x[:2] - kf.x[:2]
        S = kf.P[:2, :2] + est.P[:2, :2]
        return float(r @ np.linalg.solve(S, r)) > GATE_D2

    def _start(self, est: Estimate) -> tuple[FloatArray, FloatArray]:
        """A new feed filter at the fleet's estimate (its acceleration unknown)."""
        n_fleet, order = est.x.shape[0], self.model.order
        n = models.AXES * order
        x0 = np.zeros(n)
        P0 = np.diag([0.0, 0.0] + [START_VAR_V] * 2 + [START_VAR_A] * 2 * (order - 2))[:n, :n]
        k = min(n_fleet, n)
        x0[:k] = est.x[:k]
        P0[:k, :k] = est.P[:k, :k]
        if n_fleet < 4 <= n:  # a position-only fleet model: its drift as the velocity
            x0[2:4] = models.velocity_of(self.fleet_model, est.x, 1.0)
        self.filter = TrackFilter(self.model, x0, P0, est.t_s)
        return x0.copy(), P0.copy()


def _unit(model: models.MotionModel, dt: float) -> FloatArray | None:
    """An adaptive model's full unit noise over dt (what its followers' published
    covariance gains per unit of level, `ModeProbabilities.inflation`); None otherwise."""
    unit1 = getattr(model, "unit1", None)
    return None if unit1 is None else models.full_matrix(unit1(dt))


def _information(Y_now: FloatArray, Y_pred: FloatArray) -> FloatArray | None:
    """The position block of what a step added, Y_now - Y_pred, if it is positive
    definite beyond `INFO_RTOL` of the prediction's own; None otherwise."""
    Ypp = (Y_now - Y_pred)[:2, :2]
    Ypp = 0.5 * (Ypp + Ypp.T)
    (a, b), (_, d) = Ypp.tolist()
    tol = INFO_RTOL * float(np.trace(Y_pred[:2, :2]))
    if a > tol and d > tol and a * d - b * b > tol * tol:
        return Ypp
    return None


def _inv(A: FloatArray) -> FloatArray:
    return cast(FloatArray, np.linalg.inv(A))
