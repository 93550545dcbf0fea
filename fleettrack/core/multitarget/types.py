"""The nouns of multi-target tracking: one sensor's scan, and a track.

Positions are local ENU metres, as everywhere in the core. A scan's rows
carry no identity: which target (or clutter) made a detection is for the
tracker to decide.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from fleettrack.core.types import FloatArray


@dataclass(frozen=True, slots=True, eq=False)
class Scan:
    """One follower's detections at one instant: an (m, 2) array, m >= 0.

    `R` is the position noise covariance of every detection (2 x 2);
    `p_detect` and `clutter_density` (false detections per m^2 per scan)
    are what the sensor says of itself, for the tracker's likelihoods.
    """

    t_s: float
    z: FloatArray
    R: FloatArray
    p_detect: float = 1.0
    clutter_density: float = 0.0

    def __post_init__(self) -> None:
        if self.z.ndim != 2 or self.z.shape[1] != 2:
            raise ValueError(f"a scan's detections are an (m, 2) array, got {self.z.shape}")
        if self.R.shape != (2, 2):
            raise ValueError(f"a scan's R is 2 x 2, got {self.R.shape}")
        if not np.all(np.isfinite(self.z)) or not np.all(np.isfinite(self.R)):
            raise ValueError("a scan holds a non-finite value")
        if not 0.0 < self.p_detect <= 1.0:
            raise ValueError(f"p_detect must lie in (0, 1], got {self.p_detect}")
        if self.clutter_density < 0.0:
            raise ValueError(f"clutter_density must be >= 0, got {self.clutter_density}")


class TrackStatus(enum.IntEnum):
    TENTATIVE = 1  # born from detections, not yet confirmed (M of N)
    CONFIRMED = 2  # reported, fused with the neighbours' and scored


@dataclass(frozen=True, slots=True, eq=False)
class Track:
    """One follower's estimate of one target, under an id the fleet agrees on.

    `x` and `P` are the state and its covariance in the motion model's
    layout; `t_s` is the time they hold for.
    """

    track_id: int
    t_s: float
    x: FloatArray
    P: FloatArray
    status: TrackStatus = TrackStatus.TENTATIVE

    def __post_init__(self) -> None:
        n = self.x.shape[0]
        if self.x.ndim != 1 or self.P.shape != (n, n):
            raise ValueError(f"x {self.x.shape} and P {self.P.shape} do not fit")
        if self.track_id < 0:
            raise ValueError(f"track_id must be >= 0, got {self.track_id}")

    @property
    def position(self) -> FloatArray:
        return self.x[:2]
