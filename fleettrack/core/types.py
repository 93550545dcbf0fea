"""Values that travel between the pieces of the core: frozen, validated nouns.

Positions are in the local ENU frame around the run's home point, metres;
times are simulation seconds (`t_s`), the one clock of a run.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IndexArray = NDArray[np.intp]

FINAL_STAGE = 255
"""`Estimate.stage` of a step's published (final) estimate; 0..254 are consensus rounds."""


class FaultKind(enum.IntEnum):
    """What a verdict or a fault label is about (wire values of the dialect's enum)."""

    LOC = 1  # follower lost its target observations
    CN = 2  # link from a neighbour cut
    SENSOR = 3  # a follower's own observations are wrong (bias, drift, stuck, ...)
    INTERMITTENT = 4  # observations lost at random (Bernoulli or bursts)
    PROCESS = 5  # a process died or restarted
    TRACK = 6  # a follower's estimate no longer explains its observations: re-initialised


class VerdictState(enum.IntEnum):
    DETECTED = 1
    CLEARED = 2


def _finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")


@dataclass(frozen=True, slots=True)
class Observation:
    """One target-position observation delivered to a follower."""

    t_s: float
    z_m: tuple[float, float]  # (east, north)
    var_m2: tuple[float, float]  # sensor variance per axis

    def __post_init__(self) -> None:
        _finite("t_s", self.t_s)
        for v in self.z_m:
            _finite("z_m", v)
        for v in self.var_m2:
            _finite("var_m2", v)
            if v <= 0:
                raise ValueError(f"var_m2 must be positive, got {self.var_m2}")


@dataclass(frozen=True, slots=True, eq=False)
class Estimate:
    """A follower's state estimate with its full covariance.

    `stage` is FINAL_STAGE for the step's published estimate and the round
    number for a consensus message. With `information` set (the consensus
    messages of information-weighted fusion), `x` and `P` hold the information
    contribution instead: the vector Y x and the matrix Y, the inverse of the
    contribution's covariance.
    """

    uav: int
    t_s: float
    stage: int
    x: FloatArray
    P: FloatArray
    information: bool = False

    def __post_init__(self) -> None:
        x, P = self.x, self.P
        n = x.shape[0]
        if x.ndim != 1 or P.shape != (n, n):
            raise ValueError(f"x {x.shape} and P {P.shape} do not fit")
        if not 0 <= self.stage <= FINAL_STAGE:
            raise ValueError(f"stage must be 0..255, got {self.stage}")
        # one sum: any NaN or infinity makes it non-finite (plain floats: cheaper than numpy's)
        if not math.isfinite(self.t_s + sum(x.tolist()) + sum(P.ravel().tolist())):
            _finite("t_s", self.t_s)
            if np.all(np.isfinite(x)) and np.all(np.isfinite(P)):
                return  # finite entries whose sum overflowed
            raise ValueError("estimate holds a non-finite value")

    @property
    def is_final(self) -> bool:
        return self.stage == FINAL_STAGE


@functools.cache
def upper_triangle(n: int) -> tuple[IndexArray, IndexArray]:
    """Row and column indexes of an n x n matrix's upper triangle, row by row:
    (0,0) (0,1) ... (0,n-1) (1,1) ... (n-1,n-1), the order FLEET_ESTIMATE carries."""
    rows, cols = np.triu_indices(n)
    return rows.astype(np.intp, copy=False), cols.astype(np.intp, copy=False)


@functools.cache
def symmetric_index(n: int) -> IndexArray:
    """For each entry of a symmetric n x n matrix, its place in the upper triangle."""
    place = {(int(i), int(j)): k for k, (i, j) in enumerate(zip(*upper_triangle(n), strict=True))}
    return np.array([[place[min(i, j), max(i, j)] for j in range(n)] for i in range(n)],
                    dtype=np.intp)


@dataclass(frozen=True, slots=True, eq=False)
class Contribution:
    """A consensus round's message under information-weighted fusion, packed.

    What a follower shares in an ICF round is its information contribution: the
    vector Y x and the matrix Y. `values` holds it as FLEET_ESTIMATE carries it
    in information form: Y x (`dim` values), then Y's upper triangle row by row
    (`upper_triangle`). A round's arithmetic, a weighted average entry by entry,
    runs on the values as they are, without building arrays; `x` and `P` give
    the vector and the symmetric matrix, so it reads like an Estimate with
    `information` set.
    """

    uav: int
    t_s: float
    stage: int
    dim: int
    values: tuple[float, ...]

    information: ClassVar[bool] = True
    is_final: ClassVar[bool] = False

    def __post_init__(self) -> None:
        n = self.dim
        if len(self.values) != n + n * (n + 1) // 2:
            raise ValueError(f"a contribution of dimension {n} has {n + n * (n + 1) // 2} "
                             f"values, got {len(self.values)}")
        if not 0 <= self.stage < FINAL_STAGE:
            raise ValueError(f"a contribution's stage must be 0..{FINAL_STAGE - 1}, "
                             f"got {self.stage}")
        try:  # one sum: NaN or infinity makes it non-finite (or raises, for inf - inf)
            finite = math.isfinite(self.t_s + math.fsum(self.values))
        except (OverflowError, ValueError):
            finite = False
        if not finite and not all(map(math.isfinite, (self.t_s, *self.values))):
            raise ValueError("contribution holds a non-finite value")

    @property
    def x(self) -> FloatArray:
        """The information vector Y x."""
        return np.array(self.values[: self.dim])

    @property
    def P(self) -> FloatArray:  # noqa: N802 - the Estimate's name
        """The information matrix Y, symmetric."""
        Y: FloatArray = np.array(self.values[self.dim:])[symmetric_index(self.dim)]
        return Y


@dataclass(frozen=True, slots=True)
class Verdict:
    """An FDI decision: `reporter` says `subject` (and `peer`, for CN) has `kind` at `t_s`.

    For LOC and SENSOR the subject is the follower itself; for CN the subject is
    the reporter and `peer` the neighbour it no longer hears.
    """

    t_s: float
    reporter: int
    kind: FaultKind
    state: VerdictState
    subject: int
    peer: int = 0
    statistic: float = 0.0


@dataclass(frozen=True, slots=True)
class Setpoint:
    """Where a follower should be: its formation slot around the estimate."""

    t_s: float
    position_m: tuple[float, float]
    velocity_mps: tuple[float, float]


@dataclass(frozen=True, slots=True)
class Detection:
    """A detection of the target relative to the vehicle, in the local frame at `t_s`.

    `bearing_rad` is the azimuth of the line of sight, clockwise from north (as NED
    yaw); `elevation_rad` its angle above the horizontal (None: not measured);
    `range_m` the slant range (None: not measured), each with its noise variance.
    `vehicle_m` is the vehicle's own position (east, north, up) at the detection's time,
    from its autopilot. The track's state is horizontal, so an elevation says something
    only when the target's height `target_up_m` is known (a ground target); without it
    the elevation is not fused, and a range is taken at the vehicle's own height.
    A body-frame detection becomes one of these with the vehicle's attitude
    (`core.bearing.from_body`).
    """

    t_s: float
    vehicle_m: tuple[float, float, float]
    bearing_rad: float
    bearing_var_rad2: float
    elevation_rad: float | None = None
    elevation_var_rad2: float = 0.0
    range_m: float | None = None
    range_var_m2: float = 0.0
    target_up_m: float | None = None

    def __post_init__(self) -> None:
        _finite("t_s", self.t_s)
        for v in self.vehicle_m:
            _finite("vehicle_m", v)
        _finite("bearing_rad", self.bearing_rad)
        if not self.bearing_var_rad2 > 0 or not math.isfinite(self.bearing_var_rad2):
            raise ValueError(f"bearing_var_rad2 must be positive, got {self.bearing_var_rad2}")
        if self.elevation_rad is not None:
            _finite("elevation_rad", self.elevation_rad)
            if not self.elevation_var_rad2 > 0 or not math.isfinite(self.elevation_var_rad2):
                raise ValueError("elevation_var_rad2 must be positive with an elevation, "
                                 f"got {self.elevation_var_rad2}")
        if self.range_m is not None:
            _finite("range_m", self.range_m)
            if self.range_m < 0:
                raise ValueError(f"range_m must be >= 0, got {self.range_m}")
            if not self.range_var_m2 > 0 or not math.isfinite(self.range_var_m2):
                raise ValueError("range_var_m2 must be positive with a range, "
                                 f"got {self.range_var_m2}")
        if self.target_up_m is not None:
            _finite("target_up_m", self.target_up_m)


ObservationKind = str
"""What a fusion rule may say it takes: "position" (`Observation`) or "relative"
(`Detection`)."""


def kind_of(observation: Observation | Detection) -> ObservationKind:
    return "relative" if isinstance(observation, Detection) else "position"
