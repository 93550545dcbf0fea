"""ArduCopter's FOLLOW mode target estimate (AP_Follow), as a pure object.

What AP_Follow does with a lead's FOLLOW_TARGET, and what the simulated
ArduCopter's FOLLOW mode (mode 23) flies:

- A fix is accepted only while FOLL_ENABLE is 1, from the system FOLL_SYSID (0:
  the first system heard, then only it), never from the vehicle's own system id,
  and only with the position bit of `est_capabilities`; a velocity and an
  acceleration are used only when their bits are set (zero otherwise).
- The fix is projected forward to now with its velocity and acceleration
  (p + v dt + a dt^2 / 2, v + a dt) from the time it was meant for: the message's
  `timestamp` when it reads as this autopilot's boot clock and at most the timeout
  old, else its arrival (what a lead with another clock gets).
- More than `TIMEOUT_S` (3 s, AP_FOLLOW_TIMEOUT_MS) after the last fix the estimate is
  lost; the next fix then resets it (`resets` counts those).
- The estimate the vehicle flies is shaped: it chases the projected fix with a
  position and velocity loop whose acceleration is held to FOLL_ACCEL_NE and whose
  change of acceleration to FOLL_JERK_NE, so a jump in the fix (a 1 Hz beacon)
  becomes a smooth path instead of a step. Vertically the fix's height is used as is.
  With FOLL_ACCEL_NE or FOLL_JERK_NE at 0 there is no shaping: the estimate is the
  projected fix itself (AP_Follow's `update_estimates` without valid kinematic limits).
- FOLL_OFS_X/Y/Z (north, east, down, m) are added to it, turned by the lead's heading
  when FOLL_OFS_TYPE is 1 (the heading of its velocity: FOLLOW_TARGET has no heading
  field the estimate reads); a target further than FOLL_DIST_MAX is not followed.

Frames: local ENU metres (x east, y north, z up), as `fleettrack.sim.vehicle`.
Time is an argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fleettrack.mavlink.enums import (
    FOLLOW_TARGET_CAP_ACCEL,
    FOLLOW_TARGET_CAP_POS,
    FOLLOW_TARGET_CAP_VEL,
)

TIMEOUT_S = 3.0
"""AP_Follow's position estimate timeout (AP_FOLLOW_TIMEOUT_MS)."""

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class FollowParams:
    """The FOLL_* parameters the estimate and the mode read (ArduCopter's units: m)."""

    enable: bool = False
    sysid: int = 0
    dist_max_m: float = 100.0
    offset_type: int = 0  # 0: north-east-down, 1: relative to the lead's heading
    offset_ned_m: Vec3 = (0.0, 0.0, 0.0)
    alt_type: int = 1  # 0: absolute (AMSL), 1: relative to home
    accel_ne_mps2: float = 2.5
    jerk_ne_mps3: float = 5.0
    pos_p: float = 0.1

    @classmethod
    def from_table(cls, get: object) -> FollowParams:
        """From a parameter table's `get(name)`."""
        assert callable(get)
        return cls(enable=get("FOLL_ENABLE") >= 1, sysid=int(get("FOLL_SYSID")),
                   dist_max_m=get("FOLL_DIST_MAX"), offset_type=int(get("FOLL_OFS_TYPE")),
                   offset_ned_m=(get("FOLL_OFS_X"), get("FOLL_OFS_Y"), get("FOLL_OFS_Z")),
                   alt_type=int(get("FOLL_ALT_TYPE")), accel_ne_mps2=get("FOLL_ACCEL_NE"),
                   jerk_ne_mps3=get("FOLL_JERK_NE"), pos_p=get("FOLL_POS_P"))


@dataclass(frozen=True, slots=True)
class Fix:
    """One FOLLOW_TARGET as read: where the lead was at `t_s` (ENU)."""

    t_s: float
    position_m: Vec3
    velocity_mps: Vec3 = (0.0, 0.0, 0.0)
    accel_mps2: Vec3 = (0.0, 0.0, 0.0)

    def at(self, now_s: float) -> tuple[Vec3, Vec3, Vec3]:
        """Projected to `now_s`: (position, velocity, acceleration)."""
        dt = max(0.0, now_s - self.t_s)
        p, v, a = self.position_m, self.velocity_mps, self.accel_mps2
        pos = tuple(p[k] + v[k] * dt + 0.5 * a[k] * dt * dt for k in range(3))
        vel = tuple(v[k] + a[k] * dt for k in range(3))
        return pos, vel, a  # type: ignore[return-value]


def read_fix(caps: int, timestamp_ms: int, position_m: Vec3, vel_ned: Vec3, acc_ned: Vec3,
             now_s: float) -> Fix | None:
    """A FOLLOW_TARGET's fields (position already in ENU) -> a `Fix`; None when it has no
    position bit or a field is not finite. The time it is meant for: `timestamp` if it is
    a plausible time on this clock (not ahead, at most `TIMEOUT_S` old), else now."""
    if not caps & FOLLOW_TARGET_CAP_POS:
        return None
    zero = (0.0, 0.0, 0.0)
    vel = (vel_ned[1], vel_ned[0], -vel_ned[2]) if caps & FOLLOW_TARGET_CAP_VEL else zero
    acc = (acc_ned[1], acc_ned[0], -acc_ned[2]) if caps & FOLLOW_TARGET_CAP_ACCEL else zero
    if not all(math.isfinite(c) for c in (*position_m, *vel, *acc)):
        return None
    stamp_s = timestamp_ms / 1000.0
    t_s = stamp_s if 0.0 <= now_s - stamp_s <= TIMEOUT_S else now_s
    return Fix(t_s, position_m, vel, acc)  # type: ignore[arg-type]


class FollowEstimate:
    """AP_Follow's lead estimate: fixes in, a shaped (position, velocity, accel) out."""

    def __init__(self, own_sysid: int, params: FollowParams | None = None):
        self.own_sysid = own_sysid
        self.params = params or FollowParams()
        self.sysid_to_follow = self.params.sysid
        self.fix: Fix | None = None
        self.last_fix_s: float | None = None
        """When the last fix arrived (the timeout counts from there, as AP_Follow's)."""
        self.shaped: tuple[Vec3, Vec3, Vec3] | None = None
        self.resets = 0
        """Times the estimate was lost (timed out) and started again from a fix."""
        self.fixes = 0
        self.ignored = 0

    def set_params(self, params: FollowParams) -> None:
        if params.sysid != self.params.sysid:
            self.sysid_to_follow = params.sysid
        self.params = params

    def on_fix(self, sysid: int, fix: Fix | None, now_s: float) -> bool:
        """A FOLLOW_TARGET from `sysid` at `now_s`; True if taken."""
        p = self.params
        if not p.enable or sysid == self.own_sysid or fix is None or (
                self.sysid_to_follow not in (0, sysid)):
            self.ignored += 1
            return False
        if self.sysid_to_follow == 0:
            self.sysid_to_follow = sysid
        if self.shaped is not None and not self.valid(now_s):
            self.resets += 1
            self.shaped = None
        self.fix, self.last_fix_s = fix, now_s
        self.fixes += 1
        if self.shaped is None:
            self.shaped = fix.at(now_s)
        return True

    def valid(self, now_s: float) -> bool:
        return self.last_fix_s is not None and now_s - self.last_fix_s <= TIMEOUT_S

    def update(self, dt: float, now_s: float) -> tuple[Vec3, Vec3, Vec3] | None:
        """Move the shaped estimate on by dt to `now_s`; None once lost."""
        if self.fix is None or self.shaped is None or not self.valid(now_s):
            return None
        tp, tv, ta = self.fix.at(now_s)
        p = self.params
        if not (p.accel_ne_mps2 > 0 and p.jerk_ne_mps3 > 0):  # AP_Follow: no shaping then
            self.shaped = (tp, tv, ta)
            return self.shaped
        (px, py, _), (vx, vy, _), (ax, ay, _) = self.shaped
        # a critically damped chase of the projected fix, fed forward with its accel, as
        # fast as the limits let it turn (2 rad/s at the defaults)
        wn = p.jerk_ne_mps3 / p.accel_ne_mps2
        ux = ta[0] + 2.0 * wn * (tv[0] - vx) + wn * wn * (tp[0] - px)
        uy = ta[1] + 2.0 * wn * (tv[1] - vy) + wn * wn * (tp[1] - py)
        u = math.hypot(ux, uy)
        if u > p.accel_ne_mps2:
            ux, uy = ux * p.accel_ne_mps2 / u, uy * p.accel_ne_mps2 / u
        jx, jy = ux - ax, uy - ay
        j, jmax = math.hypot(jx, jy), p.jerk_ne_mps3 * dt
        if j > jmax:
            ux, uy = ax + jx * jmax / j, ay + jy * jmax / j
        vx, vy = vx + ux * dt, vy + uy * dt
        px, py = px + vx * dt, py + vy * dt
        self.shaped = ((px, py, tp[2]), (vx, vy, tv[2]), (ux, uy, ta[2]))
        return self.shaped

    def offset_enu(self) -> Vec3:
        """FOLL_OFS_* as an east-north-up offset (turned by the lead's course if asked)."""
        n, e, down = self.params.offset_ned_m
        if self.params.offset_type == 1 and self.shaped is not None:
            vx, vy, _ = self.shaped[1]
            if math.hypot(vx, vy) > 0.5:
                heading = math.atan2(vx, vy)  # from north, clockwise
                c, s = math.cos(heading), math.sin(heading)
                n, e = n * c - e * s, e * c + n * s
        return e, n, -down

    def goal(self, dt: float, now_s: float, vehicle_m: Vec3
             ) -> tuple[Vec3, Vec3, Vec3] | None:
        """Where the vehicle flies now: the shaped estimate plus the offset (position,
        velocity, acceleration); None without an estimate or beyond FOLL_DIST_MAX."""
        est = self.update(dt, now_s)
        if est is None:
            return None
        (px, py, pz), vel, acc = est
        if math.dist((px, py, pz), vehicle_m) > self.params.dist_max_m:
            return None
        ox, oy, oz = self.offset_enu()
        return (px + ox, py + oy, pz + oz), vel, acc
