"""Scenario files: parsing and validation.

Every error names the field (`faults[1].uav`) and says what is allowed, so a
user can fix the file without reading this code. Defaults are DESIGN.md's
reference setting.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, cast

from fleettrack.core import limits, models
from fleettrack.core.budget import BUDGETS, BudgetChoice
from fleettrack.core.fdi import SENSOR_TESTS, FdiConfig
from fleettrack.core.follower import FollowerConfig, FusionConfig, FusionRuleName
from fleettrack.core.radio import CHANNELS, SHARES, RadioSpec
from fleettrack.core.rules import FUSION_RULES, check_model, check_observation
from fleettrack.core.topology import TOPOLOGIES, Graph, TopologySpec, build, topology_of
from fleettrack.core.types import FaultKind
from fleettrack.faults import BY_NAME, SCHEDULED_TYPES
from fleettrack.mavlink.geo import Home
from fleettrack.mavlink.ids import MAX_UAV
from fleettrack.paths import MAX_ACCEL_MPS2, MAX_SPEED_MPS, Leg, ManoeuvrePath
from fleettrack.scenario.budget import adapts
from fleettrack.scenario.budget import fit as fit_budget
from fleettrack.scenario.multitarget import TargetsSpec, parse_targets

FAULT_TYPES: dict[str, FaultKind] = SCHEDULED_TYPES
"""Scenario fault types (from the one registry, `fleettrack.faults`)."""
SENSOR_FAULTS = frozenset(k for k, v in FAULT_TYPES.items() if v is FaultKind.SENSOR)


class ScenarioError(ValueError):
    """A scenario file is wrong; the message names the field and the problem."""


@dataclass(frozen=True, slots=True)
class TargetSpec:
    model: str = "adaptive"
    position_m: tuple[float, float] = (0.0, 0.0)
    velocity_mps: tuple[float, float] = (8.0, 6.0)
    q_a: float = 0.01
    gamma: float = 0.001
    b_mps: tuple[float, float] = (8.0, 6.0)
    q_m2: float = 0.01
    init_sigma_m: float = 10.0
    init_sigma_mps: float = 3.0
    from_tlog: str | None = None
    tlog_sysid: int | None = None
    path: str = "model"
    """Where the truth comes from: "model" (drawn from the motion model) or "manoeuvre"."""
    manoeuvre: ManoeuvrePath | None = None
    max_gap_s: float = 5.0
    """A capture's fixes further apart than this are a fix gap (reported, not scored)."""


@dataclass(frozen=True, slots=True)
class SensorSpec:
    sigma_m: float = 3.0
    rate_hz: float | None = None
    """Observations per second (None: one every step)."""
    gaps_s: tuple[tuple[float, float], ...] = ()
    """[start, end) intervals in which no follower gets an observation."""
    kind: str = "position"
    """"position" (the target's position, sigma_m per axis) or "bearing" (a detector on
    each follower: the line of sight to the target, `core.types.Detection`)."""
    bearing_sigma_deg: float = 1.0
    fov_deg: float = 90.0
    """The detector's horizontal field of view, centred on the vehicle's heading."""
    max_range_m: float = 200.0
    range_sigma_m: float | None = None
    """With a number, the detector also measures the range with this sigma."""

    @property
    def relative(self) -> bool:
        return self.kind == "bearing"

    def schedule(self, t_s: Any, dt_s: float) -> Any:
        """(K,) bool: an observation is due at step times `t_s`."""
        import numpy as np

        due = np.ones(t_s.shape, dtype=bool)
        if self.rate_hz is not None:
            every = int(round(1.0 / (self.rate_hz * dt_s)))
            k = np.rint(t_s / dt_s).astype(np.int64)
            due &= k % every == 0
        for a, b in self.gaps_s:
            due &= ~((t_s >= a - 1e-9) & (t_s < b - 1e-9))
        return due


@dataclass(frozen=True, slots=True)
class LinkSpec:
    loss_p: float = 0.0
    latency_ms: float = 0.0
    jitter_ms: float = 0.0


@dataclass(frozen=True, slots=True)
class FaultSpec:
    type: str
    uavs: tuple[int, ...]
    start_s: float
    end_s: float = math.inf
    direction: str = "both"
    p: float = 0.0
    burst: bool = False
    p_enter: float = 0.0
    p_exit: float = 1.0
    x_m: float = 0.0
    y_m: float = 0.0
    factor: float = 1.0
    source: str = "scheduled"

    @property
    def kind(self) -> FaultKind:
        return FAULT_TYPES[self.type]

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s + 1e-9 and t_s < self.end_s - 1e-9


DEFAULT_HOME = Home(47.397742, 8.545594, 488.0)
"""Where a scenario without a [home] table flies (the PX4 SITL default)."""


@dataclass(frozen=True, slots=True)
class Scenario:
    name: str
    description: str = ""
    dt_s: float = 0.1
    duration_s: float = 120.0
    score_from_s: float = 20.0
    n_uavs: int = 8
    radius_m: float = 30.0
    topology: TopologySpec = TopologySpec()
    seed: int = 1
    target: TargetSpec = TargetSpec()
    sensor: SensorSpec = SensorSpec()
    links: LinkSpec = LinkSpec()
    radio: RadioSpec | None = None  # no [radio]: links without capacity
    budget: BudgetChoice | None = None  # fusion.budget "radio": the rounds it chose
    fusion: FusionConfig = FusionConfig()
    fdi: FdiConfig = FdiConfig()
    home: Home = DEFAULT_HOME
    faults: tuple[FaultSpec, ...] = field(default_factory=tuple)
    path: str | None = None
    targets: TargetsSpec | None = None  # [targets]: many targets (scenario.multitarget)

    @property
    def steps(self) -> int:
        return int(round(self.duration_s / self.dt_s))

    @property
    def graph(self) -> Graph:
        """The communication graph in force (`[fleet] topology`)."""
        return topology_of(self)

    def model(self) -> models.MotionModel:
        return target_model(self.target, self.dt_s)

    def follower_config(self, uav: int) -> FollowerConfig:
        return FollowerConfig(
            uav=uav,
            n=self.n_uavs,
            model=self.model(),
            dt_s=self.dt_s,
            fusion=self.fusion,
            fdi=self.fdi,
            radius_m=self.radius_m,
            topology=self.topology,
        )

    def prior(self) -> tuple[Any, Any]:
        """Initial estimate (x0, P0) every follower starts from; the truth is drawn from it."""
        import numpy as np

        t = self.target
        if self.model().order == 1:
            x0 = np.array(t.position_m, dtype=float)
            P0 = np.eye(2) * t.init_sigma_m**2
        else:
            x0 = np.array([*t.position_m, *t.velocity_mps], dtype=float)
            P0 = np.diag([t.init_sigma_m**2] * 2 + [t.init_sigma_mps**2] * 2)
        return x0, P0

    def without_faults(self) -> Scenario:
        return replace(self, faults=(), name=f"{self.name} (fault-free)")


def target_model(t: TargetSpec, dt_s: float) -> models.MotionModel:
    """The filter's motion model: `target.model`, "adaptive" unless the scenario names one
    (its `q_a` is then only the nominal PSD a truth drawn from the model moves with)."""
    if t.model == "lti":
        return models.PaperLTI(t.gamma, t.b_mps, t.q_m2, dt_s)
    if t.model == "adaptive":
        return models.AdaptiveCV(q_a=t.q_a)
    return models.ConstantVelocity(t.q_a)


# -- parsing ---------------------------------------------------------------------


class _Table:
    """A TOML table with its path, handing out typed, checked values."""

    def __init__(self, data: dict[str, Any], path: str):
        if not isinstance(data, dict):
            raise ScenarioError(f"{path}: must be a table, got {type(data).__name__}")
        self.data = data
        self.path = path
        self.used: set[str] = set()

    def _name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def _raw(self, key: str) -> Any:
        self.used.add(key)
        return self.data.get(key)

    def number(self, key: str, default: float, *, lo: float | None = None,
               hi: float | None = None, lo_open: bool = False, limit: str | None = None
               ) -> float:
        """A number within [lo, hi] and, with `limit`, within that row of
        `core.limits.LIMITS` (its physical range)."""
        v = self._raw(key)
        if v is None:
            return default
        if not limits.finite_number(v):
            raise ScenarioError(f"{self._name(key)}: must be a finite number, "
                                f"got {limits.shown(v)}")
        v = float(v)
        if lo is not None and (v < lo or (lo_open and v == lo)):
            op = ">" if lo_open else ">="
            raise ScenarioError(f"{self._name(key)}: must be {op} {lo}, got {v}")
        if hi is not None and v > hi:
            raise ScenarioError(f"{self._name(key)}: must be <= {hi}, got {v}")
        if limit is not None:
            _limited(self._name(key), v, limit)
        return v

    def integer(self, key: str, default: int, *, lo: int | None = None,
                hi: int | None = None) -> int:
        v = self._raw(key)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, int):
            raise ScenarioError(f"{self._name(key)}: must be an integer, got {v!r}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise ScenarioError(f"{self._name(key)}: must be in {lo}..{hi}, "
                                f"got {limits.shown(v)}")
        return v

    def choice(self, key: str, default: str, allowed: tuple[str, ...]) -> str:
        v = self._raw(key)
        if v is None:
            return default
        if v not in allowed:
            raise ScenarioError(
                f"{self._name(key)}: {v!r} is not one of {', '.join(allowed)}"
            )
        return str(v)

    def string(self, key: str, default: str | None) -> str | None:
        v = self._raw(key)
        if v is None:
            return default
        if not isinstance(v, str):
            raise ScenarioError(f"{self._name(key)}: must be a string, got {v!r}")
        if "\0" in v:
            raise ScenarioError(f"{self._name(key)}: must not hold a NUL character")
        return v

    def boolean(self, key: str, default: bool) -> bool:
        v = self._raw(key)
        if v is None:
            return default
        if not isinstance(v, bool):
            raise ScenarioError(f"{self._name(key)}: must be true or false, got {v!r}")
        return v

    def pair(self, key: str, default: tuple[float, float], limit: str) -> tuple[float, float]:
        """[east, north], each within the row `limit` of `core.limits.LIMITS`."""
        v = self._raw(key)
        if v is None:
            return default
        if (
            not isinstance(v, list)
            or len(v) != 2
            or not all(limits.finite_number(e) for e in v)
        ):
            raise ScenarioError(f"{self._name(key)}: must be [east, north] numbers, "
                                f"got {limits.shown(v)}")
        for e in v:
            _limited(self._name(key), float(e), limit)
        return float(v[0]), float(v[1])

    def table(self, key: str) -> _Table:
        v = self._raw(key)
        return _Table({} if v is None else v, self._name(key))

    def check_unknown(self, allowed: set[str] | None = None) -> None:
        extra = set(self.data) - (allowed if allowed is not None else self.used)
        if extra:
            known = ", ".join(sorted(allowed if allowed is not None else self.used))
            raise ScenarioError(
                f"{self._name(sorted(extra)[0])}: unknown field (known here: {known})"
            )


def _limited(name: str, value: float, limit: str) -> float:
    try:
        return limits.check(name, value, limit)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None


_FAULT_FIELDS = {
    "type", "uav", "uavs", "start_s", "end_s", "direction", "p", "burst", "p_enter",
    "p_exit", "x_m", "y_m", "factor",
}


def _uav_list(t: _Table, n: int) -> tuple[int, ...]:
    name = t._name("uav")
    raw = t._raw("uav")
    many = t._raw("uavs")
    if raw is not None and many is not None:
        raise ScenarioError(f"{t.path}: give either uav or uavs, not both")
    value = raw if raw is not None else many
    if value is None:
        raise ScenarioError(f"{name}: missing (the follower this fault hits, 1..{n})")
    if value == "all":
        return tuple(range(1, n + 1))
    items = value if isinstance(value, list) else [value]
    out = []
    for u in items:
        if isinstance(u, bool) or not isinstance(u, int) or not 1 <= u <= n:
            raise ScenarioError(f"{name}: {u!r} is not a follower id 1..{n} (or \"all\")")
        out.append(u)
    if len(set(out)) != len(out):
        raise ScenarioError(f"{name}: repeated follower in {items!r}")
    return tuple(out)


def _fault(t: _Table, n: int, graph: Graph) -> FaultSpec:
    t.check_unknown(_FAULT_FIELDS)
    kind = t.choice("type", "", tuple(FAULT_TYPES))
    if not kind:
        raise ScenarioError(f"{t._name('type')}: missing (one of {', '.join(FAULT_TYPES)})")
    if kind == "link_loss" and t.data.get("uav") is None and t.data.get("uavs") is None:
        uavs: tuple[int, ...] = tuple(range(1, n + 1))
    else:
        uavs = _uav_list(t, n)
    start = t.number("start_s", 0.0, lo=0.0, limit="time_s")
    end = t.number("end_s", math.inf, lo=0.0, limit="time_s")
    if end <= start:
        raise ScenarioError(f"{t._name('end_s')}: must be after start_s ({start}), got {end}")
    if kind == "cn":
        if len(uavs) != 2:
            raise ScenarioError(f"{t._name('uavs')}: cn needs two followers [a, b], got {uavs}")
        if uavs[1] not in graph.neighbours(uavs[0]):
            raise ScenarioError(
                f"{t._name('uavs')}: a cn fault cuts a link, and {uavs[0]} and {uavs[1]} are "
                f"not linked in the {graph.spec.describe()} topology of {n} followers "
                f"(neighbours of {uavs[0]}: {', '.join(map(str, graph.neighbours(uavs[0])))})"
            )
    spec = FaultSpec(
        type=kind,
        uavs=uavs,
        start_s=start,
        end_s=end,
        direction=t.choice("direction", "both", ("both", "forward")),
        p=t.number("p", 0.5 if kind in ("intermittent", "spike", "link_loss") else 0.0,
                   lo=0.0, hi=1.0),
        burst=t.boolean("burst", False),
        p_enter=t.number("p_enter", 0.05, lo=0.0, hi=1.0),
        p_exit=t.number("p_exit", 0.5, lo=0.0, hi=1.0, lo_open=True),
        x_m=t.number("x_m", 0.0, limit=BY_NAME[kind].magnitude or "bias_m"),
        y_m=t.number("y_m", 0.0, limit=BY_NAME[kind].magnitude or "bias_m"),
        factor=t.number("factor", 10.0 if kind == "noise" else 1.0, lo=1.0,
                        limit="noise_factor"),
    )
    if kind in ("bias", "drift", "spike") and spec.x_m == 0 and spec.y_m == 0:
        raise ScenarioError(f"{t.path}: {kind} needs x_m and/or y_m (metres, or m/s for drift)")
    return spec


_LEG_FIELDS = {"duration_s", "speed_mps", "turn_deg_s", "course_deg"}


def _manoeuvre(target: _Table, wanted: bool) -> ManoeuvrePath | None:
    raw = target._raw("legs")
    accel = target.number("accel_mps2", 2.0, lo=0.0, lo_open=True, hi=MAX_ACCEL_MPS2)
    course = target.number("course_deg", 0.0)
    repeat = target.boolean("repeat", True)
    if not wanted:
        if raw is not None:
            raise ScenarioError("target.legs: only a path = \"manoeuvre\" target has legs")
        return None
    if not isinstance(raw, list) or not raw:
        raise ScenarioError("target.legs: a manoeuvre path needs [[target.legs]] tables "
                            "(duration_s, speed_mps, turn_deg_s, course_deg)")
    legs = []
    for i, item in enumerate(raw):
        t = _Table(item, f"target.legs[{i}]")
        t.check_unknown(_LEG_FIELDS)
        if t._raw("duration_s") is None:
            raise ScenarioError(f"{t._name('duration_s')}: missing (seconds the leg lasts)")
        c = t._raw("course_deg")
        legs.append(Leg(
            duration_s=t.number("duration_s", 0.0, lo=0.0, lo_open=True, limit="duration_s"),
            speed_mps=t.number("speed_mps", 0.0, lo=0.0, hi=MAX_SPEED_MPS),
            turn_deg_s=t.number("turn_deg_s", 0.0, lo=-180.0, hi=180.0),
            course_deg=None if c is None else t.number("course_deg", 0.0),
        ))
    try:
        return ManoeuvrePath(tuple(legs), accel_mps2=accel, course_deg=course, repeat=repeat)
    except ValueError as exc:
        raise ScenarioError(f"target.{exc}") from None


def _sensor(sensor: _Table, dt: float, duration: float) -> SensorSpec:
    sigma = sensor.number("sigma_m", 3.0, lo=0.0, lo_open=True, limit="sigma_m")
    rate = sensor._raw("rate_hz")
    if rate is not None:
        rate = sensor.number("rate_hz", 0.0, lo=0.0, lo_open=True, hi=1.0 / dt + 1e-9)
        every = 1.0 / (rate * dt)
        if abs(every - round(every)) > 1e-6:
            raise ScenarioError(
                f"sensor.rate_hz: {rate:g} Hz is not a whole number of steps of {dt:g} s "
                f"(use {1.0 / (dt * max(1, round(every))):g} Hz or change run.dt_s)")
    raw = sensor._raw("gaps_s")
    gaps: list[tuple[float, float]] = []
    if raw is not None:
        if not isinstance(raw, list):
            raise ScenarioError("sensor.gaps_s: must be a list of [start_s, end_s] pairs")
        for i, g in enumerate(raw):
            ok = (isinstance(g, list) and len(g) == 2
                  and all(isinstance(e, int | float) and not isinstance(e, bool) for e in g))
            if not ok or not 0 <= g[0] < g[1] <= limits.LIMITS["time_s"].hi:
                raise ScenarioError(f"sensor.gaps_s[{i}]: must be [start_s, end_s] with "
                                    f"0 <= start_s < end_s <= "
                                    f"{limits.LIMITS['time_s'].hi:g}, got {limits.shown(g)}")
            gaps.append((float(g[0]), float(g[1])))
    kind = sensor.choice("kind", "position", SENSOR_KINDS)
    if kind == "position":
        return SensorSpec(sigma_m=sigma, rate_hz=rate, gaps_s=tuple(gaps))
    rng = sensor._raw("range_sigma_m")
    return SensorSpec(
        sigma_m=sigma, rate_hz=rate, gaps_s=tuple(gaps), kind=kind,
        bearing_sigma_deg=sensor.number("bearing_sigma_deg", 1.0, lo=0.0, lo_open=True,
                                        hi=45.0),
        fov_deg=sensor.number("fov_deg", 90.0, lo=0.0, lo_open=True, hi=360.0),
        max_range_m=sensor.number("max_range_m", 200.0, lo=0.0, lo_open=True, hi=1e5),
        range_sigma_m=None if rng is None else sensor.number("range_sigma_m", 1.0, lo=0.0,
                                                             lo_open=True, hi=1e4))


SENSOR_KINDS = ("position", "bearing")


def _radio(radio: _Table, dt: float) -> RadioSpec:
    """`[radio]`: the air rate, the channel, the MTU, the queue, latency and bursty loss."""
    capacity = radio.number("capacity_bps", 250_000.0, lo=0.0, lo_open=True, hi=1e10)
    spec = RadioSpec(
        capacity_bps=capacity,
        channel=radio.choice("channel", "shared", CHANNELS),
        share=radio.choice("share", "fleet", SHARES),
        mtu_bytes=radio.integer("mtu_bytes", 252, lo=16, hi=65535),
        overhead_bytes=radio.integer("overhead_bytes", 0, lo=0, hi=1024),
        queue_bytes=radio.integer("queue_bytes", 0, lo=0, hi=1 << 30),
        queue_ms=radio.number("queue_ms", dt * 1e3, lo=0.0, limit="latency_ms"),
        latency_ms=radio.number("latency_ms", 0.0, lo=0.0, limit="latency_ms"),
        p_good_to_bad=radio.number("p_good_to_bad", 0.0, lo=0.0, hi=1.0),
        p_bad_to_good=radio.number("p_bad_to_good", 1.0, lo=0.0, hi=1.0),
        loss_good=radio.number("loss_good", 0.0, lo=0.0, hi=1.0),
        loss_bad=radio.number("loss_bad", 0.0, lo=0.0, hi=1.0),
    )
    if spec.channel == "link" and "share" in radio.data:
        raise ScenarioError("radio.share: only channel \"shared\" is shared "
                            "(channel is \"link\": every link has capacity_bps of its own)")
    if spec.p_good_to_bad > 0 and spec.p_bad_to_good == 0:
        raise ScenarioError("radio.p_bad_to_good: must be > 0 when p_good_to_bad is set "
                            "(else a link that turns bad stays bad for good)")
    if spec.latency_ms / 1e3 >= dt:
        raise ScenarioError(f"radio.latency_ms: {spec.latency_ms:g} ms is not shorter than "
                            f"the step ({dt * 1e3:g} ms): every message would be late")
    radio.check_unknown()
    return spec


def fusion_config(rule: str, iterations: int, lags: int) -> FusionConfig:
    """`[fusion]` as a FusionConfig; its ValueError (a key the rule does not take) as a
    ScenarioError."""
    try:
        return FusionConfig(rule=rule, iterations=iterations, lags=lags)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc


def parse_scenario(data: dict[str, Any], name: str = "scenario", path: str | None = None
                   ) -> Scenario:
    top = _Table(data, "")
    run = top.table("run")
    fleet = top.table("fleet")
    target = top.table("target")
    sensor = top.table("sensor")
    links = top.table("links")
    fus = top.table("fusion")
    fdi = top.table("fdi")
    home = top.table("home")
    dt = run.number("dt_s", 0.1, lo=0.0, lo_open=True, limit="dt_s")
    duration = run.number("duration_s", 120.0, lo=dt, limit="duration_s")
    n = fleet.integer("uavs", 8, lo=3, hi=MAX_UAV)  # followers are MAVLink systems 1..99
    kind = fleet.choice("topology", "ring", tuple(TOPOLOGIES))
    k_default = 2 if kind == "ring-k" else 1
    if kind != "ring-k" and "k" in fleet.data:
        raise ScenarioError(f"fleet.k: only topology \"ring-k\" takes k (topology is {kind!r})")
    if kind != "range" and "range_m" in fleet.data:
        raise ScenarioError(f"fleet.range_m: only topology \"range\" takes range_m "
                            f"(topology is {kind!r})")
    if kind == "range" and "range_m" not in fleet.data:
        raise ScenarioError("fleet.range_m: topology \"range\" needs range_m, the link range "
                            "in metres (e.g. range_m = 40)")
    radius = fleet.number("radius_m", 30.0, lo=0.0, limit="radius_m")
    topo = TopologySpec(kind, fleet.integer("k", k_default, lo=1, hi=n),
                        fleet.number("range_m", 0.0, lo=0.0, lo_open=True, limit="range_m")
                        if kind == "range" else 0.0)
    try:
        graph = build(topo, n, radius)
    except ValueError as exc:
        raise ScenarioError(f"fleet.topology: {exc}") from None
    tgt = TargetSpec(
        model=target.choice("model", "adaptive", ("adaptive", "cv", "lti")),
        position_m=target.pair("position_m", (0.0, 0.0), "position_m"),
        velocity_mps=target.pair("velocity_mps", (8.0, 6.0), "velocity_mps"),
        q_a=target.number("q_a", 0.01, lo=0.0, limit="q_a"),
        gamma=target.number("gamma", 0.001, lo=0.0, lo_open=True, hi=0.999999),
        b_mps=target.pair("b_mps", (8.0, 6.0), "velocity_mps"),
        q_m2=target.number("q_m2", 0.01, lo=0.0, limit="q_m2"),
        init_sigma_m=target.number("init_sigma_m", 10.0, lo=0.0, lo_open=True,
                                   limit="init_sigma_m"),
        init_sigma_mps=target.number("init_sigma_mps", 3.0, lo=0.0, lo_open=True,
                                     limit="init_sigma_mps"),
        from_tlog=target.string("from_tlog", None),
        tlog_sysid=target.integer("tlog_sysid", 0, lo=0, hi=255) or None,
        path=target.choice("path", "model", ("model", "manoeuvre")),
        max_gap_s=target.number("max_gap_s", 5.0, lo=0.0, lo_open=True, limit="max_gap_s"),
    )
    tgt = replace(tgt, manoeuvre=_manoeuvre(target, tgt.path == "manoeuvre"))
    if tgt.manoeuvre is not None and tgt.from_tlog is not None:
        raise ScenarioError("target.path: \"manoeuvre\" and target.from_tlog both give the "
                            "target's path: keep one")
    sens = _sensor(sensor, dt, duration)
    rule = cast(FusionRuleName, fus.choice("rule", "icf", tuple(FUSION_RULES)))
    budget = fus.choice("budget", "none", BUDGETS)
    try:
        check_model(FUSION_RULES[rule], target_model(tgt, dt))
    except ValueError as exc:
        if "model" in target.data:
            raise ScenarioError(f"target.model: {exc}") from None
        tgt = replace(tgt, model="cv")  # no model named: the rule's, CV with target.q_a
    window = fdi.integer("window", 10, lo=1, hi=1000)
    min_samples = fdi.integer("min_samples", min(5, window), lo=1, hi=1000)
    if min_samples > window:
        raise ScenarioError(
            f"fdi.min_samples: must be <= fdi.window ({window}), got {min_samples}"
        )
    scenario = Scenario(
        name=_run_name(str(top.string("name", name))),
        description=_description(str(top.string("description", ""))),
        dt_s=dt,
        duration_s=duration,
        score_from_s=run.number("score_from_s", 20.0, lo=0.0, hi=duration),
        n_uavs=n,
        radius_m=radius,
        topology=topo,
        seed=run.integer("seed", 1, lo=0, hi=2**63 - 1),
        target=tgt,
        sensor=sens,
        links=LinkSpec(
            loss_p=links.number("loss_p", 0.0, lo=0.0, hi=1.0),
            latency_ms=links.number("latency_ms", 0.0, lo=0.0, limit="latency_ms"),
            jitter_ms=links.number("jitter_ms", 0.0, lo=0.0, limit="latency_ms"),
        ),
        fusion=fusion_config(rule, fus.integer("iterations", 3, lo=1, hi=20),
                             fus.integer("lags", 0, lo=0, hi=254)),
        fdi=FdiConfig(
            loc_timeout_s=fdi.number("loc_timeout_s", 0.35, lo=0.0, lo_open=True,
                                     limit="timeout_s"),
            cn_timeout_s=fdi.number("cn_timeout_s", 0.35, lo=0.0, lo_open=True,
                                    limit="timeout_s"),
            alpha=fdi.number("alpha", 0.0001, lo=0.0, lo_open=True, hi=0.5, limit="alpha"),
            window=window,
            min_samples=min_samples,
            # the neighbour-observation test, which no manoeuvre fools, unless there is
            # nothing to compare with (fusion "local" sends no first-round messages)
            sensor_test=fdi.choice("sensor_test", "prediction"
                                   if rule in ("local", "relay", "lagsum") or sens.relative
                                   else "neighbours", tuple(SENSOR_TESTS)),
            neighbour_gate_alpha=fdi.number("neighbour_gate_alpha", 0.0, lo=0.0, hi=0.5),
        ),
        home=Home(
            lat_deg=home.number("lat_deg", 47.397742, lo=-90.0, hi=90.0),
            lon_deg=home.number("lon_deg", 8.545594, lo=-180.0, hi=180.0),
            alt_m=home.number("alt_m", 488.0, limit="home_alt_m"),
        ),
        path=path,
    )
    if scenario.fdi.sensor_test == "neighbours" and scenario.fusion.rule in ("relay", "lagsum"):
        raise ScenarioError("fdi.sensor_test: \"neighbours\" reads the first-round messages "
                            "as consensus contributions, and fusion.rule "
                            f"\"{scenario.fusion.rule}\" sends observations; use "
                            "sensor_test = \"prediction\"")
    if scenario.fusion.rule == "lagsum" and scenario.topology.kind not in ("ring", "ring-k",
                                                                          "complete"):
        raise ScenarioError(f"fusion.rule \"lagsum\" sums runs of followers round a ring: "
                            f"fleet.topology must be ring, ring-k or complete, got "
                            f"{scenario.topology.kind!r} (use fusion.rule \"relay\")")
    if scenario.fdi.sensor_test == "neighbours" and scenario.fusion.rule == "local":
        raise ScenarioError("fdi.sensor_test: \"neighbours\" compares each follower with what "
                            "its neighbours observed, which fusion.rule \"local\" never sends; "
                            "use sensor_test = \"prediction\" or fusion icf / ci")
    if sens.relative:
        check_relative(scenario)
    if scenario.fdi.neighbour_gate_alpha and scenario.fusion.rule == "relay":
        raise ScenarioError("fdi.neighbour_gate_alpha: fusion.rule \"relay\" sends "
                            "observations, not estimates, and the gate tests estimates; "
                            "use icf, ci or local, or leave the gate off")
    if sens.rate_hz is not None:
        period = 1.0 / sens.rate_hz
        if scenario.fdi.loc_timeout_s <= period:
            raise ScenarioError(
                f"fdi.loc_timeout_s: {scenario.fdi.loc_timeout_s:g} s is not longer than the "
                f"observation period {period:g} s (sensor.rate_hz {sens.rate_hz:g}): every "
                f"follower would report LOC between observations; set it above {period:g}")
    if "radio" in data:
        scenario = replace(scenario, radio=_radio(top.table("radio"), dt))
    if "targets" in data:
        scenario = replace(scenario, targets=parse_targets(top.table("targets"), duration, n))
    raw_faults = top._raw("faults")
    if raw_faults is None:
        raw_faults = []
    if not isinstance(raw_faults, list):
        raise ScenarioError("faults: must be an array of tables ([[faults]])")
    faults = tuple(_fault(_Table(f, f"faults[{i}]"), n, graph)
                   for i, f in enumerate(raw_faults))
    for table in (run, fleet, target, sensor, links, fus, fdi, home):
        table.check_unknown()
    top.check_unknown({"name", "description", "run", "fleet", "target", "sensor", "links",
                       "radio", "fusion", "fdi", "home", "faults", "targets"})
    scenario = replace(scenario, faults=faults)
    check_size(scenario)
    if budget == "radio":
        scenario = _fit_budget(scenario)
    check_extent(scenario)
    return scenario


def _fit_budget(scenario: Scenario) -> Scenario:
    """`fusion.budget = "radio"`: the most rounds up to fusion.iterations that fit the
    radio (`scenario.budget.fit`), kept with the choice for `up` and `montecarlo`."""
    try:
        choice = fit_budget(scenario)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    if not adapts(scenario):
        return replace(scenario, budget=choice)
    fusion = replace(scenario.fusion, iterations=choice.rounds)
    return replace(scenario, fusion=fusion, budget=choice)


def check_relative(scenario: Scenario) -> None:
    """ScenarioError (one line) for what a detector's observations cannot run with."""
    try:
        check_observation(scenario.fusion.kind, "relative")
    except ValueError as exc:
        raise ScenarioError(f"sensor.kind \"bearing\": {exc}") from None
    if scenario.target.model == "adaptive":
        raise ScenarioError("sensor.kind \"bearing\": the adaptive model estimates its "
                            "process noise from position observations; set "
                            "target.model = \"cv\" (or \"lti\")")
    if scenario.fdi.sensor_test == "neighbours":
        raise ScenarioError("fdi.sensor_test: \"neighbours\" reads a neighbour's position "
                            "observation out of its message, and a detection is a bearing; "
                            "use sensor_test = \"prediction\"")


def check_extent(scenario: Scenario) -> None:
    """ScenarioError unless the target, as the scenario draws it, stays within the
    position and speed rows of `core.limits` for the whole run (start, drift and three
    standard deviations of its process noise): beyond them a follower would take its own
    neighbours' true estimates for forgeries. A capture's path is not judged here."""
    t = scenario.target
    if t.from_tlog is not None:
        return
    T = scenario.duration_s
    p0 = math.hypot(*t.position_m)
    pos_max, speed_max = limits.LIMITS["position_m"].hi, limits.LIMITS["velocity_mps"].hi
    if t.path == "manoeuvre":
        reach, speed = p0 + MAX_SPEED_MPS * T, MAX_SPEED_MPS
    elif t.model == "lti":
        reach = p0 + math.hypot(*t.b_mps) * T + 3.0 * math.sqrt(t.q_m2 * scenario.steps)
        speed = 0.0
    else:
        v0 = math.hypot(*t.velocity_mps)
        speed = v0 + 3.0 * math.sqrt(t.q_a * T)
        reach = p0 + v0 * T + 3.0 * math.sqrt(t.q_a * T**3 / 3.0)
    if reach > pos_max or speed > speed_max:
        raise ScenarioError(
            f"run.duration_s: over {T:g} s the target may reach {reach:.3g} m from home at "
            f"{speed:.3g} m/s, beyond the {pos_max:g} m and {speed_max:g} m/s a follower "
            f"believes (target position_m, velocity_mps, q_a): shorten the run")


def _run_name(name: str) -> str:
    """The name names the run directory (`runs/NAME-...`): it must stay a file name."""
    try:
        return limits.check_name("name", name)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None


def _description(text: str) -> str:
    if len(text) > limits.DESCRIPTION_MAX_CHARS:
        raise ScenarioError(f"description: must be at most {limits.DESCRIPTION_MAX_CHARS} "
                            f"characters, got {len(text)}")
    return text


def check_size(scenario: Scenario, runs: int = 1) -> None:
    """ScenarioError, with the number, unless `runs` runs of `scenario` fit in
    `limits.MEMORY_MAX_BYTES`: steps x followers x (the working floats of one run, and
    what a study keeps of each run), float64s (`limits.FLOATS_PER_FOLLOWER_STEP`,
    `limits.FLOATS_KEPT_PER_RUN`)."""
    runs = max(1, runs)
    cells = scenario.steps * scenario.n_uavs
    need = cells * (limits.FLOATS_PER_FOLLOWER_STEP + limits.FLOATS_KEPT_PER_RUN * runs) * 8
    if need > limits.MEMORY_MAX_BYTES:
        raise ScenarioError(
            f"run: {scenario.steps} steps x {scenario.n_uavs} followers x {runs} run(s) need "
            f"about {need / 2**30:.3g} GiB, more than the {limits.MEMORY_MAX_BYTES / 2**30:g} "
            f"GiB allowed: shorten run.duration_s, lengthen run.dt_s or run fewer runs")


def with_duration(scenario: Scenario, duration_s: float | None, runs: int = 1) -> Scenario:
    """`scenario` flown for `duration_s` (a --duration; None: its own), checked as the
    file's run.duration_s is (at least one step, within its limit) and for size."""
    if duration_s is not None:
        try:
            limits.check("--duration", duration_s, "duration_s")
        except ValueError as exc:
            raise ScenarioError(str(exc)) from None
        if duration_s < scenario.dt_s:
            raise ScenarioError(f"--duration: {duration_s:g} s is shorter than one step "
                                f"(run.dt_s = {scenario.dt_s:g} s)")
        scenario = replace(scenario, duration_s=duration_s,
                           score_from_s=min(scenario.score_from_s, duration_s))
    check_size(scenario, runs)
    return scenario


def check_flight(scenario: Scenario, duration_s: float | None = None) -> Scenario:
    """Every scenario check a live flight makes (`up`, `python -m sim`, `python -m
    companion` alike): the scenario as flown for `duration_s`, or ScenarioError."""
    check_live(scenario)
    return with_duration(scenario, duration_s)


def check_live(scenario: Scenario) -> None:
    """ScenarioError unless the fleet processes can fly `scenario` (its fusion rule's
    messages have a MAVLink form; a range topology's links fit FLEET_LINKS)."""
    from fleettrack.mavlink.framing import LINKS_MAX  # the dialect: only when flying
    if scenario.targets is not None:
        raise ScenarioError("targets: a scenario with a targets section runs in montecarlo "
                            "only (the fleet processes track one target); leave it out to fly")
    degree = scenario.graph.degree()
    if scenario.topology.dynamic and degree > LINKS_MAX:
        raise ScenarioError(f"fleet.range_m: {scenario.topology.range_m:g} m links a follower "
                            f"to {degree} others on the formation; a live flight tells each "
                            f"at most {LINKS_MAX} (FLEET_LINKS): lower range_m")
    if not scenario.fusion.kind.flies_live:
        live = ", ".join(k for k, r in FUSION_RULES.items() if r.flies_live)
        raise ScenarioError(f"fusion.rule: {scenario.fusion.rule!r} runs in montecarlo only "
                            f"(its messages have no MAVLink form yet); to fly, use one of "
                            f"{live}")


TOML_MAX_BYTES = 1 << 20
"""A scenario or sweep file larger than this (1 MiB) is refused unread."""


def read_toml(path: Path, what: str, error: type[Exception]) -> dict[str, Any]:
    """A TOML file's table, or `error` in one line naming the file ("no such `what`",
    "not a regular file", too large, "not valid TOML: ...", nested too deep)."""
    import stat

    try:
        st = path.stat()
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except OSError as exc:
        raise error(f"{path}: cannot read it ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{path}: not a regular file (a {what} is a TOML file)")
    if st.st_size > TOML_MAX_BYTES:
        raise error(f"{path}: {st.st_size} bytes, more than the {TOML_MAX_BYTES} a {what} "
                    f"may have")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise error(f"{path}: not a TOML file this program reads: nested too deep") from None


def load_scenario(path: str | Path) -> Scenario:
    p = Path(path)
    data = read_toml(p, "scenario file", ScenarioError)
    try:
        return parse_scenario(data, name=p.stem, path=str(p))
    except ScenarioError as exc:
        raise ScenarioError(f"{p}: {exc}") from None
    except ValueError as exc:  # a core config refused a value the checks above let through
        raise ScenarioError(f"{p}: {exc}") from None


def scenario_digest(path: str | Path) -> bytes:
    """SHA-256 of a scenario file's canonical form: its table as JSON with sorted keys
    (comments, layout and key order do not count; any value does). The simulator and each
    companion compare theirs before a vehicle is armed."""
    import hashlib
    import json

    data = read_toml(Path(path), "scenario file", ScenarioError)
    canonical = json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                           default=str)
    return hashlib.sha256(canonical.encode("ascii")).digest()
