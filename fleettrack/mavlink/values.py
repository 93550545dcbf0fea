"""The values a message may carry: time and number conversions to wire types, and the
table of checks `Codec.decode` applies to what it admits (`VALUE_CHECKS`, by message id).

A check takes the decoded message (pymavlink's object or a light frame) and says whether
the fields the project consumes are finite and in range; a message that fails is counted
`bad_value` and dropped, never raised on.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleettrack.core.limits import (
    ACCEL_MAX_MPS2,
    ALTITUDE_MAX_M,
    LIMITS,
    POSITION_MAX_M,
    SPEED_MAX_MPS,
)
from fleettrack.core.types import FINAL_STAGE, FaultKind, VerdictState
from fleettrack.mavlink import framing
from fleettrack.mavlink.enums import FaultAction
from fleettrack.mavlink.generated import fleettrack as dialect

FLT_MAX = float(np.finfo(np.float32).max)


# --- time ---


def s_to_usec(t_s: float) -> int:
    """Simulation seconds -> integer microseconds (rounded)."""
    if not math.isfinite(t_s) or t_s < 0:
        raise ValueError(f"time must be finite and >= 0, got {t_s!r}")
    return round(t_s * 1_000_000)


def usec_to_s(t_usec: int) -> float:
    return t_usec / 1_000_000


def s_to_ms(t_s: float) -> int:
    if not math.isfinite(t_s) or t_s < 0:
        raise ValueError(f"time must be finite and >= 0, got {t_s!r}")
    return round(t_s * 1000)



# --- numbers into wire types (ValueError naming the field) ---


def uint(name: str, value: int, bits: int) -> int:
    if not isinstance(value, int | np.integer) or not 0 <= value < (1 << bits):
        raise ValueError(f"{name} must be an integer 0..{(1 << bits) - 1}, got {value!r}")
    return int(value)


def f32(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or abs(value) > FLT_MAX:
        raise ValueError(f"{name} must be finite and fit a float32, got {value!r}")
    return value


def deg_e7(name: str, deg: float, limit: float) -> int:
    if not math.isfinite(deg) or abs(deg) > limit:
        raise ValueError(f"{name} must be within ±{limit} degrees, got {deg!r}")
    return round(deg * 1e7)



# --- value checks applied by decode ---


def finite(*values: float) -> bool:
    try:
        # any NaN or infinity makes the sum non-finite; fsum raises on inf - inf
        if math.isfinite(math.fsum(values)):
            return True
    except (OverflowError, ValueError):
        pass
    return all(math.isfinite(v) for v in values)


def _lat_lon_ok(lat_e7: int, lon_e7: int) -> bool:
    return abs(lat_e7) <= 900_000_000 and abs(lon_e7) <= 1_800_000_000


_ALTITUDE = LIMITS["altitude_m"]
_VARIANCE_MAX = LIMITS["variance_m2"].hi


def _check_follow_target(m: Any) -> bool:
    """Position on the globe, a physical altitude, variances (<= 0: unknown) in range."""
    return (_lat_lon_ok(m.lat, m.lon) and finite(m.alt, *m.position_cov)
            and _ALTITUDE.contains(m.alt) and max(m.position_cov) <= _VARIANCE_MAX)


def _check_global_position_int(m: Any) -> bool:
    return _lat_lon_ok(m.lat, m.lon)


def _check_estimate(m: Any) -> bool:
    return m.dim in (2, 4) and finite(*m.x, *m.cov)


_FAULT_KINDS = frozenset(k.value for k in FaultKind)
_VERDICT_STATES = frozenset(s.value for s in VerdictState)
_FAULT_ACTIONS = frozenset(a.value for a in FaultAction)


def _check_verdict(m: Any) -> bool:
    return (
        m.kind in _FAULT_KINDS
        and m.state in _VERDICT_STATES
        and finite(m.statistic)
    )


def _check_truth(m: Any) -> bool:
    return finite(*m.x, m.home_alt) and _lat_lon_ok(m.home_lat, m.home_lon)


def _check_fault_command(m: Any) -> bool:
    return (
        m.action in _FAULT_ACTIONS
        and m.kind in _FAULT_KINDS
        and finite(m.value_x, m.value_y)
    )


@dataclass(frozen=True, slots=True)
class SetpointLimits:
    """What a position target may ask of a simulated or real multicopter, per axis.

    Far beyond any flight (a fleet flies within a few km of home at tens of m/s), well
    inside what the vehicle model computes with: a setpoint outside is refused
    (`bad_value`), never flown. NaN or infinity is outside every range."""

    local_xy_m: float = POSITION_MAX_M  # SET_POSITION_TARGET_LOCAL_NED x, y
    alt_m: float = ALTITUDE_MAX_M  # local z and global alt, either sign
    speed_mps: float = SPEED_MAX_MPS  # each of vx, vy, vz
    accel_mps2: float = ACCEL_MAX_MPS2  # each of afx, afy, afz
    yaw_rad: float = 1e3  # yaw and yaw_rate (rad/s), when the type mask uses them


SETPOINT_LIMITS = SetpointLimits()

_IGNORE_YAW = 0x400  # POSITION_TARGET_TYPEMASK_YAW_IGNORE
_IGNORE_YAW_RATE = 0x800  # POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


def _within(limit: float, *values: float) -> bool:
    # `not abs(v) <= limit` is true for NaN too
    return all(abs(v) <= limit for v in values)


def _setpoint_motion_ok(m: Any) -> bool:
    """Velocity, acceleration and (if used) yaw of a SET_POSITION_TARGET_*: within limits.

    Position, velocity and acceleration are checked whatever the type mask says (ground
    stations send 0 in the fields they ignore; a model that read a NaN there would die);
    yaw and yaw rate, which stations do leave NaN, only when the mask uses them."""
    lim = SETPOINT_LIMITS
    mask = m.type_mask
    return (_within(lim.speed_mps, m.vx, m.vy, m.vz)
            and _within(lim.accel_mps2, m.afx, m.afy, m.afz)
            and (mask & _IGNORE_YAW or _within(lim.yaw_rad, m.yaw))
            and (mask & _IGNORE_YAW_RATE or _within(lim.yaw_rad, m.yaw_rate)))


def _check_setpoint_local(m: Any) -> bool:
    lim = SETPOINT_LIMITS
    return (_within(lim.local_xy_m, m.x, m.y) and _within(lim.alt_m, m.z)
            and _setpoint_motion_ok(m))


def _check_setpoint_global(m: Any) -> bool:
    return (_lat_lon_ok(m.lat_int, m.lon_int) and _within(SETPOINT_LIMITS.alt_m, m.alt)
            and _setpoint_motion_ok(m))


def _check_relay(m: Any) -> bool:
    """A part whose counts are coherent (they fit its data, known lags in part 0 only).
    Its numbers are checked when its message is whole (`relay_from_parts`), by the
    follower that fuses it: the hub, which only forwards parts, does not read them."""
    return (m.part < m.parts and m.stage != FINAL_STAGE and (m.part == 0 or m.n_known == 0)
            and m.n_known + m.n_obs * framing.RELAY_RECORD.size <= framing.RELAY_DATA_LEN)



def _check_lagsum(m: Any) -> bool:
    """A FLEET_LAGSUM part whose header is coherent (within its count, not a final, its
    entries and first lag those of a part of its layout: part 0 names it, a known one).
    Its numbers are checked when its message is whole (`lagsum_wire.message_from_parts`),
    by the follower that fuses it."""
    if m.part == 0 and int(m.data[0]) > 3:  # part 0's layout byte
        return False
    per = [framing.lagsum_per_part(int(m.data[0]))] if m.part == 0 else _LAGSUM_PER
    return (m.part < m.parts and m.stage != FINAL_STAGE
            and any(m.n_entries <= p and m.first_lag == m.part * p for p in per))


_LAGSUM_PER = sorted({framing.lagsum_per_part(layout) for layout in range(4)})
"""Entries a FLEET_LAGSUM part holds in some layout (only part 0 says which)."""


DETECTIONS_PER_PART = 28
"""Detections in one FLEET_DETECTIONS (its arrays' length)."""


def check_detections(m: Any) -> bool:
    """A FLEET_DETECTIONS part that is coherent on its own: within its count, its used
    detections finite and in range, its variance positive."""
    if not (m.part < m.parts and m.count <= DETECTIONS_PER_PART
            and (m.count > 0 or m.parts == 1)):
        return False
    vals = [*m.east[:m.count], *m.north[:m.count]]
    return (finite(m.variance, *vals) and m.variance > 0.0
            and all(abs(v) <= POSITION_MAX_M for v in vals))


def check_track(m: Any) -> bool:
    """A FLEET_TRACK part whose header is coherent (its numbers are checked when its
    message is whole, by the follower that reads it: the hub only forwards parts)."""
    return m.part < m.parts and m.n_entries <= 1 and (m.n_entries == 1 or m.parts == 1)


SCANS_PER_PART = 26
"""Detections in one FLEET_SCAN_RELAY part (its arrays' length)."""


def check_scan_relay(m: Any) -> bool:
    """A FLEET_SCAN_RELAY part that is coherent on its own: within its count, its used
    detections finite and in range, its variance positive (or a part of no scan)."""
    if not (m.part < m.parts and m.count <= SCANS_PER_PART and m.stage != FINAL_STAGE):
        return False
    if m.origin == 0:
        return m.count == 0 and m.parts == 1
    vals = [*m.east[:m.count], *m.north[:m.count]]
    return (finite(m.variance, *vals) and m.variance > 0.0
            and all(abs(v) <= POSITION_MAX_M for v in vals))


_PACKED_FLOATS = {1: "f", 2: "e"}  # FLEET_ESTIMATE_PACKED.encoding: float32, float16


def _check_estimate_packed(m: Any) -> bool:
    """A state size the wire carries, a known encoding, and finite floats (a quantized
    message's integers always are; `mavlink.encoding.unpack` reads the numbers)."""
    if m.dim not in (2, 4) or m.encoding not in (1, 2, 3):
        return False
    if m.encoding == 3:
        return True
    k = m.dim + m.dim * (m.dim + 1) // 2
    head = "" if m.encoding == 1 else "bb"
    return finite(*struct.unpack_from(f"<{head}{k}{_PACKED_FLOATS[m.encoding]}",
                                      bytes(m.data))[len(head):])


VALUE_CHECKS: dict[int, Callable[[Any], bool]] = {
    dialect.MAVLINK_MSG_ID_FOLLOW_TARGET: _check_follow_target,
    dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _check_global_position_int,
    dialect.MAVLINK_MSG_ID_FLEET_ESTIMATE: _check_estimate,
    dialect.MAVLINK_MSG_ID_FLEET_ESTIMATE_PACKED: _check_estimate_packed,
    dialect.MAVLINK_MSG_ID_FLEET_VERDICT: _check_verdict,
    dialect.MAVLINK_MSG_ID_FLEET_TRUTH: _check_truth,
    dialect.MAVLINK_MSG_ID_FLEET_FAULT_COMMAND: _check_fault_command,
    dialect.MAVLINK_MSG_ID_FLEET_RELAY: _check_relay,
    dialect.MAVLINK_MSG_ID_FLEET_LAGSUM: _check_lagsum,
    dialect.MAVLINK_MSG_ID_FLEET_DETECTIONS: check_detections,
    dialect.MAVLINK_MSG_ID_FLEET_TRACK: check_track,
    dialect.MAVLINK_MSG_ID_FLEET_SCAN_RELAY: check_scan_relay,
    dialect.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: _check_setpoint_local,
    dialect.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: _check_setpoint_global,
}

