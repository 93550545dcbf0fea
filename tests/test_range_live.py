"""The range topology flies live: the hub links followers by their autopilots' positions,
FLEET_LINKS tells each companion its links in force, and its core follower runs on them."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fleettrack.core.follower import Follower
from fleettrack.core.link import LinkEmulator
from fleettrack.core.topology import (
    TopologySpec,
    build,
    formation_layout,
    in_force,
    split_in_range,
)
from fleettrack.core.types import FINAL_STAGE
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import framing, ids
from fleettrack.scenario import Scenario
from fleettrack.sim.hub import Forward, Hub
from tests.test_codec import relaxed, roundtrip

N, RADIUS_M, RANGE_M = 8, 32.0, 55.0  # on the formation: two neighbours on each side
SPEC = TopologySpec("range", range_m=RANGE_M)


def slots():
    return build(SPEC, N, RADIUS_M)


def home() -> np.ndarray:
    return formation_layout(N, RADIUS_M) + np.array([100.0, -50.0])  # anywhere: only distances


def away(uav: int, to: tuple[float, float] = (400.0, 400.0)) -> np.ndarray:
    p = home()
    p[uav - 1] = to
    return p


def range_hub(positions: np.ndarray | None = None) -> Hub:
    g = slots()
    link_ok = np.full((10, 2, N, g.degree()), True)
    hub = Hub(N, LinkEmulator(link_ok, N, 1, graph=g), 0.1, lockstep=True)
    for i in range(1, N + 1):
        hub.join(i, 0.0)
    hub.begin_step(0, home() if positions is None else positions)
    return hub


# -- the core: the graph in force, and a follower told its own part of it -----------


def test_split_in_range_keeps_slot_links_and_names_the_extra_pairs() -> None:
    p = away(1, tuple(home()[4] + [1.0, 0.0]))  # 1 right beside 5, across the formation
    graph, extra = split_in_range(slots(), p)
    assert extra == ((1, 4), (1, 5), (1, 6))  # within range, no slot link: left out
    assert graph.neighbours(1) == (7, 3)  # its slot neighbours still within range
    assert graph.neighbours(5) == (4, 6, 3, 7)  # 5 keeps its own slot links
    g, none = split_in_range(slots(), home())
    assert none == () and g.edges() == slots().edges()
    assert in_force(slots(), away(1)).edges() == split_in_range(slots(), away(1))[0].edges()


def test_set_neighbours_gives_set_links_weights_and_waits() -> None:
    from fleettrack.scenario import load_scenario
    from tests.conftest import SCENARIO_DIR
    sc = dataclasses.replace(load_scenario(SCENARIO_DIR / "nominal.toml"), topology=SPEC,
                             radius_m=RADIUS_M)
    g = in_force(sc.graph, away(1))
    x0, P0 = sc.prior()
    for uav in range(1, N + 1):
        a = Follower(sc.follower_config(uav), x0, P0)
        b = Follower(sc.follower_config(uav), x0, P0)
        a.set_links(0.1, g)
        b.set_neighbours(0.1, {j: len(g.neighbours(j)) for j in g.neighbours(uav)})
        assert (a._in_force, a._weights, a._weight) == (b._in_force, b._weights, b._weight)
        assert a.n == b.n == (1 if uav == 1 else N)
    with pytest.raises(ValueError, match=r"uav 2: \[6\] are not among its slot neighbours"):
        Follower(sc.follower_config(2), x0, P0).set_neighbours(0.1, {6: 4})


# -- the hub -------------------------------------------------------------------------


def test_on_the_formation_every_slot_link_is_in_force() -> None:
    hub = range_hub()
    assert hub.links(1) == {8: 4, 2: 4, 7: 4, 3: 4}  # slot order, each with its degree
    assert (hub.links_changed, hub.graph_changes, hub.extra_pairs) == (0, 0, 0)


def test_a_follower_out_of_range_is_dropped_counted_and_not_waited_for() -> None:
    hub = range_hub(away(1))
    assert hub.links(1) == {}
    assert hub.links(2) == {3: 3, 8: 3, 4: 4}  # 3 and 8 lost their links to 1 too
    assert (hub.links_changed, hub.graph_changes) == (4, 1)
    # 1's messages reach nobody: counted apart, not recorded (no Dropped action)
    assert hub.route(1, 1, 0, 100_000, b"one", 0.1) == []
    assert hub.drops == {"range": 4}
    # 3's round waits for 2, 4 and 5 only (1 is out of range): they release it
    out = [a for i in (2, 4) for a in hub.route(i, i, 0, 100_000, b"%d" % i, 0.1)]
    assert not any(isinstance(a, Forward) and a.dst == 3 for a in out)
    out = hub.route(5, 5, 0, 100_000, b"5", 0.1)
    assert {a.raw for a in out if isinstance(a, Forward) and a.dst == 3} == {b"2", b"4", b"5"}
    assert hub.route(2, 2, FINAL_STAGE, 100_000, b"f", 0.1) is not None
    assert hub.drops["range"] == 6  # 2 to 1: its round message, then its final
    # back on the formation next step: the links come back
    hub.begin_step(1, home())
    assert hub.links(1) == {8: 4, 2: 4, 7: 4, 3: 4}
    assert (hub.links_changed, hub.graph_changes) == (8, 2)


def test_a_pair_within_range_without_a_slot_link_is_ignored_and_counted() -> None:
    hub = range_hub(away(1, tuple(home()[4] + [1.0, 0.0])))  # beside 5, across the formation
    assert hub.extra_pairs == 3 and hub.links(1) == {7: 4, 3: 4} and 1 not in hub.links(5)
    out = hub.route(1, 1, 0, 100_000, b"x", 0.1)
    assert {a.dst for a in out if isinstance(a, Forward)} <= {7, 3}
    assert hub.drops == {"range": 2}  # 8 and 2 out of range; 4, 5, 6: no slot link, no route
    hub.begin_step(1, away(1, tuple(home()[4] + [1.0, 0.0])))
    assert hub.extra_pairs == 6  # pair-steps


def test_a_fixed_graph_tells_nothing() -> None:
    link_ok = np.full((10, 2, 4, 2), True)
    hub = Hub(4, LinkEmulator(link_ok, 4, 1), 0.1, True)
    hub.begin_step(0, np.zeros((4, 2)))  # positions do not matter
    assert hub.links(1) is None and not hub.dynamic


# -- FLEET_LINKS -----------------------------------------------------------------------


@relaxed
@given(t=st.floats(0.0, 1e5), uav=st.integers(1, 250),
       nbs=st.lists(st.integers(1, 250), unique=True, max_size=framing.LINKS_MAX),
       deg=st.integers(1, 255), lockstep=st.booleans())
def test_links_roundtrip(t, uav, nbs, deg, lockstep) -> None:
    flags = mc.LinksFlags.LOCKSTEP if lockstep else mc.LinksFlags.NONE
    out = roundtrip(mc.links_msg(t, uav, {j: deg for j in nbs}, flags))
    t2, uav2, degrees = mc.links_from_msg(out)
    assert (uav2, degrees, out.flags) == (uav, {j: deg for j in nbs}, int(flags))
    assert list(degrees) == nbs  # the order is kept
    assert t2 == pytest.approx(t, abs=1e-6)


def test_links_refuse_too_many_and_malformed() -> None:
    with pytest.raises(ValueError, match="at most 32 neighbours"):
        mc.links_msg(0.1, 1, {j: 1 for j in range(2, 35)})
    m = mc.links_msg(0.1, 1, {2: 3, 5: 4})
    m.neighbours[1] = 2  # listed twice
    with pytest.raises(ValueError, match="malformed"):
        mc.links_from_msg(m)
    m = mc.links_msg(0.1, 1, {2: 3})
    m.count = 40
    with pytest.raises(ValueError, match="count 40"):
        mc.links_from_msg(m)


def test_the_companion_runs_its_step_on_the_links_it_was_told() -> None:
    from companion.tracking import Tracking
    from fleettrack.scenario import load_scenario
    root = Path(__file__).resolve().parents[1]
    sc = load_scenario(root / "scenarios" / "range-16.toml")
    tr = Tracking(sc, 1, free=False)
    assert not tr.lockstep
    tr.links(mc.links_msg(0.1, 2, {}))  # someone else's
    assert tr.counters["foreign"] == 1
    tr.links(mc.links_msg(0.1, 1, {2: 3, 16: 4}, mc.LinksFlags.LOCKSTEP))
    assert tr.lockstep  # a lockstep hub: the round timer only guards against its death
    tr.tick(0.1, 0.0)
    f = tr.follower
    assert f.in_step and f._in_force == {2, 16}
    assert f._weights == {16: 0.2, 2: 0.25}  # 1 / (1 + max(2, d_j))
    tr.links(mc.links_msg(0.2, 1, {2: 99}))  # 2 is a slot neighbour: taken; 99 is a degree
    tr.links(mc.links_msg(0.2, 1, {9: 2}))  # 9 is no slot neighbour of 1: refused at the step
    tr.tick(0.2, 0.1)
    assert tr.counters["rejected"] == 1 and tr.follower._in_force == {2, 16}
    assert ids.GROUND_SYSTEM == 250


# -- real processes on loopback ------------------------------------------------------

ROOT = Path(__file__).resolve().parents[1]
RANGE_16 = ROOT / "scenarios" / "range-16.toml"
DURATION_S, SCORE_FROM_S = 20.0, 8.0


def fly_range_16(tmp_path: Path, range_m: float, duration_s: float = DURATION_S,
                 rule: str = "icf") -> tuple[Path, Scenario]:
    from fleettrack.scenario import load_scenario
    from tests.fleet_helpers import fleet_spec, fly
    text = RANGE_16.read_text().replace("duration_s = 120.0", f"duration_s = {duration_s}")
    text = text.replace("score_from_s = 20.0", f"score_from_s = {SCORE_FROM_S}")
    text = text.replace("range_m = 55.0", f"range_m = {range_m}")
    text = text.replace('rule = "icf"', f'rule = "{rule}"')
    scenario = tmp_path / "range-16.toml"
    scenario.write_text(text)
    out = tmp_path / "run"
    _, codes = fly(fleet_spec(out, scenario, duration_s=duration_s), timeout_s=250.0)
    assert codes == {**{f"uav{i}": 0 for i in range(1, 17)}, "sim": 0}, (
        codes, (out / "sim.log").read_text()[-3000:])
    return out, load_scenario(scenario)


def recorded_links(tlog: Path, dt_s: float) -> dict[tuple[int, int], dict[int, int]]:
    """(step, follower) -> the FLEET_LINKS it was told: {neighbour: degree}."""
    from fleettrack.tlog.reader import iter_tlog
    out = {}
    for r in iter_tlog(tlog, dialect=framing.DIALECT_MODULE):
        if r.ok and r.msg.get_msgId() == framing.MSG_FLEET_LINKS:
            t, uav, degrees = mc.links_from_msg(r.msg)
            out[(int(round(t / dt_s)) - 1, uav)] = degrees
    return out


def check_links_follow_positions(out: Path, sc: Scenario) -> int:
    """Every step's FLEET_LINKS are the graph in force at the autopilots' recorded
    positions (but for pairs within float32 rounding of the range); the number of
    slot-link changes they tell."""
    from fleettrack.evaluation.runlog import load_run
    run = load_run(out / "run.tlog")
    told = recorded_links(out / "run.tlog", sc.dt_s)
    K = run.est_x.shape[0]
    assert len(told) == K * 16
    g = sc.graph
    changes, before = 0, g.edges()
    for k in range(K):
        p = run.uav_pos[k]  # LOCAL_POSITION_NED: float32, the tick the step ran on
        graph, _ = split_in_range(g, p)
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        for i in range(1, 17):
            want = {j: len(graph.neighbours(j)) for j in graph.neighbours(i)}
            if want != told[(k, i)]:  # only a pair within float32 rounding of the range:
                # one of i's own slot links, or a neighbour's (which sets that one's degree)
                ends = {i, *g.neighbours(i)}
                near = [abs(d[a - 1, b - 1] - sc.topology.range_m) for a, b in g.edges()
                        if a in ends or b in ends]
                assert min(near) < 1e-3, (k, i, want, told[(k, i)])
        # the links told: a pair within rounding of the range counts as the hub decided it
        edges = {(min(i, j), max(i, j)) for i in range(1, 17) for j in told[(k, i)]}
        changes += len(edges ^ before)
        before = edges
    return changes


@pytest.mark.slow
@pytest.mark.fleet
@pytest.mark.timeout(300)
def test_range_16_flies_as_monte_carlo_run_0(tmp_path: Path) -> None:
    """range 55 m: while every slot link is in force (the autopilots near their slots) the
    live run is Monte Carlo run 0, to the sensor's wire resolution; every follower is
    within 20 % of its 200-run figure (a 40 s flight: over a shorter one run 0 itself is
    up to 25 % off the 200-run mean). (The simulated autopilots start still while the
    target moves at 10 m/s: catching up, the formation stretches, and late in the 20 s a
    second-neighbour link may leave the 55 m, from when the live graph is not run 0's.)"""
    from fleettrack.evaluation.batch import run_batch
    from fleettrack.evaluation.montecarlo import evaluate
    from fleettrack.evaluation.runlog import load_run
    from fleettrack.scenario.world import generate
    from tests.fleet_helpers import record_and_score
    out, sc = fly_range_16(tmp_path, 55.0, 40.0)
    sim = json.loads((out / "sim-stats.json").read_text())
    assert sim["finished"] and sim["missing"] == [] and sim["links"]["extra_pairs"] == 0
    assert check_links_follow_positions(out, sc) == sim["links"]["changed"]
    run = load_run(out / "run.tlog")
    K = run.est_x.shape[0]
    told = recorded_links(out / "run.tlog", sc.dt_s)
    full = [k for k in range(K) if all(len(told[(k, i)]) == 4 for i in range(1, 17))]
    first_change = next((k for k in range(K) if k not in full), K)
    assert first_change >= 100, first_change  # every link holds 10 s at least
    # a step the simulator ended on its barrier timeout is not run 0's either: a starved
    # machine (the simulator itself held off the CPU for a second or more) cuts rounds
    # short. The companions' dead-hub guard (0.6 s) can end the step before it, while the
    # simulator is not running: compare up to two steps before the first one
    upto = min([first_change, *(k - 2 for k in sim["barrier_timeout_steps"])])
    assert upto >= 20, (upto, sim["barrier_timeout_steps"])
    mc0 = run_batch(generate(sc, 1, sc.seed), record=True).x
    assert mc0 is not None
    # the sensor's fixes cross the wire as degE7 (about 1 cm): estimates agree to millimetres
    np.testing.assert_allclose(run.est_x[:upto, :, :2], mc0[:upto, 0, :, :2], atol=0.01)
    _, score = record_and_score(out)
    live = {u["id"]: u["rmse_estimate_m"] for u in score["uavs"]}
    many = evaluate(sc, 200, sc.seed)
    for u in many["uavs"]:
        assert live[u["id"]] == pytest.approx(u["rmse_estimate_m"], rel=0.2), (u, live)


@pytest.mark.slow
@pytest.mark.fleet
@pytest.mark.timeout(300)
@pytest.mark.parametrize("rule", ["icf", "relay"])
def test_range_links_drop_and_come_back_as_the_autopilots_move(tmp_path: Path, rule: str
                                                               ) -> None:
    """range 49 m, a hair above the 49.0 m chord to the second neighbour: as each autopilot
    follows its own estimate's slot, second-neighbour links go out of range and come back.
    Every companion is told the links of its step's positions, and nothing is waited for
    in vain (no barrier timeout). Both a consensus rule and the observation relay (whose
    observations then take other paths, some too late for its window) fly it."""
    out, sc = fly_range_16(tmp_path, 49.0, rule=rule)
    assert sc.fusion.rule == rule
    sim = json.loads((out / "sim-stats.json").read_text())
    assert sim["finished"] and sim["missing"] == []
    links = sim["links"]
    # each graph change is one link change or more; how many flicker varies from flight
    # to flight (10-22 link changes seen)
    assert links["graph_changes"] > 5 and links["changed"] >= links["graph_changes"], links
    assert links["extra_pairs"] == 0
    assert sim["drops"]["range"] > 0
    assert sim["barrier_timeouts"] == 0, sim
    assert check_links_follow_positions(out, sc) == links["changed"]
    for i in range(1, 17):
        c = json.loads((out / f"uav{i}-stats.json").read_text())["counters"]
        assert c.get("links_stale", 0) == 0 and c.get("rejected", 0) == 0, (i, c)
    # the companions ran on those graphs: the Monte Carlo engine given the autopilots'
    # recorded positions (float32: a pair within rounding of 49 m may link otherwise for
    # a step) gives the live estimates, which the formation's graph (run 0) does not.
    # How often run 0 is off varies from flight to flight (0.26-0.79 of the steps, measured):
    # an autopilot flies the setpoint that has arrived by its tick, and a setpoint can come
    # just after the step's barrier, so the positions (and which links flicker) differ.
    from fleettrack.evaluation.batch import run_batch
    from fleettrack.evaluation.runlog import load_run
    from fleettrack.scenario.world import generate
    run = load_run(out / "run.tlog")
    K = run.est_x.shape[0]
    upto = min([K, *(k - 2 for k in sim["barrier_timeout_steps"])])  # as above
    moved = run_batch(generate(sc, 1, sc.seed, positions=run.uav_pos[:K].astype(np.float64)),
                      record=True).x
    still = run_batch(generate(sc, 1, sc.seed), record=True).x
    assert moved is not None and still is not None

    def off(x: np.ndarray) -> np.ndarray:  # per step: is any follower's estimate 1 cm off
        return (np.abs(run.est_x[:upto, :, :2] - x[:upto, 0, :, :2]) > 0.01).any(axis=(1, 2))
    assert off(moved).mean() <= 0.03 and off(still).mean() > 0.05, (
        upto, off(moved).mean(), off(still).mean())
