"""The run's local ENU frame (east, north, up; metres) around a home point (WGS84).

Geodetic positions travel on the wire as MAVLink does (degE7); the core works in
this frame. Conversions are exact WGS84 ECEF rotations written out with `math`
(pymap3d, the reference the tests hold them to, costs ~100 µs per point, which
the simulator pays tens of times per step); `alt_m` is the
height the conversion treats as ellipsoidal. For the 2-D tracking problem the
choice of altitude datum only shifts "up" and changes east/north by far less
than a millimetre over a few kilometres.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

_A = 6378137.0  # WGS84 semi-major axis, m
_F = 1.0 / 298.257223563
_B = _A * (1.0 - _F)
_E2 = _F * (2.0 - _F)  # first eccentricity squared
_EP2 = _E2 / (1.0 - _E2)  # second eccentricity squared


def _ecef(lat: float, lon: float, h: float) -> tuple[float, float, float]:
    """Geodetic (radians, m) -> ECEF (m)."""
    sl, cl = math.sin(lat), math.cos(lat)
    n = _A / math.sqrt(1.0 - _E2 * sl * sl)
    return (n + h) * cl * math.cos(lon), (n + h) * cl * math.sin(lon), (n * (1.0 - _E2) + h) * sl


def _geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """ECEF (m) -> geodetic (radians, m): Bowring's formula, iterated to convergence."""
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    beta = math.atan2(z * _A, p * _B)
    lat = 0.0
    for _ in range(4):
        sb, cb = math.sin(beta), math.cos(beta)
        lat = math.atan2(z + _EP2 * _B * sb**3, p - _E2 * _A * cb**3)
        beta_next = math.atan2((1.0 - _F) * math.sin(lat), math.cos(lat))
        if abs(beta_next - beta) < 1e-15:
            break
        beta = beta_next
    sl = math.sin(lat)
    n = _A / math.sqrt(1.0 - _E2 * sl * sl)
    cl = math.cos(lat)
    h = p / cl - n if abs(cl) > 1e-12 else abs(z) - _B
    return lat, lon, h


@functools.lru_cache(maxsize=64)
def _frame(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, ...]:
    """A home point's rotation (sin and cos of its latitude and longitude) and ECEF
    position, worked out once per home rather than at every conversion."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    return (math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon), *_ecef(lat, lon, alt_m))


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
        x, y, z = _ecef(math.radians(lat_deg), math.radians(lon_deg), alt_m)
        sl, cl, so, co, x0, y0, z0 = _frame(self.lat_deg, self.lon_deg, self.alt_m)
        dx, dy, dz = x - x0, y - y0, z - z0
        e = -so * dx + co * dy
        n = -sl * co * dx - sl * so * dy + cl * dz
        u = cl * co * dx + cl * so * dy + sl * dz
        return e, n, u

    def from_enu(
        self, east_m: float, north_m: float, up_m: float = 0.0
    ) -> tuple[float, float, float]:
        """Local ENU point -> (lat_deg, lon_deg, alt_m)."""
        sl, cl, so, co, x0, y0, z0 = _frame(self.lat_deg, self.lon_deg, self.alt_m)
        x = x0 - so * east_m - sl * co * north_m + cl * co * up_m
        y = y0 + co * east_m - sl * so * north_m + cl * so * up_m
        z = z0 + cl * north_m + sl * up_m
        lat, lon, h = _geodetic(x, y, z)
        return math.degrees(lat), math.degrees(lon), h
