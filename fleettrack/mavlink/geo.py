"""The run's local ENU frame (east, north, up; metres) around a home point (WGS84).

Geodetic positions travel on the wire as MAVLink does (degE7); the core works in
this frame. Conversions use pymap3d on the WGS84 ellipsoid; `alt_m` is the
height the conversion treats as ellipsoidal. For the 2-D tracking problem the
choice of altitude datum only shifts "up" and changes east/north by far less
than a millimetre over a few kilometres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pymap3d


@dataclass(frozen=True, slots=True)
class Home:
    """Origin of the local ENU frame."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"Home.{name} must be finite, got {getattr(self, name)!r}")
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValueError(f"Home.lat_deg out of range: {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"Home.lon_deg out of range: {self.lon_deg}")

    def to_enu(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """Geodetic point -> (east_m, north_m, up_m) relative to this home."""
        e, n, u = pymap3d.geodetic2enu(
            lat_deg, lon_deg, alt_m, self.lat_deg, self.lon_deg, self.alt_m
        )
        return float(e), float(n), float(u)

    def from_enu(
        self, east_m: float, north_m: float, up_m: float = 0.0
    ) -> tuple[float, float, float]:
        """Local ENU point -> (lat_deg, lon_deg, alt_m)."""
        lat, lon, alt = pymap3d.enu2geodetic(
            east_m, north_m, up_m, self.lat_deg, self.lon_deg, self.alt_m
        )
        return float(lat), float(lon), float(alt)
