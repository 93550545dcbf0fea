"""Scenario files: parsing and validation.

Every error names the field (`faults[1].uav`) and says what is allowed, so a
user can fix the file without reading this code. Defaults are DESIGN.md's
reference setting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, cast

from fleettrack.core import limits, models
from fleettrack.core.budget import BUDGETS, BudgetChoice
from fleettrack.core.encoding import ENCODINGS, Encoding
from fleettrack.core.fdi import SENSOR_TESTS, FdiConfig
from fleettrack.core.follower import FollowerConfig, FusionConfig, FusionRuleName
from fleettrack.core.radio import CHANNELS, SHARES, RadioSpec
from fleettrack.core.rules import FUSION_RULES, FusionRule, check_model, takes_round_test
from fleettrack.core.topology import TOPOLOGIES, Graph, TopologySpec, build, topology_of
from fleettrack.core.types import FaultKind
from fleettrack.faults import BY_NAME, SCHEDULED_TYPES
from fleettrack.mavlink.geo import Home
from fleettrack.mavlink.ids import MAX_UAV
from fleettrack.paths import MAX_ACCEL_MPS2, MAX_SPEED_MPS, Leg, ManoeuvrePath
from fleettrack.scenario.budget import adapts
from fleettrack.scenario.budget import fit as fit_budget
from fleettrack.scenario.checks import check_combinations, check_extent, check_size
from fleettrack.scenario.follow import FollowSpec, parse_follow
from fleettrack.scenario.multitarget import TargetsSpec, parse_targets
from fleettrack.scenario.table import ScenarioError, Table

FAULT_TYPES: dict[str, FaultKind] = SCHEDULED_TYPES
"""Scenario fault types (from the one registry, `fleettrack.faults`)."""
SENSOR_FAULTS = frozenset(k for k, v in FAULT_TYPES.items() if v is FaultKind.SENSOR)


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
    follow: FollowSpec = FollowSpec()  # [follow]: the follow feed (scenario.follow)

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


_FAULT_FIELDS = {
    "type", "uav", "uavs", "start_s", "end_s", "direction", "p", "burst", "p_enter",
    "p_exit", "x_m", "y_m", "factor",
}


def _uav_list(t: Table, n: int) -> tuple[int, ...]:
    name = t.name_of("uav")
    raw = t.raw("uav")
    many = t.raw("uavs")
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


def _fault(t: Table, n: int, graph: Graph) -> FaultSpec:
    t.check_unknown(_FAULT_FIELDS)
    kind = t.choice("type", "", tuple(FAULT_TYPES))
    if not kind:
        raise ScenarioError(f"{t.name_of('type')}: missing (one of {', '.join(FAULT_TYPES)})")
    if kind == "link_loss" and t.data.get("uav") is None and t.data.get("uavs") is None:
        uavs: tuple[int, ...] = tuple(range(1, n + 1))
    else:
        uavs = _uav_list(t, n)
    start = t.number("start_s", 0.0, lo=0.0, limit="time_s")
    end = t.number("end_s", math.inf, lo=0.0, limit="time_s")
    if end <= start:
        raise ScenarioError(f"{t.name_of('end_s')}: must be after start_s ({start}), got {end}")
    if kind == "cn":
        if len(uavs) != 2:
            raise ScenarioError(f"{t.name_of('uavs')}: cn needs two followers [a, b], got {uavs}")
        if uavs[1] not in graph.neighbours(uavs[0]):
            raise ScenarioError(
                f"{t.name_of('uavs')}: a cn fault cuts a link, and {uavs[0]} and {uavs[1]} are "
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


def _manoeuvre(target: Table, wanted: bool) -> ManoeuvrePath | None:
    raw = target.raw("legs")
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
        t = Table(item, f"target.legs[{i}]")
        t.check_unknown(_LEG_FIELDS)
        if t.raw("duration_s") is None:
            raise ScenarioError(f"{t.name_of('duration_s')}: missing (seconds the leg lasts)")
        c = t.raw("course_deg")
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


def _sensor(sensor: Table, dt: float, duration: float) -> SensorSpec:
    sigma = sensor.number("sigma_m", 3.0, lo=0.0, lo_open=True, limit="sigma_m")
    rate = sensor.raw("rate_hz")
    if rate is not None:
        rate = sensor.number("rate_hz", 0.0, lo=0.0, lo_open=True, hi=1.0 / dt + 1e-9)
        every = 1.0 / (rate * dt)
        if abs(every - round(every)) > 1e-6:
            raise ScenarioError(
                f"sensor.rate_hz: {rate:g} Hz is not a whole number of steps of {dt:g} s "
                f"(use {1.0 / (dt * max(1, round(every))):g} Hz or change run.dt_s)")
    raw = sensor.raw("gaps_s")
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
    rng = sensor.raw("range_sigma_m")
    return SensorSpec(
        sigma_m=sigma, rate_hz=rate, gaps_s=tuple(gaps), kind=kind,
        bearing_sigma_deg=sensor.number("bearing_sigma_deg", 1.0, lo=0.0, lo_open=True,
                                        hi=45.0),
        fov_deg=sensor.number("fov_deg", 90.0, lo=0.0, lo_open=True, hi=360.0),
        max_range_m=sensor.number("max_range_m", 200.0, lo=0.0, lo_open=True, hi=1e5),
        range_sigma_m=None if rng is None else sensor.number("range_sigma_m", 1.0, lo=0.0,
                                                             lo_open=True, hi=1e4))


SENSOR_KINDS = ("position", "bearing")


def _radio(radio: Table, dt: float) -> RadioSpec:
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


def fusion_config(rule: str, iterations: int, lags: int, encoding: str = "float64"
                  ) -> FusionConfig:
    """`[fusion]` as a FusionConfig; its ValueError (a key the rule does not take) as a
    ScenarioError."""
    try:
        return FusionConfig(rule=rule, iterations=iterations, lags=lags,
                            encoding=cast(Encoding, encoding))
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc


def parse_scenario(data: dict[str, Any], name: str = "scenario", path: str | None = None
                   ) -> Scenario:
    top = Table(data, "")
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
    n, radius, topo, graph = _fleet(fleet)
    tgt = _target(target)
    sens = _sensor(sensor, dt, duration)
    rule = cast(FusionRuleName, fus.choice("rule", "icf", tuple(FUSION_RULES)))
    budget = fus.choice("budget", "none", BUDGETS)
    try:
        check_model(FUSION_RULES[rule], target_model(tgt, dt))
    except ValueError as exc:
        if "model" in target.data:
            raise ScenarioError(f"target.model: {exc}") from None
        tgt = replace(tgt, model="cv")  # no model named: the rule's, CV with target.q_a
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
                             fus.integer("lags", 0, lo=0, hi=254),
                             fus.choice("encoding", "float64", ENCODINGS)),
        fdi=_fdi(fdi, FUSION_RULES[rule], fus.integer("iterations", 3, lo=1, hi=20), sens),
        home=Home(
            lat_deg=home.number("lat_deg", 47.397742, lo=-90.0, hi=90.0),
            lon_deg=home.number("lon_deg", 8.545594, lo=-180.0, hi=180.0),
            alt_m=home.number("alt_m", 488.0, limit="home_alt_m"),
        ),
        path=path,
    )
    check_combinations(scenario)
    if "radio" in data:
        scenario = replace(scenario, radio=_radio(top.table("radio"), dt))
    if "targets" in data:
        scenario = replace(scenario, targets=parse_targets(top.table("targets"), duration, n))
    if "follow" in data:
        scenario = replace(scenario, follow=parse_follow(top.table("follow")))
    faults = _faults(top.raw("faults"), n, graph)
    for table in (run, fleet, target, sensor, links, fus, fdi, home):
        table.check_unknown()
    top.check_unknown({"name", "description", "run", "fleet", "target", "sensor", "links",
                       "radio", "fusion", "fdi", "home", "faults", "targets", "follow"})
    scenario = replace(scenario, faults=faults)
    check_size(scenario)
    if budget == "radio":
        scenario = _fit_budget(scenario)
    check_extent(scenario)
    return scenario


def _fleet(fleet: Table) -> tuple[int, float, TopologySpec, Graph]:
    """[fleet]: the number of followers, the formation radius, the topology and its graph."""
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
    return n, radius, topo, graph


def _target(target: Table) -> TargetSpec:
    """[target]: the motion model, its start and noise, and where its path comes from."""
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
    return tgt


def _fdi(fdi: Table, rule: FusionRule, iterations: int, sens: SensorSpec) -> FdiConfig:
    """[fdi]: timeouts, the sensor test and its window, the neighbour gate."""
    window = fdi.integer("window", 10, lo=1, hi=1000)
    min_samples = fdi.integer("min_samples", min(5, window), lo=1, hi=1000)
    if min_samples > window:
        raise ScenarioError(
            f"fdi.min_samples: must be <= fdi.window ({window}), got {min_samples}"
        )
    return FdiConfig(
        loc_timeout_s=fdi.number("loc_timeout_s", 0.35, lo=0.0, lo_open=True,
                                 limit="timeout_s"),
        cn_timeout_s=fdi.number("cn_timeout_s", 0.35, lo=0.0, lo_open=True,
                                limit="timeout_s"),
        alpha=fdi.number("alpha", 0.0001, lo=0.0, lo_open=True, hi=0.5, limit="alpha"),
        window=window,
        min_samples=min_samples,
        # the neighbour-observation test, which no manoeuvre fools, unless there is
        # nothing to compare with (a rule whose first round it cannot read, a detector)
        sensor_test=fdi.choice("sensor_test", "neighbours"
                               if takes_round_test(rule, iterations) and not sens.relative
                               else "prediction", tuple(SENSOR_TESTS)),
        neighbour_gate_alpha=fdi.number("neighbour_gate_alpha", 0.0, lo=0.0, hi=0.5),
    )


def _faults(raw: Any, n: int, graph: Graph) -> tuple[FaultSpec, ...]:
    """[[faults]]: each one checked against the fleet it happens in."""
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise ScenarioError("faults: must be an array of tables ([[faults]])")
    return tuple(_fault(Table(f, f"faults[{i}]"), n, graph) for i, f in enumerate(raw))


def _fit_budget(scenario: Scenario) -> Scenario:
    """`fusion.budget = "radio"`: the most rounds up to fusion.iterations that fit the
    radio (`scenario.budget.fit`), kept with the choice for `up` and `montecarlo`."""
    try:
        choice = fit_budget(scenario)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    if not adapts(scenario):  # its rounds are fixed; its encoding is chosen
        fixed = replace(scenario.fusion, encoding=choice.encoding)
        return replace(scenario, fusion=fixed, budget=choice)
    fusion = replace(scenario.fusion, iterations=choice.rounds,
                     encoding=choice.encoding)
    return replace(scenario, fusion=fusion, budget=choice)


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
