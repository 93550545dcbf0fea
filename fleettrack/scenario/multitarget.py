"""`[targets]`: many targets, missed detections and clutter, and the tracker that meets them.

A scenario with this section is a multi-target one: `fleettrack montecarlo` runs every
follower's own tracker (`core.multitarget.tracker`) and the centralized one on all
followers' scans, and scores them with GOSPA (`evaluation.mtt`). Its keys:

- `layout`: how the K = `count` targets move. "converging": they meet at the region's
  centre at the middle step, drawn there from N(centre, 0.1 I) in position and velocity
  and propagated forward and backward with the CV noise `q_a`, the first `dying` of them
  ending there (the "Williams 2015" construction of García-Fernández's MTT code);
  "crossing": straight lines at `speed_mps` through the centre at the middle step,
  headings spread over half a turn; "spread": drawn uniformly over the inner 80 % of
  the region, heading uniform, at `speed_mps`, then moving with the CV noise `q_a`;
  "list": one `[[targets.target]]` table each, `path = "cv"` (from `position_m`,
  `velocity_mps`, with the CV noise) or `"manoeuvre"` (`[[targets.target.legs]]`, as
  `[target]` legs).
- `birth_s`, `death_s`: per target (K numbers each), when it is present: birth_s <= t <
  death_s (default: the whole run, and the layout's deaths).
- `area_m = [east, north]`: the surveillance region [0, east] x [0, north] m; the
  followers fly their formation (`fleet.radius_m`) around its centre.
- `p_detect` (one number, or one per follower), `clutter_rate` (false detections per
  scan, Poisson) and `fov_radius_m`: each follower sees the targets within that radius
  of itself (0: the whole region); its clutter falls uniformly over what it sees (the
  disk, or the region).
- The detections' noise is `sensor.sigma_m` per axis. The truth is drawn once from
  `run.seed`: the runs of a Monte Carlo differ in detections and clutter, not in paths.
- The tracker: `tracker` ("gnn" or "jpda"), `p_gate`, `confirm_hits` of
  `confirm_window` steps, `delete_misses`, `init_sigma_mps`, `max_sigma_m`, and its CV
  model's PSD `q_a`; GOSPA's `gospa_c` and `gospa_p` (alpha = 2).
- `follow`: what the live formation centres on: a target's index (0-based), or a list of
  them (the centroid of their tracks); the companion follows the fused confirmed track it
  associates with each (`core.multitarget.follow`). Default: the region's centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from fleettrack.core import models
from fleettrack.core.multitarget.associate import ASSOCIATORS
from fleettrack.core.multitarget.tracker import TrackerConfig
from fleettrack.paths import MAX_SPEED_MPS, Leg, ManoeuvrePath

if TYPE_CHECKING:
    from fleettrack.scenario.table import Table

LAYOUTS = ("converging", "crossing", "spread", "list")
PATHS = ("cv", "manoeuvre")
MEETING_VAR = 0.1
"""The converging layout's spread at the meeting, m^2 and (m/s)^2 per axis (Williams)."""
MAX_TARGETS = 100


@dataclass(frozen=True, slots=True)
class TargetPath:
    """One target of a "list" layout."""

    path: str = "cv"
    position_m: tuple[float, float] = (0.0, 0.0)
    velocity_mps: tuple[float, float] = (0.0, 0.0)
    manoeuvre: ManoeuvrePath | None = None


@dataclass(frozen=True, slots=True)
class TargetsSpec:
    layout: str = "converging"
    count: int = 4
    area_m: tuple[float, float] = (300.0, 300.0)
    p_detect: float = 0.9
    """Every follower's detection probability, unless `p_detect_per_uav` gives each its
    own (then this is their mean)."""
    clutter_rate: float = 10.0
    fov_radius_m: float = 0.0
    q_a: float = 0.01
    speed_mps: float = 1.0
    dying: int = 1
    birth_s: tuple[float, ...] | None = None
    death_s: tuple[float, ...] | None = None
    targets: tuple[TargetPath, ...] = ()
    tracker: str = "gnn"
    p_gate: float = 0.99
    confirm_hits: int = 4
    confirm_window: int = 5
    delete_misses: int = 3
    init_sigma_mps: float = 2.0
    max_sigma_m: float = 50.0
    gospa_c: float = 10.0
    gospa_p: float = 2.0
    p_detect_per_uav: tuple[float, ...] | None = None
    follow: tuple[int, ...] = ()

    def p_detect_of(self, i: int) -> float:
        """Follower i's (0-based) detection probability."""
        return self.p_detect if self.p_detect_per_uav is None else self.p_detect_per_uav[i]

    @property
    def centre_m(self) -> tuple[float, float]:
        return self.area_m[0] / 2.0, self.area_m[1] / 2.0

    def model(self) -> models.ConstantVelocity:
        return models.ConstantVelocity(self.q_a)

    def tracker_config(self, first_id: int = 1) -> TrackerConfig:
        return TrackerConfig(model=self.model(), associator=ASSOCIATORS[self.tracker],
                             p_gate=self.p_gate, confirm_hits=self.confirm_hits,
                             confirm_window=self.confirm_window,
                             delete_misses=self.delete_misses, max_sigma_m=self.max_sigma_m,
                             init_sigma_mps=self.init_sigma_mps, first_id=first_id)


_FIELDS = {"layout", "count", "area_m", "p_detect", "clutter_rate", "fov_radius_m", "q_a",
           "speed_mps", "dying", "birth_s", "death_s", "target", "tracker", "p_gate",
           "confirm_hits", "confirm_window", "delete_misses", "init_sigma_mps",
           "max_sigma_m", "gospa_c", "gospa_p", "follow"}
_TARGET_FIELDS = {"path", "position_m", "velocity_mps", "legs", "accel_mps2", "course_deg",
                  "repeat"}
_LEG_FIELDS = {"duration_s", "speed_mps", "turn_deg_s", "course_deg"}


def parse_targets(t: Table, duration_s: float, n_uavs: int) -> TargetsSpec:
    """`[targets]` as a TargetsSpec; ScenarioError (one line, naming the key) when wrong."""
    from fleettrack.scenario.table import ScenarioError, Table

    t.check_unknown(_FIELDS)
    layout = t.choice("layout", "converging", LAYOUTS)
    raw_list = t.data.get("target")
    if layout == "list":
        if not isinstance(raw_list, list) or not raw_list:
            raise ScenarioError("targets.target: layout \"list\" needs [[targets.target]] "
                                "tables (path, position_m, velocity_mps or legs)")
        paths = tuple(_target(Table(item, f"targets.target[{i}]"))
                      for i, item in enumerate(raw_list))
        count = len(paths)
        if "count" in t.data and t.data["count"] != count:
            raise ScenarioError(f"targets.count: {t.data['count']!r} differs from the "
                                f"{count} [[targets.target]] tables (leave count out)")
    else:
        if raw_list is not None:
            raise ScenarioError(f"targets.target: only layout \"list\" takes "
                                f"[[targets.target]] tables (layout is {layout!r})")
        paths = ()
        count = t.integer("count", 4, lo=1, hi=MAX_TARGETS)
    area = t.pair("area_m", (300.0, 300.0), "position_m")
    if area[0] <= 0 or area[1] <= 0:
        raise ScenarioError(f"targets.area_m: both sides must be > 0 m, got {list(area)}")
    dying = t.integer("dying", 1 if layout == "converging" else 0, lo=0, hi=count)
    if dying and layout != "converging":
        raise ScenarioError(f"targets.dying: only layout \"converging\" has targets die at "
                            f"the meeting (layout is {layout!r}; use death_s)")
    per_uav = _per_uav(t, n_uavs)
    p_detect = (t.number("p_detect", 0.9, lo=0.0, lo_open=True, hi=1.0) if per_uav is None
                else sum(per_uav) / n_uavs)
    spec = TargetsSpec(
        layout=layout, count=count, area_m=area,
        p_detect=p_detect,
        p_detect_per_uav=per_uav,
        clutter_rate=t.number("clutter_rate", 10.0, lo=0.0, hi=1000.0),
        fov_radius_m=t.number("fov_radius_m", 0.0, lo=0.0, limit="position_m"),
        q_a=t.number("q_a", 0.01, lo=0.0, limit="q_a"),
        speed_mps=t.number("speed_mps", 1.0, lo=0.0, hi=MAX_SPEED_MPS),
        dying=dying,
        birth_s=_times(t, "birth_s", count, duration_s),
        death_s=_times(t, "death_s", count, duration_s),
        targets=paths,
        tracker=t.choice("tracker", "gnn", tuple(ASSOCIATORS)),
        p_gate=t.number("p_gate", 0.99, lo=0.0, lo_open=True, hi=0.999999),
        confirm_hits=t.integer("confirm_hits", 4, lo=1, hi=100),
        confirm_window=t.integer("confirm_window", 5, lo=1, hi=100),
        delete_misses=t.integer("delete_misses", 3, lo=1, hi=100),
        init_sigma_mps=t.number("init_sigma_mps", 2.0, lo=0.0, lo_open=True, hi=100.0),
        max_sigma_m=t.number("max_sigma_m", 50.0, lo=0.0, lo_open=True, hi=1e5),
        gospa_c=t.number("gospa_c", 10.0, lo=0.0, lo_open=True, hi=1e6),
        gospa_p=t.number("gospa_p", 2.0, lo=1.0, hi=10.0),
        follow=_follow(t, count),
    )
    if spec.confirm_hits > spec.confirm_window:
        raise ScenarioError(f"targets.confirm_hits: must be <= confirm_window "
                            f"({spec.confirm_window}), got {spec.confirm_hits}")
    if spec.birth_s is not None and spec.death_s is not None:
        for i, (b, d) in enumerate(zip(spec.birth_s, spec.death_s, strict=True)):
            if d <= b:
                raise ScenarioError(f"targets.death_s[{i}]: must be after birth_s[{i}] "
                                    f"({b:g}), got {d:g}")
    return spec


def _follow(t: Table, count: int) -> tuple[int, ...]:
    """`follow`: a target's index, or a list of distinct ones, each in [0, count)."""
    from fleettrack.scenario.spec import ScenarioError

    raw = t.data.get("follow")
    t.used.add("follow")
    if raw is None:
        return ()
    items = raw if isinstance(raw, list) else [raw]
    ok = bool(items) and all(isinstance(v, int) and not isinstance(v, bool)
                             and 0 <= v < count for v in items)
    if not ok or len(set(items)) != len(items):
        raise ScenarioError(f"targets.follow: a target's index in 0..{count - 1}, or a list "
                            f"of distinct ones, got {raw!r}")
    return tuple(int(v) for v in items)


def _per_uav(t: Table, n_uavs: int) -> tuple[float, ...] | None:
    """`p_detect` as a list: each follower's own detection probability (None: a number)."""
    from fleettrack.scenario.spec import ScenarioError

    raw = t.data.get("p_detect")
    if not isinstance(raw, list):
        return None
    t.used.add("p_detect")
    if len(raw) != n_uavs or not all(isinstance(v, int | float) and not isinstance(v, bool)
                                     and 0.0 < v <= 1.0 for v in raw):
        raise ScenarioError(f"targets.p_detect: a list gives each of the {n_uavs} followers "
                            f"its own, each in (0, 1]; got {raw!r}")
    return tuple(float(v) for v in raw)


def _times(t: Table, key: str, count: int, duration_s: float) -> tuple[float, ...] | None:
    from fleettrack.scenario.spec import ScenarioError

    raw = t.data.get(key)
    t.used.add(key)
    if raw is None:
        return None
    ok = (isinstance(raw, list) and len(raw) == count
          and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                  and v >= 0 for v in raw))
    if not ok:
        raise ScenarioError(f"targets.{key}: must be {count} times >= 0 s, one per target, "
                            f"got {raw!r}")
    return tuple(float(v) for v in raw)


def _target(t: Table) -> TargetPath:
    from fleettrack.scenario.table import ScenarioError, Table

    t.check_unknown(_TARGET_FIELDS)
    path = t.choice("path", "cv", PATHS)
    position = t.pair("position_m", (0.0, 0.0), "position_m")
    if path == "cv":
        if "legs" in t.data:
            raise ScenarioError(f"{t.path}.legs: only a path = \"manoeuvre\" target has legs")
        return TargetPath(path, position, t.pair("velocity_mps", (0.0, 0.0), "velocity_mps"))
    raw = t.data.get("legs")
    if not isinstance(raw, list) or not raw:
        raise ScenarioError(f"{t.path}.legs: a manoeuvre path needs [[...legs]] tables "
                            "(duration_s, speed_mps, turn_deg_s, course_deg)")
    legs = []
    for i, item in enumerate(raw):
        leg = Table(item, f"{t.path}.legs[{i}]")
        leg.check_unknown(_LEG_FIELDS)
        if "duration_s" not in leg.data:
            raise ScenarioError(f"{leg.path}.duration_s: missing (seconds the leg lasts)")
        course: Any = leg.data.get("course_deg")
        legs.append(Leg(
            duration_s=leg.number("duration_s", 0.0, lo=0.0, lo_open=True, limit="duration_s"),
            speed_mps=leg.number("speed_mps", 0.0, lo=0.0, hi=MAX_SPEED_MPS),
            turn_deg_s=leg.number("turn_deg_s", 0.0, lo=-180.0, hi=180.0),
            course_deg=None if course is None else leg.number("course_deg", 0.0)))
    try:
        m = ManoeuvrePath(tuple(legs), accel_mps2=t.number("accel_mps2", 2.0, lo=0.0,
                                                           lo_open=True, hi=3.0),
                          course_deg=t.number("course_deg", 0.0),
                          repeat=t.boolean("repeat", True))
    except ValueError as exc:
        raise ScenarioError(f"{t.path}.{exc}") from None
    return TargetPath(path, position, (0.0, 0.0), m)
