"""Physical limits on every number that enters: one table, one home for each fact.

Finite is not enough: a value of 1e39 is finite and kills a float32 field; a state of
1e30 is finite and poisons every filter it is fused into. Every number that comes in
(a neighbour's estimate, a live fault command, a scenario value) is checked against
its row here, and refused with one line naming the field and its allowed range.

`LIMITS` is the table. `check(name, value)` refuses a value outside its row's range;
`Limit.describe()` says the range in words. Neighbour messages are checked by
`implausible` (their state within the position and speed rows, their covariance
positive definite with variances within their row, their time not ahead of the
step), which the follower's admission (`core.admission`) calls before fusion.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Limit:
    """The allowed range [lo, hi] of one kind of number (open at lo with `lo_open`)."""

    lo: float
    hi: float
    unit: str = ""
    lo_open: bool = False

    def contains(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        if value < self.lo or (self.lo_open and value == self.lo):
            return False
        return value <= self.hi

    def describe(self) -> str:
        left = "(" if self.lo_open else "["
        unit = f" {self.unit}" if self.unit else ""
        return f"{left}{self.lo:g}, {self.hi:g}]{unit}"


POSITION_MAX_M = 1e6
"""Local ENU coordinates stay within 1000 km of home (far beyond any flat-earth use)."""
ALTITUDE_MAX_M = 1e5
"""100 km, either sign: a setpoint's local z or global altitude, an observed height."""
SPEED_MAX_MPS = 1e3
ACCEL_MAX_MPS2 = 1e3
"""A setpoint's acceleration, per axis (about 100 g)."""
VARIANCE_MAX_M2 = 1e12
"""A variance of (1000 km)^2: beyond it the estimate says nothing."""
INFORMATION_MAX = 1e18
"""An information (inverse variance) entry: a variance of at least 1e-18 m^2 (a long run
without process noise shrinks a filter's variances with every step)."""
AHEAD_MAX_S = 1.0
"""A neighbour's message may be stamped at most this far (or two steps, if longer) ahead
of the follower's step: lockstep keeps neighbours within a step, a free clock within a
few; a message from further ahead is forged or from a broken clock."""

LIMITS: dict[str, Limit] = {
    # state and its uncertainty (neighbour estimates, scenario priors, observations)
    "position_m": Limit(-POSITION_MAX_M, POSITION_MAX_M, "m"),
    "velocity_mps": Limit(-SPEED_MAX_MPS, SPEED_MAX_MPS, "m/s"),
    "variance_m2": Limit(0.0, VARIANCE_MAX_M2, "m^2 (or (m/s)^2)", lo_open=True),
    "information": Limit(0.0, INFORMATION_MAX, "1/m^2", lo_open=True),
    # live fault commands and scenario faults
    "bias_m": Limit(-1e4, 1e4, "m"),
    "drift_mps": Limit(-1e2, 1e2, "m/s"),
    "noise_factor": Limit(1.0, 1e6),
    "probability": Limit(0.0, 1.0),
    "fault_duration_s": Limit(0.0, 1e6, "s", lo_open=True),
    # scenario
    "dt_s": Limit(1e-3, 10.0, "s"),
    "duration_s": Limit(0.0, 1e6, "s", lo_open=True),
    "time_s": Limit(0.0, 1e6, "s"),
    "radius_m": Limit(0.0, 1e4, "m"),
    "range_m": Limit(0.0, 1e5, "m", lo_open=True),
    "q_a": Limit(0.0, 100.0, "m^2/s^3"),
    "q_m2": Limit(0.0, 1e6, "m^2"),
    "sigma_m": Limit(1e-3, 1e4, "m"),
    "init_sigma_m": Limit(1e-3, 1e5, "m"),
    "init_sigma_mps": Limit(1e-3, 1e3, "m/s"),
    "home_alt_m": Limit(-500.0, 1e5, "m"),
    "altitude_m": Limit(-1e4, ALTITUDE_MAX_M, "m"),  # an observed target's (ellipsoid height)
    "alpha": Limit(1e-12, 0.5),
    "timeout_s": Limit(0.0, 1e4, "s", lo_open=True),
    "latency_ms": Limit(0.0, 6e4, "ms"),
    "max_gap_s": Limit(0.0, 1e6, "s", lo_open=True),
}
"""Every physical range the project checks against, by the kind of number."""

DESCRIPTION_MAX_CHARS = 10_000
NAME_MAX_CHARS = 100
NAME_FORBIDDEN = ("/", "\\", "\0")
"""A scenario's name names its run directory: no separators, no NUL, not "." or ".."."""
FLOATS_PER_FOLLOWER_STEP = 40
"""What a study holds per follower and step, in float64s (state, covariance, observations,
link decisions, errors): about what the batch engine and a run's score allocate."""
FLOATS_KEPT_PER_RUN = 5
"""What a Monte Carlo study keeps of each run per follower and step (its scores)."""
MEMORY_MAX_BYTES = 4 * 2**30
"""The most a scenario's steps x followers x runs may ask for (4 GiB): beyond it a run
would not fit beside the rest of a fleet on a small machine; refused with the number."""


def finite_number(value: object) -> bool:
    """A real, finite number that fits a float: not a bool, NaN, an infinity, or an
    integer too large for a float (JSON and TOML integers may have hundreds of digits)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def shown(value: object, limit: int = 40) -> str:
    """`repr(value)`, cut to `limit` characters (a 4000-digit integer stays one short line)."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def check(name: str, value: float, kind: str | None = None) -> float:
    """`value` if it lies in `LIMITS[kind or name]`, else ValueError "name: must be in ...".
    Booleans, non-numbers and integers too large for a float are refused too."""
    limit = LIMITS[kind or name]
    if not finite_number(value):
        raise ValueError(f"{name}: must be a finite number in {limit.describe()}, "
                         f"got {shown(value)}")
    if not limit.contains(float(value)):
        raise ValueError(f"{name}: must be in {limit.describe()}, got {shown(value)}")
    return float(value)


def check_name(name: str, value: str) -> str:
    """A run name: short, printable, no path separator or NUL, not "." or ".."."""
    if len(value) > NAME_MAX_CHARS:
        raise ValueError(f"{name}: must be at most {NAME_MAX_CHARS} characters, "
                         f"got {len(value)}")
    bad = [c for c in NAME_FORBIDDEN if c in value]
    if bad or value.strip(".") == "" or not value.isprintable():
        raise ValueError(f"{name}: must be printable, without '/', '\\' or NUL and not "
                         f"'.' or '..', got {value[:40]!r}")
    return value


# --- neighbour messages: plausible state, covariance and time ------------------


def cholesky(a: Sequence[float], n: int) -> list[float] | None:
    """The lower Cholesky factor (row-major, n x n) of the symmetric matrix whose upper
    triangle is `a` (row by row), or None unless it is positive definite. Plain floats:
    a neighbour's 2x2 or 4x4 matrix costs a few microseconds, no arrays."""
    full = [0.0] * (n * n)
    k = 0
    for i in range(n):
        for j in range(i, n):
            full[i * n + j] = full[j * n + i] = a[k]
            k += 1
    L = [0.0] * (n * n)
    for i in range(n):
        for j in range(i + 1):
            s = full[i * n + j]
            for m in range(j):
                s -= L[i * n + m] * L[j * n + m]
            if i == j:
                if not s > 0.0:  # NaN too
                    return None
                L[i * n + i] = math.sqrt(s)
            else:
                L[i * n + j] = s / L[j * n + j]
    return L


def _solve(L: list[float], n: int, b: Sequence[float]) -> list[float]:
    """x with L L' x = b."""
    y = [0.0] * n
    for i in range(n):
        s = b[i]
        for m in range(i):
            s -= L[i * n + m] * y[m]
        y[i] = s / L[i * n + i]
    x = [0.0] * n
    for i in reversed(range(n)):
        s = y[i]
        for m in range(i + 1, n):
            s -= L[m * n + i] * x[m]
        x[i] = s / L[i * n + i]
    return x


def _diagonal(upper: Sequence[float], n: int) -> list[float]:
    out, k = [], 0
    for i in range(n):
        out.append(upper[k])
        k += n - i
    return out


def implausible_state(x: Sequence[float], upper: Sequence[float], information: bool
                      ) -> str | None:
    """Why a state (x, and its covariance's upper triangle) cannot be a real estimate, or
    None. Information form: x is Y x and `upper` is Y; the state is Y^-1 (Y x)."""
    n = len(x)
    L = cholesky(upper, n)
    if L is None:
        return "covariance not positive definite" if not information else \
            "information matrix not positive definite"
    row = LIMITS["information" if information else "variance_m2"]
    if not all(row.contains(v) for v in _diagonal(upper, n)):
        return f"{'information' if information else 'variance'} outside {row.describe()}"
    state = _solve(L, n, x) if information else list(x)
    pos, vel = LIMITS["position_m"], LIMITS["velocity_mps"]
    if not all(pos.contains(v) for v in state[:2]):  # [east, north (, v_east, v_north)]
        return f"position outside {pos.describe()}"
    if not all(vel.contains(v) for v in state[2:]):
        return f"velocity outside {vel.describe()}"
    return None


def implausible_observations(values: Sequence[Sequence[float]]) -> str | None:
    """Why relayed observations (z east, z north, var east, var north) cannot be real."""
    pos, var = LIMITS["position_m"], LIMITS["variance_m2"]
    for z0, z1, v0, v1 in values:
        if not (pos.contains(z0) and pos.contains(z1)):
            return f"observation outside {pos.describe()}"
        if not (var.contains(v0) and var.contains(v1)):
            return f"observation variance outside {var.describe()}"
    return None


def implausible_sums(values: Sequence[float]) -> str | None:
    """Why information sums, in fours (sum z e/v e, sum z n/v n, sum 1/v e, sum 1/v n),
    cannot be real: a number not finite, or a negative information."""
    for i, v in enumerate(values):
        if not math.isfinite(v):
            return "an information sum is not finite"
        if i % 4 >= 2 and v < 0.0:
            return "a negative information sum"
    return None


def ahead_max_s(dt_s: float) -> float:
    """How far ahead of a follower's step a neighbour's message may be stamped."""
    return max(AHEAD_MAX_S, 2.0 * dt_s)
