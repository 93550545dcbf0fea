"""The measurement model of a relative detection (`types.Detection`). Pure.

The state is the track's horizontal one (east, north, then their derivatives); the
measurement is the line of sight from the vehicle: its azimuth, and its elevation and
slant range when the detection has them (`measured`). `h` is the model, `jacobian` its
derivative with respect to the state, `residual` the difference of two measurements
with the angles wrapped to (-pi, pi]: what filterpy's ExtendedKalmanFilter.update takes
(`kalman.TrackFilter.update_detection`). The information a detection adds, linearized
at the prediction x, is H' R^-1 (z - h(x) + H x): an EKF update is that update.
"""

from __future__ import annotations

import math

import numpy as np

from fleettrack.core.types import Detection, FloatArray

MIN_RANGE_M = 0.1
"""Closer than this the line of sight has no direction: the Jacobian is held at it."""


def measured(det: Detection) -> tuple[FloatArray, FloatArray]:
    """(z, R): the components the detection carries, in order azimuth, elevation (with a
    known target height), range."""
    z = [det.bearing_rad]
    var = [det.bearing_var_rad2]
    if det.elevation_rad is not None and det.target_up_m is not None:
        z.append(det.elevation_rad)
        var.append(det.elevation_var_rad2)
    if det.range_m is not None:
        z.append(det.range_m)
        var.append(det.range_var_m2)
    return np.array(z), np.diag(var)


def _geometry(x: FloatArray, det: Detection) -> tuple[float, float, float]:
    de = float(x[0]) - det.vehicle_m[0]
    dn = float(x[1]) - det.vehicle_m[1]
    du = 0.0 if det.target_up_m is None else det.target_up_m - det.vehicle_m[2]
    return de, dn, du


def h(x: FloatArray, det: Detection) -> FloatArray:
    """The measurement the state x predicts (the components `measured` gives)."""
    de, dn, du = _geometry(x, det)
    rh = math.hypot(de, dn)
    out = [math.atan2(de, dn)]
    if det.elevation_rad is not None and det.target_up_m is not None:
        out.append(math.atan2(du, rh))
    if det.range_m is not None:
        out.append(math.sqrt(rh * rh + du * du))
    return np.array(out)


def jacobian(x: FloatArray, det: Detection) -> FloatArray:
    """dh/dx at x: the rows of `h`, zero on every derivative of the position."""
    de, dn, du = _geometry(x, det)
    rh2 = max(de * de + dn * dn, MIN_RANGE_M**2)
    rh = math.sqrt(rh2)
    rows = [(dn / rh2, -de / rh2)]  # d atan2(de, dn) / d(e, n)
    r2 = rh2 + du * du
    if det.elevation_rad is not None and det.target_up_m is not None:
        k = -du / (r2 * rh)  # d atan2(du, rh) / d rh, times d rh / d(e, n)
        rows.append((k * de, k * dn))
    if det.range_m is not None:
        r = math.sqrt(r2)
        rows.append((de / r, dn / r))
    H = np.zeros((len(rows), x.shape[0]))
    H[:, :2] = rows
    return H


def residual(a: FloatArray, b: FloatArray) -> FloatArray:
    """a - b, the angles (the first, and the elevation when there is one) wrapped."""
    d: FloatArray = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    d[0] = wrap(float(d[0]))
    return d


def wrap(angle_rad: float) -> float:
    """The angle in (-pi, pi]."""
    a = math.remainder(angle_rad, 2.0 * math.pi)
    return math.pi if a == -math.pi else a


def line_of_sight(vehicle_m: tuple[float, float, float], target_m: tuple[float, float, float]
                  ) -> tuple[float, float, float]:
    """(azimuth, elevation, slant range) from the vehicle to a target, local frame."""
    de, dn, du = (t - v for t, v in zip(target_m, vehicle_m, strict=True))
    rh = math.hypot(de, dn)
    return math.atan2(de, dn), math.atan2(du, rh), math.sqrt(rh * rh + du * du)


def _rotation(roll: float, pitch: float, yaw: float) -> FloatArray:
    """Body FRD to local NED (ZYX Euler angles, as MAVLink's ATTITUDE)."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch),
                              math.sin(pitch), math.cos(yaw), math.sin(yaw))
    return np.array([
        [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
        [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
        [-sp, sr * cp, cr * cp],
    ])


def from_body(angle_x: float, angle_y: float, attitude_rad: tuple[float, float, float]
              ) -> tuple[float, float]:
    """(azimuth, elevation) in the local frame of a body-frame detection.

    `angle_x`, `angle_y` are LANDING_TARGET's: the target's angular offsets in the
    sensor's x (right) and y (down) image axes, for a forward-looking sensor along the
    body x axis: the ray in body FRD is (1, tan angle_x, tan angle_y). `attitude_rad` is
    (roll, pitch, yaw) from the vehicle's ATTITUDE.
    """
    ray = _rotation(*attitude_rad) @ np.array([1.0, math.tan(angle_x), math.tan(angle_y)])
    n, e, d = ray.tolist()
    return math.atan2(e, n), math.atan2(-d, math.hypot(n, e))


def to_body(azimuth_rad: float, elevation_rad: float,
            attitude_rad: tuple[float, float, float]) -> tuple[float, float]:
    """The inverse of `from_body`: LANDING_TARGET's (angle_x, angle_y) of a line of sight
    (ValueError when it lies behind the sensor's image plane)."""
    ce = math.cos(elevation_rad)
    ned = np.array([ce * math.cos(azimuth_rad), ce * math.sin(azimuth_rad),
                    -math.sin(elevation_rad)])
    f, r, d = (_rotation(*attitude_rad).T @ ned).tolist()
    if f <= 0:
        raise ValueError("the line of sight is behind the sensor")
    return math.atan(r / f), math.atan(d / f)
