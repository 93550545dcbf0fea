"""Target motion models, 2-D, axis-separable.

Every model moves east and north independently with the same per-axis dynamics, so each
is defined by a per-axis block (`F1`, `Q1`, `u1`) and the full matrices are built from
it. The full state is ordered by derivative: CV `[x, y, vx, vy]`, CA `[x, y, vx, vy, ax,
ay]`, LTI `[x, y]`; position is always the first two entries.

Time is an argument: every matrix is a function of the step `dt`.

`ConstantVelocity` needs its white-acceleration PSD `q_a` set for the target;
`AdaptiveCV`, the default where a scenario names no model, estimates it: a bank of CV
filters of fixed PSDs on each follower's own observations weighs the levels, and the
fused filter (one Gaussian, so every fusion rule fuses it unchanged) runs with their
probability-weighted PSD. Why not a full IMM, and its figures: docs/adaptive-model.md.
`AdaptiveCA` is the same over white-jerk levels, for the follow feed (`core.follow_feed`,
docs/follow-mode.md); the fleet does not fuse it (FLEET_ESTIMATE: 2 or 4 entries).
The centralized reference (`evaluation.batch.centralized_err2`) runs the scenario's
model over every delivered observation: "x centralized" compares like with like.
A new model is one more class with this interface (and its per-axis closed form in
`evaluation.algebra` for the batch engine), chosen in `Scenario.model`.
"""

from __future__ import annotations

import math
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Any, Protocol, cast

import numpy as np

from fleettrack.core.types import FloatArray

AXES = 2


class MotionModel(Hashable, Protocol):
    """What a filter needs from a motion model."""

    def adaptation(self, x0: FloatArray, P0: FloatArray) -> ModeProbabilities | None:
        """A fresh estimate of the model's own process noise for a filter that starts at
        (x0, P0) (None: the model is fixed)."""
        ...

    @property
    def order(self) -> int:
        """Per-axis state dimension (1: position, 2: position and velocity)."""
        ...

    def F1(self, dt: float) -> FloatArray: ...
    def Q1(self, dt: float) -> FloatArray: ...
    def u1(self, dt: float) -> FloatArray:
        """Per-axis known input, shape (AXES, order): row a is axis a's B u."""
        ...


def full_matrix(block: FloatArray) -> FloatArray:
    """Per-axis block -> full matrix in derivative-major order (kron with I2)."""
    return cast(FloatArray, np.kron(block, np.eye(AXES)))


def full_vector(per_axis: FloatArray) -> FloatArray:
    """(AXES, order) per-axis vectors -> full state vector in derivative-major order."""
    return np.ascontiguousarray(per_axis.T).reshape(-1)


def position_H(order: int) -> FloatArray:
    """Measurement matrix: observe position only."""
    H = np.zeros((AXES, AXES * order))
    H[0, 0] = H[1, 1] = 1.0
    return H


@dataclass(frozen=True, slots=True)
class ConstantVelocity:
    """Nearly-constant-velocity model with white acceleration of PSD `q_a` (m^2/s^3)."""

    q_a: float

    def __post_init__(self) -> None:
        if not self.q_a >= 0:
            raise ValueError(f"q_a must be >= 0, got {self.q_a}")

    @property
    def order(self) -> int:
        return 2

    def F1(self, dt: float) -> FloatArray:
        return np.array([[1.0, dt], [0.0, 1.0]])

    def Q1(self, dt: float) -> FloatArray:
        # Discretised continuous white-noise acceleration (van Loan, exact).
        # The dtype named: numpy types an array built from nested lists as dtype[Any],
        # and arithmetic on that as Any.
        unit = np.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]], dtype=np.float64)
        return self.q_a * unit

    def u1(self, dt: float) -> FloatArray:
        return np.zeros((AXES, 2))

    def adaptation(self, x0: FloatArray, P0: FloatArray) -> ModeProbabilities | None:
        return None


@dataclass(frozen=True, slots=True)
class ConstantAcceleration:
    """Nearly-constant-acceleration model with white jerk of PSD `q_j` (m^2/s^5).

    The state per axis is position, velocity and acceleration, so the full state is
    `[x, y, vx, vy, ax, ay]`. A turning target (a constant centripetal acceleration)
    is followed without the lag a CV model has there, and the estimate carries an
    acceleration that FOLLOW_TARGET can send (`companion.guidance`). Its PSD must suit
    the target: the follow feed runs `AdaptiveCA`, which estimates it; this one is the
    follow bench's fixed-PSD yardstick (benchmarks/bench_follow.py).
    """

    q_j: float

    def __post_init__(self) -> None:
        if not self.q_j >= 0:
            raise ValueError(f"q_j must be >= 0, got {self.q_j}")

    @property
    def order(self) -> int:
        return 3

    def F1(self, dt: float) -> FloatArray:
        return np.array([[1.0, dt, dt * dt / 2.0], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])

    def Q1(self, dt: float) -> FloatArray:
        # Discretised continuous white-noise jerk (van Loan, exact).
        unit = np.array([[dt**5 / 20.0, dt**4 / 8.0, dt**3 / 6.0],
                         [dt**4 / 8.0, dt**3 / 3.0, dt**2 / 2.0],
                         [dt**3 / 6.0, dt**2 / 2.0, dt]], dtype=np.float64)
        return self.q_j * unit

    def u1(self, dt: float) -> FloatArray:
        return np.zeros((AXES, 3))

    def adaptation(self, x0: FloatArray, P0: FloatArray) -> ModeProbabilities | None:
        return None


@dataclass(frozen=True, slots=True)
class PaperLTI:
    """The seed paper's model: x(k+1) = (1 - gamma) x(k) + b dt + w(k), w ~ N(0, q I).

    `gamma` and `q` are defined per nominal step `dt0_s`; other steps scale
    them so that n steps of dt0/n compose to one step of dt0 in the mean.
    """

    gamma: float
    b_mps: tuple[float, float]
    q_m2: float
    dt0_s: float

    def __post_init__(self) -> None:
        if not 0.0 < self.gamma < 1.0:
            raise ValueError(f"gamma must be in (0, 1), got {self.gamma}")
        if not self.q_m2 >= 0:
            raise ValueError(f"q must be >= 0, got {self.q_m2}")
        if not self.dt0_s > 0:
            raise ValueError(f"dt0_s must be > 0, got {self.dt0_s}")

    @property
    def order(self) -> int:
        return 1

    def _a(self, dt: float) -> float:
        if dt == self.dt0_s:
            return 1.0 - self.gamma
        return float((1.0 - self.gamma) ** (dt / self.dt0_s))

    def F1(self, dt: float) -> FloatArray:
        return np.array([[self._a(dt)]])

    def Q1(self, dt: float) -> FloatArray:
        return np.array([[self.q_m2 * dt / self.dt0_s]])

    def u1(self, dt: float) -> FloatArray:
        return np.array([[self.b_mps[0] * dt], [self.b_mps[1] * dt]])

    def adaptation(self, x0: FloatArray, P0: FloatArray) -> ModeProbabilities | None:
        return None


def F(model: MotionModel, dt: float) -> FloatArray:
    return full_matrix(model.F1(dt))


def Q(model: MotionModel, dt: float) -> FloatArray:
    return full_matrix(model.Q1(dt))


def u(model: MotionModel, dt: float) -> FloatArray:
    return full_vector(model.u1(dt))


def velocity_of(model: MotionModel, x: FloatArray, dt: float) -> tuple[float, float]:
    """The target velocity a state implies (CV: its velocity entries; LTI: its drift)."""
    if model.order >= 2:
        return float(x[2]), float(x[3])
    x_next = F(model, dt) @ x + u(model, dt)
    return float((x_next[0] - x[0]) / dt), float((x_next[1] - x[1]) / dt)


ADAPTIVE_Q_MODES: tuple[float, ...] = tuple(10.0 ** (e / 4.0) for e in range(-16, 5))
"""The adaptive model's white-acceleration PSDs (m^2/s^3): four a decade from 1e-4 to 10,
from a vehicle holding station to a multicopter's stops and reversals (the filter uses
their probability-weighted mean). Neighbouring levels a quarter decade apart predict
alike, so the belief moves between them on a few observations and follows a manoeuvre's
onset; a decade apart, it lagged there. Levels below 1e-4 let a hovering multicopter's
fleet estimate grow overconfident before it moves off (docs/adaptive-model.md)."""
ADAPTIVE_SOJOURN_S = 40.0
"""Mean time the adaptive model's noise level stays put before it moves to a neighbouring
one. Shorter keeps every level's probability up (a quiet target's estimate then carries
the high levels' noise); longer lets it settle. Chosen once on all targets of
docs/adaptive-model.md, not per target."""


def cv_unit(dt: float) -> FloatArray:
    """The per-axis CV process noise of a unit PSD over dt."""
    return np.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]], dtype=np.float64)


class _LevelBank:
    """What a bank of process-noise levels shares (`AdaptiveCV`, `AdaptiveCA`): the checks
    of its levels, the lowest level's noise as the model's Q, and the Markov chain's step."""

    __slots__ = ()
    q_modes: tuple[float, ...]
    sojourn_s: float

    @property
    def order(self) -> int:
        raise NotImplementedError

    def unit1(self, dt: float) -> FloatArray:
        raise NotImplementedError

    def _check_levels(self) -> None:
        if len(self.q_modes) < 2 or not all(q > 0 for q in self.q_modes):
            raise ValueError(f"q_modes must be two or more PSDs > 0, got {self.q_modes}")
        if list(self.q_modes) != sorted(self.q_modes):
            raise ValueError(f"q_modes must be increasing, got {self.q_modes}")
        if not self.sojourn_s > 0:
            raise ValueError(f"sojourn_s must be > 0, got {self.sojourn_s}")

    def Q1(self, dt: float) -> FloatArray:
        return self.q_modes[0] * self.unit1(dt)

    def u1(self, dt: float) -> FloatArray:
        return np.zeros((AXES, self.order))

    def adaptation(self, x0: FloatArray, P0: FloatArray) -> ModeProbabilities:
        return ModeProbabilities(self, x0, P0)  # type: ignore[arg-type]

    def leave_probability(self, dt: float) -> float:
        """Probability of moving to a neighbouring level within a step of dt."""
        return -math.expm1(-dt / self.sojourn_s)


@dataclass(frozen=True, slots=True)
class AdaptiveCV(_LevelBank):
    """Nearly-constant velocity whose white-acceleration PSD the filter estimates online.

    Each follower runs a bank of CV filters on its own observations, one per level of
    `q_modes`, and weighs the levels by how well each predicts the next observation (the
    multiple-model likelihood), the probabilities moving between neighbouring levels
    with mean sojourn `sojourn_s` (`ModeProbabilities`). Its fused filter stays one
    Gaussian, which every fusion rule fuses as it is, with the probability-weighted
    PSD. The split that keeps a fleet's messages exact: F and Q here are the lowest
    level's (what everyone predicts anything with, a neighbour's estimate too), and a
    follower adds the rest, (q - q_modes[0]) times the unit CV noise of the step, to its
    published covariance at the end of the step (`ModeProbabilities.inflation`), so its
    neighbours see it in its estimate and no one needs another's PSD. `q_a` is the PSD a
    truth drawn from the model moves with (the filter does not use it).
    """

    q_modes: tuple[float, ...] = ADAPTIVE_Q_MODES
    sojourn_s: float = ADAPTIVE_SOJOURN_S
    q_a: float = 0.01

    def __post_init__(self) -> None:
        self._check_levels()
        if not self.q_a >= 0:
            raise ValueError(f"q_a must be >= 0, got {self.q_a}")

    @property
    def order(self) -> int:
        return 2

    def F1(self, dt: float) -> FloatArray:
        return np.array([[1.0, dt], [0.0, 1.0]])

    def unit1(self, dt: float) -> FloatArray:
        """The per-axis process noise of a unit level over dt."""
        return cv_unit(dt)


    def truth(self) -> ConstantVelocity:
        """The model a truth drawn from this one moves with."""
        return ConstantVelocity(self.q_a)


def ca_unit(dt: float) -> FloatArray:
    """The per-axis CA process noise of a unit white-jerk PSD over dt (van Loan, exact)."""
    return np.array([[dt**5 / 20.0, dt**4 / 8.0, dt**3 / 6.0],
                     [dt**4 / 8.0, dt**3 / 3.0, dt**2 / 2.0],
                     [dt**3 / 6.0, dt**2 / 2.0, dt]], dtype=np.float64)


ADAPTIVE_J_MODES: tuple[float, ...] = tuple(10.0 ** (e / 4.0) for e in range(-24, 5))
"""The adaptive constant-acceleration model's white-jerk PSDs (m^2/s^5): four a decade
from 1e-6 to 10, from a vehicle holding a course or a steady turn (a car or a boat on a
bend needs about 1e-4) to a multicopter's stops and reversals. A quarter decade apart
for the reason `ADAPTIVE_Q_MODES` is (docs/follow-mode.md)."""


@dataclass(frozen=True, slots=True)
class AdaptiveCA(_LevelBank):
    """Nearly-constant acceleration whose white-jerk PSD the filter estimates online: the
    constant-acceleration counterpart of `AdaptiveCV`, a bank of CA filters, one per
    level of `q_modes`, weighed by the multiple-model likelihood, with the same Markov
    chain over neighbouring levels (`ModeProbabilities`) and the same split: F and Q
    here are the lowest level's, and the rest, (q - q_modes[0]) `ca_unit(dt)`, is the
    step's `inflation`. One Gaussian `[x, y, vx, vy, ax, ay]` out, whose acceleration
    FOLLOW_TARGET carries. FLEET_ESTIMATE carries states of 2 or 4 entries, so a fleet
    does not fuse it: the follow feed runs it on what the fleet's estimate learns each
    step (`core.follow_feed`). `q_j` is the PSD a truth drawn from the model moves with.
    """

    q_modes: tuple[float, ...] = ADAPTIVE_J_MODES
    sojourn_s: float = ADAPTIVE_SOJOURN_S
    q_j: float = 1e-3

    def __post_init__(self) -> None:
        self._check_levels()
        if not self.q_j >= 0:
            raise ValueError(f"q_j must be >= 0, got {self.q_j}")

    @property
    def order(self) -> int:
        return 3

    def F1(self, dt: float) -> FloatArray:
        return np.array([[1.0, dt, dt * dt / 2.0], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])

    def unit1(self, dt: float) -> FloatArray:
        """The per-axis process noise of a unit level over dt."""
        return ca_unit(dt)


    def truth(self) -> ConstantAcceleration:
        """The model a truth drawn from this one moves with."""
        return ConstantAcceleration(self.q_j)


AdaptiveModel = AdaptiveCV | AdaptiveCA
"""A model whose filters carry a bank over its noise levels (`ModeProbabilities`)."""


def mode_transition(mu: FloatArray, leave: float) -> FloatArray:
    """One step of the levels' Markov chain on axis 0 of `mu` (any trailing shape): a level
    is left with probability `leave`, half to each neighbour (the end levels keep the half
    that has nowhere to go)."""
    half = 0.5 * leave
    out = (1.0 - leave) * mu
    out[1:] += half * mu[:-1]
    out[:-1] += half * mu[1:]
    out[0] += half * mu[0]
    out[-1] += half * mu[-1]
    return out


def mode_weights(mu: FloatArray, ll: FloatArray) -> FloatArray:
    """Probabilities `mu` (M, ...) weighed by log-likelihoods `ll` (M, ...), normalised."""
    w = mu * np.exp(ll - ll.max(axis=0))
    return cast(FloatArray, w / w.sum(axis=0))


def level_of(mu: FloatArray, q_modes: FloatArray) -> Any:
    """The PSD the filter uses for levels of probabilities `mu` (M, ...): their mean,
    sum_m mu_m q_m, which is what the levels' mixture predicts the next state's spread
    with (a mean in log PSD, which weighs the high levels less, let manoeuvring targets'
    NEES rise to 1.6-2.2: docs/adaptive-model.md)."""
    return np.tensordot(q_modes, mu, axes=1)


class ModeProbabilities:
    """One filter's belief over an adaptive model's levels (`AdaptiveCV`, `AdaptiveCA`),
    from a bank of filterpy Kalman filters (one per level) on the follower's own
    observations; time is an argument.

    Each step, `advance(z, R, dt)`: the bank predicts by dt; with an observation, each
    level is weighed by its filter's likelihood of it (innovation y, covariance S: the
    Gaussian's log density up to a constant) and the filters are updated; then the
    belief moves on by the Markov chain, which fixes the PSD of the step's `inflation`
    (the probability-weighted level). At the start every level is equally likely.
    """

    def __init__(self, model: AdaptiveModel, x0: FloatArray, P0: FloatArray) -> None:
        from filterpy.kalman import KalmanFilter  # (see `kalman.TrackFilter`)

        self.model = model
        self.q_modes = np.array(model.q_modes)
        self.mu = np.full(len(model.q_modes), 1.0 / len(model.q_modes))
        self.q_last = float(model.q_modes[0])
        self.dt_last = 0.0
        n = x0.shape[0]
        self.bank = []
        for _ in model.q_modes:
            kf = KalmanFilter(dim_x=n, dim_z=AXES)
            kf.x, kf.P = np.array(x0, dtype=float), np.array(P0, dtype=float)
            kf.H = position_H(model.order)
            self.bank.append(kf)

    def advance(self, z: FloatArray | None, R: FloatArray | None, dt: float) -> None:
        F = full_matrix(self.model.F1(dt))
        unit = full_matrix(self.model.unit1(dt))
        for q, kf in zip(self.model.q_modes, self.bank, strict=True):
            kf.predict(F=F, Q=q * unit)
        if z is not None and R is not None:
            ll = np.empty(len(self.bank))
            for m, kf in enumerate(self.bank):
                kf.update(z, R=R)
                (a, b), (c, d) = kf.S.tolist()
                y0, y1 = kf.y.tolist()
                det = a * d - b * c
                ll[m] = -0.5 * (math.log(det) + (d * y0 * y0 - (b + c) * y0 * y1
                                                 + a * y1 * y1) / det)
            self.mu = mode_weights(self.mu, ll)
        self.mu = mode_transition(self.mu, self.model.leave_probability(dt))
        self.q_last = float(level_of(self.mu, self.q_modes))
        self.dt_last = dt

    def inflation(self) -> FloatArray:
        """The per-axis covariance the step's final gains: (q - q_modes[0]) times the
        model's unit noise over the step (`cv_unit`, `ca_unit`)."""
        return (self.q_last - float(self.q_modes[0])) * self.model.unit1(self.dt_last)
