"""Core values to MAVLink messages and back: estimates, verdicts, observations
(FOLLOW_TARGET, GLOBAL_POSITION_INT), relative detections (LANDING_TARGET, with the
vehicle's pose from LOCAL_POSITION_NED and ATTITUDE) and the target's truth.

Precision. Times travel as integer microseconds (`time_usec`: the core's
`t_s` is quantised to 1 µs) or milliseconds (FOLLOW_TARGET.timestamp,
GLOBAL_POSITION_INT.time_boot_ms). Geodetic positions travel in degE7:
1e-7 degree is 1.1 cm of latitude (and 1.1 cm × cos(lat) of longitude), so a
position round trip through FOLLOW_TARGET is within ~0.6 cm per axis. FLEET_ESTIMATE
and FLEET_TRUTH carry doubles: exact. Float fields (variances, statistics) are float32.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, TypeVar

import numpy as np

from fleettrack.core.limits import LIMITS
from fleettrack.core.types import (
    FINAL_STAGE,
    Contribution,
    Detection,
    Estimate,
    FaultKind,
    FloatArray,
    Observation,
    Verdict,
    VerdictState,
    symmetric_index,
    upper_triangle,
)
from fleettrack.mavlink import framing
from fleettrack.mavlink.enums import (
    FOLLOW_TARGET_CAP_ACCEL,
    FOLLOW_TARGET_CAP_POS,
    FOLLOW_TARGET_CAP_VEL,
    EstimateFlags,
)
from fleettrack.mavlink.frames import ESTIMATE_LAYOUT
from fleettrack.mavlink.generated import fleettrack as dialect
from fleettrack.mavlink.geo import Home
from fleettrack.mavlink.values import (
    FLT_MAX,
    deg_e7,
    f32,
    finite,
    s_to_ms,
    s_to_usec,
    uint,
    usec_to_s,
)

_T = TypeVar("_T")

Message = dialect.MAVLink_message
"""A decoded or built MAVLink message (pymavlink's generated message class)."""


_UPPER_LEN = {n: n * (n + 1) // 2 for n in (2, 4)}
"""The state sizes FLEET_ESTIMATE carries, and how many entries their covariance's upper
triangle has (row by row, `core.types.upper_triangle`, as a Contribution packs it)."""
_UPPER_INDEX = {n: upper_triangle(n) for n in _UPPER_LEN}
_SYMMETRIC_INDEX = {n: symmetric_index(n) for n in _UPPER_LEN}
_ZEROS = {k: [0.0] * k for k in range(11)}
INFORMATION_FORM = int(EstimateFlags.INFORMATION_FORM)
ESTIMATE_WIRE = ESTIMATE_LAYOUT.wire
assert dialect.MAVLink_fleet_estimate_message.ordered_fieldnames == [
    "time_usec", "x", "cov", "uav_id", "stage", "dim", "flags"]  # the order encode_estimate packs



# --- FLEET_ESTIMATE ---


def _slot_setters(cls: type) -> tuple[Any, ...]:
    """A frozen slots dataclass's own slot setters, in field order."""
    return tuple(getattr(cls, f.name).__set__ for f in fields(cls))


_ESTIMATE_SETTERS = _slot_setters(Estimate)
_CONTRIBUTION_SETTERS = _slot_setters(Contribution)


def _trusted(cls: type[_T], setters: tuple[Any, ...], *values: Any) -> _T:
    """What the frozen dataclass's __init__ does, without its __post_init__ checks: only
    for values this codec's value checks have passed (`decoded=True`), never exported."""
    obj = object.__new__(cls)
    for set_field, value in zip(setters, values, strict=True):
        set_field(obj, value)
    return obj


def _trusted_contribution(uav: int, t_s: float, stage: int, dim: int,
                          values: tuple[float, ...]) -> Contribution:
    """`_trusted(Contribution, ...)` written out: a companion reads six a step."""
    obj = object.__new__(Contribution)
    s_uav, s_t, s_stage, s_dim, s_values = _CONTRIBUTION_SETTERS
    s_uav(obj, uav)
    s_t(obj, t_s)
    s_stage(obj, stage)
    s_dim(obj, dim)
    s_values(obj, values)
    return obj


def wire_arrays(est: Estimate | Contribution) -> tuple[int, list[float], list[float]]:
    """(dim, x padded to 4, P's upper triangle padded to 10) as FLEET_ESTIMATE carries them."""
    n = est.dim if isinstance(est, Contribution) else est.x.shape[0]
    if n not in _UPPER_LEN:
        raise ValueError(f"FLEET_ESTIMATE carries states of dimension 2 or 4, got {n}")
    if isinstance(est, Contribution):
        x, cov = list(est.values[:n]), list(est.values[n:])
    else:
        x, cov = est.x.tolist(), est.P[_UPPER_INDEX[n]].tolist()
    return n, x + _ZEROS[4 - n], cov + _ZEROS[10 - len(cov)]


def estimate_to_msg(est: Estimate | Contribution,
                    flags: EstimateFlags | int = EstimateFlags.NONE) -> Message:
    """FLEET_ESTIMATE from an Estimate or a Contribution (dim 2 or 4). P's upper triangle
    is sent, exactly; information form carries the INFORMATION_FORM flag."""
    n, x, cov = wire_arrays(est)
    flags = int(flags) | (INFORMATION_FORM if est.information else 0)
    return dialect.MAVLink_fleet_estimate_message(
        s_to_usec(est.t_s),
        uint("uav", est.uav, 8),
        uint("stage", est.stage, 8),
        n,
        uint("flags", flags, 8),
        x,
        cov,
    )


def estimate_from_msg(msg: Any, *, decoded: bool = False) -> Estimate:
    """Estimate from a FLEET_ESTIMATE; P is rebuilt symmetric from its upper triangle.

    `decoded=True`: `msg` came out of `Codec.decode`, whose value checks it passed
    (dim 2 or 4, finite x and cov), so the Estimate is not checked again.
    """
    n = msg.dim
    if n not in _UPPER_LEN:
        raise ValueError(f"FLEET_ESTIMATE.dim must be 2 or 4, got {n}")
    values = np.array(msg.x[:n] + msg.cov[: _UPPER_LEN[n]], dtype=np.float64)
    x: FloatArray = values[:n]
    P: FloatArray = values[n:][_SYMMETRIC_INDEX[n]]
    args = (int(msg.uav_id), usec_to_s(msg.time_usec), int(msg.stage), x, P,
            bool(msg.flags & INFORMATION_FORM))
    return _trusted(Estimate, _ESTIMATE_SETTERS, *args) if decoded else Estimate(*args)


def message_from_msg(msg: Any, *, decoded: bool = False) -> Estimate | Contribution:
    """What a FLEET_ESTIMATE says to a follower: a consensus round in information form as
    the Contribution it is (its values as they came, no arrays), anything else as
    `estimate_from_msg` reads it. `decoded`: as there (the codec checked the values)."""
    n = msg.dim
    if msg.flags & INFORMATION_FORM and msg.stage != FINAL_STAGE and n in _UPPER_LEN:
        values = (*msg.x[:n], *msg.cov[: _UPPER_LEN[n]])
        args = (int(msg.uav_id), usec_to_s(msg.time_usec), int(msg.stage), n, values)
        if decoded:
            return _trusted_contribution(*args)
        return Contribution(*args)
    return estimate_from_msg(msg, decoded=decoded)


def estimate_flags(msg: Any) -> EstimateFlags:
    """The flags of a FLEET_ESTIMATE (unknown bits kept)."""
    return EstimateFlags(int(msg.flags))


# --- FLEET_VERDICT ---


def verdict_to_msg(v: Verdict) -> Message:
    """FLEET_VERDICT from a Verdict. The statistic travels as float32 (±inf clipped)."""
    stat = float(v.statistic)
    if math.isnan(stat):
        raise ValueError("Verdict.statistic is NaN")
    stat = max(-FLT_MAX, min(FLT_MAX, stat))
    return dialect.MAVLink_fleet_verdict_message(
        s_to_usec(v.t_s),
        uint("reporter", v.reporter, 8),
        int(FaultKind(v.kind)),
        int(VerdictState(v.state)),
        uint("subject", v.subject, 8),
        uint("peer", v.peer, 8),
        stat,
    )


def verdict_from_msg(msg: Any) -> Verdict:
    return Verdict(
        t_s=usec_to_s(msg.time_usec),
        reporter=int(msg.reporter),
        kind=FaultKind(msg.kind),
        state=VerdictState(msg.state),
        subject=int(msg.subject),
        peer=int(msg.peer),
        statistic=float(msg.statistic),
    )


# --- FOLLOW_TARGET and GLOBAL_POSITION_INT (standard messages) ---


def follow_target_msg(
    t_s: float,
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
    var_m2: tuple[float, float],
    *,
    var_up_m2: float | None = None,
    vel_ned_mps: tuple[float, float, float] | None = None,
    acc_ned_mps2: tuple[float, float, float] | None = None,
) -> Message:
    """A standard FOLLOW_TARGET carrying one target-position observation.

    - `timestamp` = t_s in milliseconds (simulation clock).
    - `est_capabilities`: bit 0 (POS) set; bit 1 (VEL) when `vel_ned_mps` is given,
      bit 2 (ACCEL) when `acc_ned_mps2` is.
    - `position_cov`: common.xml only says "eph epv". We fill it with the per-axis
      position variances in m², in NED order like the message's `vel` (as ArduPilot
      and PX4 read `vel`): [var_north, var_east, var_down]. `var_m2` is
      (east, north), as in Observation; `var_up_m2` defaults to the larger
      horizontal variance.
    - attitude_q (1, 0, 0, 0), rates (and acc without `acc_ned_mps2`) 0: unknown, as
      the spec asks.
    """
    var_e, var_n = (f32("var_m2", v) for v in var_m2)
    if var_e <= 0 or var_n <= 0:
        raise ValueError(f"var_m2 must be positive, got {var_m2}")
    var_d = max(var_e, var_n) if var_up_m2 is None else f32("var_up_m2", var_up_m2)
    caps = FOLLOW_TARGET_CAP_POS
    vel = [0.0, 0.0, 0.0]
    if vel_ned_mps is not None:
        caps |= FOLLOW_TARGET_CAP_VEL
        vel = [f32("vel_ned_mps", v) for v in vel_ned_mps]
    acc = [0.0, 0.0, 0.0]
    if acc_ned_mps2 is not None:
        caps |= FOLLOW_TARGET_CAP_ACCEL
        acc = [f32("acc_ned_mps2", a) for a in acc_ned_mps2]
    return dialect.MAVLink_follow_target_message(
        s_to_ms(t_s),
        caps,
        deg_e7("lat_deg", lat_deg, 90.0),
        deg_e7("lon_deg", lon_deg, 180.0),
        f32("alt_m", alt_m),
        vel,
        acc,
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0],
        [var_n, var_e, var_d],
        0,
    )


def observation_from_follow_target(
    msg: Any, home: Home, *, default_var_m2: tuple[float, float] | None = None
) -> Observation:
    """Observation (local ENU around `home`) from a FOLLOW_TARGET.

    Position to ~0.6 cm per axis (degE7), time to 1 ms. The variance is read as
    `follow_target_msg` writes it (position_cov = [var_north, var_east, var_down]);
    if the sender left it non-positive (unknown), `default_var_m2` (east, north)
    is used, else ValueError. ValueError also if the POS capability bit is clear.
    """
    if not msg.est_capabilities & FOLLOW_TARGET_CAP_POS:
        raise ValueError("FOLLOW_TARGET without the position capability bit")
    east, north, _ = home.to_enu(msg.lat / 1e7, msg.lon / 1e7, float(msg.alt))
    _near_home(east, north)
    var = (float(msg.position_cov[1]), float(msg.position_cov[0]))
    if not (var[0] > 0 and var[1] > 0):
        if default_var_m2 is None:
            raise ValueError(f"FOLLOW_TARGET position_cov {list(msg.position_cov)} not positive")
        var = default_var_m2
    return Observation(t_s=msg.timestamp / 1000, z_m=(east, north), var_m2=var)


def global_position_int_msg(
    t_s: float,
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
    *,
    relative_alt_m: float = 0.0,
    vel_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0),
    hdg_deg: float | None = None,
) -> Message:
    """A standard GLOBAL_POSITION_INT (time_boot_ms = t_s in ms; alt in mm; vel in cm/s).

    `hdg_deg` None sends UINT16_MAX (unknown). Velocities are clipped to int16.
    """
    vel_cm = [max(-32768, min(32767, round(f32("vel_ned_mps", v) * 100))) for v in vel_ned_mps]
    hdg = 65535 if hdg_deg is None else round(f32("hdg_deg", hdg_deg) % 360.0 * 100) % 36000
    return dialect.MAVLink_global_position_int_message(
        s_to_ms(t_s) & 0xFFFFFFFF,
        deg_e7("lat_deg", lat_deg, 90.0),
        deg_e7("lon_deg", lon_deg, 180.0),
        round(f32("alt_m", alt_m) * 1000),
        round(f32("relative_alt_m", relative_alt_m) * 1000),
        vel_cm[0],
        vel_cm[1],
        vel_cm[2],
        hdg,
    )


def observation_from_global_position_int(
    msg: Any, home: Home, var_m2: tuple[float, float]
) -> Observation:
    """Observation from a GLOBAL_POSITION_INT (which has no covariance: `var_m2` given)."""
    east, north, _ = home.to_enu(msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000)
    _near_home(east, north)
    return Observation(t_s=msg.time_boot_ms / 1000, z_m=(east, north), var_m2=var_m2)


_POSITION = LIMITS["position_m"]


def _near_home(east: float, north: float) -> None:
    """ValueError unless an observed position lies in `limits`' position row around home
    (beyond it the local ENU frame, and every follower's estimate, mean nothing)."""
    if not (_POSITION.contains(east) and _POSITION.contains(north)):
        raise ValueError(f"observation ({east:.0f}, {north:.0f}) m from home is outside "
                         f"{_POSITION.describe()}")


# --- LANDING_TARGET: a detector's relative detection (standard message) ---

LANDING_TARGET_FRAMES = (dialect.MAV_FRAME_BODY_FRD, dialect.MAV_FRAME_LOCAL_NED)
"""The frames a LANDING_TARGET's angles may be in here: the sensor's (body FRD: the
vehicle's attitude turns them), or the local NED frame (angles from north and level)."""


def landing_target_msg(t_s: float, angle_x_rad: float, angle_y_rad: float, *,
                       distance_m: float | None = None,
                       frame: int = dialect.MAV_FRAME_BODY_FRD, target_num: int = 0
                       ) -> Message:
    """A standard LANDING_TARGET carrying one detection: the target's angular offsets
    from the centre of a forward-looking sensor's image (`core.bearing.from_body`: image
    x right, image y down; the ray is (1, tan angle_x, tan angle_y) in `frame`), and
    its distance when the sensor measures one (0 when not: MAVLink gives no "unknown").
    `time_usec` = t_s in microseconds, type VISION_OTHER, position_valid 0."""
    if frame not in LANDING_TARGET_FRAMES:
        raise ValueError(f"LANDING_TARGET frame must be MAV_FRAME_BODY_FRD (12) or "
                         f"MAV_FRAME_LOCAL_NED (1), got {frame}")
    return dialect.MAVLink_landing_target_message(
        s_to_usec(t_s), uint("target_num", target_num, 8), frame,
        f32("angle_x_rad", angle_x_rad), f32("angle_y_rad", angle_y_rad),
        0.0 if distance_m is None else f32("distance_m", distance_m), 0.0, 0.0,
        type=dialect.LANDING_TARGET_TYPE_VISION_OTHER)


@dataclass(frozen=True, slots=True)
class VehiclePose:
    """Where the vehicle is and how it is turned, from its own autopilot's
    LOCAL_POSITION_NED (as local ENU: the autopilot's origin is the run's home) and
    ATTITUDE (roll, pitch, yaw, radians)."""

    position_m: tuple[float, float, float]
    attitude_rad: tuple[float, float, float]


def pose_from_msgs(local_position_ned: Any, attitude: Any) -> VehiclePose:
    """The pose of LOCAL_POSITION_NED (x north, y east, z down) and ATTITUDE."""
    p, a = local_position_ned, attitude
    values = (p.x, p.y, p.z, a.roll, a.pitch, a.yaw)
    if not all(map(math.isfinite, values)):
        raise ValueError(f"vehicle pose holds a non-finite value: {values}")
    return VehiclePose((float(p.y), float(p.x), -float(p.z)),
                       (float(a.roll), float(a.pitch), float(a.yaw)))


def detection_from_landing_target(msg: Any, pose: VehiclePose, bearing_var_rad2: float, *,
                                  range_var_m2: float | None = None,
                                  elevation_var_rad2: float | None = None,
                                  target_up_m: float | None = None) -> Detection:
    """The Detection (local frame, `core.types`) of a LANDING_TARGET seen from `pose`.

    LANDING_TARGET carries no noise: the detector's variances are given (the bearing's;
    the range's to use a distance > 0; the elevation's, with the target's height, to use
    the elevation). A body-frame detection is turned by the pose's attitude
    (`core.bearing.from_body`); a local one is not. ValueError on another frame, or
    non-finite angles.
    """
    from fleettrack.core.bearing import from_body

    if msg.frame not in LANDING_TARGET_FRAMES:
        raise ValueError(f"LANDING_TARGET frame {msg.frame} is neither MAV_FRAME_BODY_FRD "
                         f"(12) nor MAV_FRAME_LOCAL_NED (1)")
    ax, ay = float(msg.angle_x), float(msg.angle_y)
    if not (math.isfinite(ax) and math.isfinite(ay)) or max(abs(ax), abs(ay)) >= math.pi / 2:
        raise ValueError(f"LANDING_TARGET angles ({ax}, {ay}) rad are not in (-pi/2, pi/2)")
    attitude = pose.attitude_rad if msg.frame == dialect.MAV_FRAME_BODY_FRD else (0.0, 0.0, 0.0)
    az, el = from_body(ax, ay, attitude)
    distance = float(msg.distance)
    use_range = range_var_m2 is not None and math.isfinite(distance) and distance > 0
    use_el = elevation_var_rad2 is not None and target_up_m is not None
    return Detection(
        t_s=usec_to_s(msg.time_usec), vehicle_m=pose.position_m, bearing_rad=az,
        bearing_var_rad2=bearing_var_rad2,
        elevation_rad=el if use_el else None,
        elevation_var_rad2=elevation_var_rad2 if use_el and elevation_var_rad2 else 0.0,
        range_m=distance if use_range else None,
        range_var_m2=range_var_m2 if use_range and range_var_m2 else 0.0,
        target_up_m=target_up_m if use_el else None)


# --- FLEET_TRUTH ---


@dataclass(frozen=True, slots=True)
class TargetTruth:
    """The target's true state at `t_s`: local ENU (east, north, v_east, v_north)."""

    t_s: float
    x: tuple[float, float, float, float]
    home: Home

    def __post_init__(self) -> None:
        if len(self.x) != 4 or not finite(self.t_s, *self.x):
            raise ValueError(f"TargetTruth needs finite t_s and 4 finite states, got {self.x}")


def truth_msg(t_s: float, x: Sequence[float], home: Home) -> Message:
    """FLEET_TRUTH. x: (east, north, v_east, v_north); a 2-vector is padded with zero velocity."""
    xs = [float(v) for v in x]
    if len(xs) == 2:
        xs += [0.0, 0.0]
    if len(xs) != 4 or not finite(*xs):
        raise ValueError(f"truth state must be 2 or 4 finite values, got {x}")
    return dialect.MAVLink_fleet_truth_message(
        s_to_usec(t_s),
        xs,
        deg_e7("home.lat_deg", home.lat_deg, 90.0),
        deg_e7("home.lon_deg", home.lon_deg, 180.0),
        f32("home.alt_m", home.alt_m),
    )


def truth_from_msg(msg: Any) -> TargetTruth:
    """TargetTruth from FLEET_TRUTH (home point quantised to degE7 and float32 altitude)."""
    home = Home(msg.home_lat / 1e7, msg.home_lon / 1e7, float(msg.home_alt))
    x0, x1, x2, x3 = (float(v) for v in msg.x)
    return TargetTruth(t_s=usec_to_s(msg.time_usec), x=(x0, x1, x2, x3), home=home)


class Packed:
    """A message of the dialect (no array or char field) given by its generated class and
    constructor arguments, in the constructor's order, for `Codec.encode` to pack straight
    into the frame that message object would give (same bytes): for a message sent every
    step (a companion's setpoint), without building and framing pymavlink's object."""

    __slots__ = ("layout", "args")

    def __init__(self, cls: Any, *args: Any):
        self.layout = framing.LAYOUTS[cls.id]
        self.args = args

    def get_type(self) -> str:
        return str(self.layout.cls.msgname)

    def message(self) -> Message:
        """The pymavlink message object these arguments make."""
        return self.layout.cls(*self.args)
