"""How a companion flies its formation slot: a guidance kind, one per `--guidance`.

A guidance kind says what the bring-up sets before take-off (parameters), which mode the
slot is flown in once off the ground, and what goes to the autopilot with every
published estimate. Pure: messages out, no socket, no clock.

- `setpoints` (the default): the slot itself, position and velocity, as
  SET_POSITION_TARGET_* every step, in GUIDED (ArduCopter) or offboard (PX4).
- `follow`: the autopilot's own follow mode (ArduCopter's FOLLOW, AP_Follow). The
  follow feed's estimate (`core.follow_feed`: an adaptive constant-acceleration filter
  on what the fleet's estimate learns each step; the scenario's `[follow] model =
  "fleet"` sends the fused estimate as it is) goes out every step (10 Hz at the
  scenario's 0.1 s) as FOLLOW_TARGET: position, velocity (and acceleration when the
  feed's model has one) with their
  `est_capabilities` bits, the position variances in `position_cov` (north, east,
  down), and the time the estimate is for in `timestamp`. The slot is the autopilot's
  FOLL_OFS_X/Y/Z, set at bring-up with FOLL_ENABLE, FOLL_SYSID, FOLL_OFS_TYPE 0 (north-
  east-down: the formation's slots are fixed around the target, not turned with it),
  FOLL_ALT_TYPE 0 and FOLL_DIST_MAX. The slot is frozen for the flight: the formation
  does not move its slots, so FOLL_OFS_* never needs changing in the air.

  FOLLOW_TARGET goes out as the lead's system (`source_system`, the target's system
  id by default): AP_Follow ignores a lead with its own vehicle's system id, which the
  companion shares.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

from companion.messages import setpoint_msg
from fleettrack.core import models
from fleettrack.core.follow_feed import FollowFeed
from fleettrack.core.follower import Follower
from fleettrack.core.formation import Formation
from fleettrack.core.types import Estimate
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink.geo import Home
from fleettrack.scenario.follow import FOLLOW_MODELS

FOLL_OFS_MAX_M = 100.0
"""ArduCopter's FOLL_OFS_X/Y/Z range (m)."""
FOLLOW_PERIOD_MAX_S = 0.1
"""FOLLOW_TARGET goes out at least at 10 Hz (once per step)."""
FOLL_DIST_MAX_M = 1000.0
"""FOLL_DIST_MAX's largest value (m)."""


class Guidance(Protocol):
    @property
    def name(self) -> str: ...

    @property
    def fly_mode(self) -> str:
        """The mode the slot is flown in (the autopilot type's name for it)."""
        ...

    @property
    def source_system(self) -> int:
        """The MAVLink system id the messages go out as."""
        ...

    def params(self) -> tuple[tuple[str, float], ...]:
        """Parameters the bring-up sets (and checks) before take-off."""
        ...

    def messages(self, follower: Follower, flying: bool,
                 yaw_rad: float | None = None) -> list[Any]:
        """What goes to the autopilot with a published estimate (`flying`: the slot is
        being flown, FLY); `yaw_rad`: the heading a bearing sensor wants (None: any)."""
        ...


@dataclass(frozen=True, slots=True)
class SetpointGuidance:
    """The slot as position and velocity setpoints, every step, in the guided mode."""

    uav: int
    altitude_m: float
    home: Home | None
    """Global setpoints around this home (a real autopilot's); None: local ones."""
    name: str = "setpoints"
    fly_mode: str = "guided"

    @property
    def source_system(self) -> int:
        return self.uav

    def params(self) -> tuple[tuple[str, float], ...]:
        return ()

    def messages(self, follower: Follower, flying: bool,
                 yaw_rad: float | None = None) -> list[Any]:
        if not flying:
            return []
        return [setpoint_msg(follower.setpoint(), self.uav, self.altitude_m, self.home,
                             yaw_rad)]


@dataclass(frozen=True, slots=True)
class FollowGuidance:
    """The estimate as FOLLOW_TARGET for the autopilot's follow mode; the slot as FOLL_OFS."""

    uav: int
    altitude_m: float
    home: Home
    offset_en_m: tuple[float, float]
    """The formation slot's east/north offset from the target."""
    source_system: int
    feed_model: str = FOLLOW_MODELS[0]
    """What goes out: the follow feed ("adaptive-ca") or the fleet's estimate ("fleet")."""
    shaping: tuple[float, float] | None = None
    """(FOLL_ACCEL_NE, FOLL_JERK_NE) to set at bring-up; None: leave the autopilot's."""
    name: str = "follow"
    fly_mode: str = "follow"
    _feed: list[FollowFeed] = field(default_factory=list, compare=False, repr=False)
    """The follow feed, made at the first estimate (it predicts with the fleet's model)."""

    def __post_init__(self) -> None:
        e, n = self.offset_en_m
        for axis, value in (("east", e), ("north", n), ("up", self.altitude_m)):
            if abs(value) > FOLL_OFS_MAX_M:
                raise ValueError(
                    f"--guidance follow: the slot's {axis} offset {value:.1f} m is beyond "
                    f"FOLL_OFS_* (+-{FOLL_OFS_MAX_M:.0f} m); use a smaller formation radius "
                    "or altitude")

    def params(self) -> tuple[tuple[str, float], ...]:
        e, n = self.offset_en_m
        reach = min(FOLL_DIST_MAX_M, max(100.0, 3.0 * (abs(e) + abs(n) + self.altitude_m)))
        return (("FOLL_ENABLE", 1.0), ("FOLL_SYSID", float(self.source_system)),
                ("FOLL_OFS_TYPE", 0.0), ("FOLL_ALT_TYPE", 0.0),
                ("FOLL_OFS_X", n), ("FOLL_OFS_Y", e), ("FOLL_OFS_Z", -self.altitude_m),
                ("FOLL_DIST_MAX", reach),
                *(() if self.shaping is None else (("FOLL_ACCEL_NE", self.shaping[0]),
                                                   ("FOLL_JERK_NE", self.shaping[1]))))

    def messages(self, follower: Follower, flying: bool,
                 yaw_rad: float | None = None) -> list[Any]:
        """FOLLOW_TARGET of the published estimate (sent whenever there is one: the follow
        mode needs a fresh lead as soon as it is entered; other modes ignore it)."""
        est = follower.final
        if est is None:
            return []
        cfg = follower.config
        if self.feed_model == "fleet":
            return [follow_target_of(est, cfg.model, cfg.dt_s, self.home)]
        if not self._feed:
            self._feed.append(FollowFeed(cfg.model))
        feed = self._feed[0]
        x, P = feed.step(est)
        return [follow_target_of(Estimate(est.uav, est.t_s, est.stage, x, P), feed.model,
                                 cfg.dt_s, self.home)]


def follow_target_of(est: Estimate, model: models.MotionModel, dt_s: float, home: Home) -> Any:
    """A published estimate as FOLLOW_TARGET (at ground level: home's height)."""
    x, P = est.x, est.P
    ve, vn = models.velocity_of(model, x, dt_s)
    acc = (float(x[5]), float(x[4]), 0.0) if model.order >= 3 else None
    lat, lon, alt = home.from_enu(float(x[0]), float(x[1]), 0.0)
    return mc.follow_target_msg(est.t_s, lat, lon, alt, (float(P[0, 0]), float(P[1, 1])),
                                vel_ned_mps=(vn, ve, 0.0), acc_ned_mps2=acc)


def guidance_of(name: str, uav: int, altitude_m: float, home: Home, global_setpoints: bool,
                offset_en_m: tuple[float, float], source_system: int,
                autopilot: str, step_s: float, feed_model: str = FOLLOW_MODELS[0],
                shaping: tuple[float, float] | None = None) -> Guidance:
    """The guidance kind `name` for this companion; ValueError in one line if it cannot fly."""
    if name == "setpoints":
        return SetpointGuidance(uav, altitude_m, home if global_setpoints else None)
    if name == "follow":
        if autopilot != "ardupilot":
            raise ValueError(f"--guidance follow: flies ArduCopter's FOLLOW mode; "
                             f"--autopilot-type {autopilot} is not supported (use setpoints)")
        if step_s > FOLLOW_PERIOD_MAX_S + 1e-9:
            raise ValueError(f"--guidance follow: FOLLOW_TARGET goes out every step, and the "
                             f"scenario's dt_s {step_s} s is slower than 10 Hz; use dt_s <= "
                             f"{FOLLOW_PERIOD_MAX_S}")
        return FollowGuidance(uav, altitude_m, home, offset_en_m, source_system, feed_model,
                              shaping)
    raise ValueError(f"--guidance must be one of {', '.join(GUIDANCE_KINDS)}, got {name!r}")


GUIDANCE_KINDS = ("setpoints", "follow")


def check_fleet(name: str, n_uavs: int, radius_m: float, dt_s: float,
                altitude_m: float = 20.0) -> None:
    """What `guidance_of` refuses, for every member of a fleet `fleettrack up` starts (its
    companions fly ArduCopter at `--altitude`'s default): ValueError in one line, before
    any process starts."""
    formation = Formation(n_uavs, radius_m)
    for uav in range(1, n_uavs + 1):
        guidance_of(name, uav, altitude_m, Home(0.0, 0.0), False, formation.slot_offset(uav),
                    0, "ardupilot", dt_s)
