"""Target motion models, 2-D, axis-separable.

Both models move east and north independently with the same per-axis
dynamics, so each is defined by a per-axis block (`F1`, `Q1`, `u1`) and the
full matrices are built from it. The full state is ordered by derivative:
CV `[x, y, vx, vy]`, LTI `[x, y]`; position is always the first two entries.

Time is an argument: every matrix is a function of the step `dt`.

Manoeuvring targets (stops, reversals, turns at up to 3 m/s^2) use the CV model
with a manoeuvre-sized white-acceleration PSD (`q_a` about 1 m^2/s^3, set in the
scenario) rather than an IMM. Measured on scenarios/manoeuvre.toml with one
centralized filter over all eight followers' observations (100 runs): CV with
q_a = 1 gives 0.707 m at 10 Hz and 1.99 m at 1 Hz; a full two-mode IMM (CV
q_a 0.001 and 3.0, mean sojourn 10 s) 0.640 m and 1.90 m (best of five
settings), i.e. 10 % and 5 % better. The fleet's gap to its own centralized
reference is about as large (ICF, 1.07x), and an IMM would have to fuse mode
probabilities too (one more exchanged quantity per round). So the fused estimate
stays one Gaussian per follower, ICF fuses it as for the paper's target, and the
centralized reference (`evaluation.batch.centralized_err2`) runs the same CV
model over every delivered observation: "x centralized" compares like with like.
A new model is one more class with this interface (and its per-axis closed
form in `evaluation.algebra` for the batch engine), chosen in `Scenario.model`.
"""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass
from typing import Protocol, cast

import numpy as np

from fleettrack.core.types import FloatArray

AXES = 2


class MotionModel(Hashable, Protocol):
    """What a filter needs from a motion model."""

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
