"""The range topology: links within R metres, from the followers' positions, per step."""

from __future__ import annotations

import dataclasses
import math
import tomllib

import numpy as np
import pytest

from fleettrack.core.follower import FusionConfig
from fleettrack.core.topology import (
    OutOfSlots,
    TopologySpec,
    build,
    formation_layout,
    in_force,
    links_in_range,
)
from fleettrack.evaluation.batch import run_batch
from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.scenario import Scenario, ScenarioError, load_scenario, parse_scenario
from fleettrack.scenario.checks import check_live
from fleettrack.scenario.world import generate
from tests.conftest import SCENARIO_DIR, filterpy_filter, inner_loop
from tests.test_batch import check_against_reference, fault, scenario

R_M = 55.0  # on a circle of radius 4N m: two followers on each side (chords 45-50 m, 59+ m)


def ranged(stem: str, duration_s: float, n: int = 8, range_m: float = R_M,
           **changes: object) -> Scenario:
    return scenario(stem, duration_s, n_uavs=n, radius_m=4.0 * n,
                    topology=TopologySpec("range", range_m=range_m), **changes)


def chord(n: int, h: int, radius_m: float) -> float:
    return 2.0 * radius_m * math.sin(math.pi * h / n)


# -- the core: graphs from positions ------------------------------------------------


def test_links_in_range_from_positions() -> None:
    p = np.array([[0.0, 0.0], [10.0, 0.0], [25.0, 0.0], [0.0, -10.0]])
    near = links_in_range(p, 15.0)
    assert near.tolist() == [[False, True, False, True], [True, False, True, True],
                             [False, True, False, False], [True, True, False, False]]
    assert (links_in_range(p, 10.0) == links_in_range(p, 10.0).T).all()  # symmetric
    assert links_in_range(p, 10.0)[0, 1]  # "within R" includes R
    # batched over leading axes
    assert links_in_range(np.stack([p, p * 3.0]), 15.0).shape == (2, 4, 4)


@pytest.mark.parametrize("n", [8, 16, 32, 64])
def test_range_on_the_formation_is_two_per_side(n: int) -> None:
    r = 4.0 * n
    assert chord(n, 2, r) < R_M < chord(n, 3, r)
    g = build(TopologySpec("range", range_m=R_M), n, r)
    k2 = build(TopologySpec("ring-k", 2), n)
    assert all(g.neighbours(i) == k2.neighbours(i) for i in range(1, n + 1))  # same order
    np.testing.assert_allclose(g.weights(), k2.weights())  # Metropolis-Hastings: 1/5


def test_graph_in_force_follows_the_positions() -> None:
    n, r = 8, 32.0
    slots = build(TopologySpec("range", range_m=R_M), n, r)
    home = formation_layout(n, r)
    assert in_force(slots, home).edges() == slots.edges()
    # the circle grows: only the ring links stay within range
    wide = in_force(slots, home * 1.4)
    assert wide.edges() == build(TopologySpec(), n).edges()
    np.testing.assert_allclose(wide.weights(), build(TopologySpec(), n).weights())
    # follower 1 flies off: no links, its neighbours' degrees (and weights) drop
    away = home.copy()
    away[0] = (500.0, 0.0)
    g = in_force(slots, away)
    assert g.neighbours(1) == () and g.neighbours(2) == (3, 8, 4)
    W = g.weights()
    assert W[0, 0] == 1.0 and W[1, 2] == pytest.approx(1.0 / 4.0)  # 2, 3: degree 3 now
    assert W[1, 3] == pytest.approx(1.0 / 5.0)  # UAV-4 keeps degree 4
    np.testing.assert_allclose(W.sum(axis=1), 1.0)
    np.testing.assert_allclose(W, W.T)
    # a pair within range that the formation never links: refused, naming both
    close = home.copy()
    close[4] = home[0] + (1.0, 0.0)
    with pytest.raises(OutOfSlots, match="followers 1 and 5 come within 55 m"):
        in_force(slots, close)


def test_range_needs_its_range_and_positions() -> None:
    with pytest.raises(ValueError, match="range_m > 0"):
        TopologySpec("range")
    from fleettrack.core.topology import range_graph
    with pytest.raises(ValueError, match="needs the followers' positions"):
        range_graph(TopologySpec("range", range_m=5.0), 4)


# -- the scenario -------------------------------------------------------------------


def parse(fleet: str) -> Scenario:
    return parse_scenario(tomllib.loads(f"[fleet]\n{fleet}\n"), "t")


def test_scenario_chooses_range() -> None:
    sc = parse('uavs = 16\nradius_m = 64\ntopology = "range"\nrange_m = 55')
    assert sc.topology == TopologySpec("range", range_m=55.0)
    assert sc.graph.neighbours(1) == (16, 2, 15, 3)
    assert sc.follower_config(3).neighbours == (2, 4, 1, 5)


@pytest.mark.parametrize("fleet, message", [
    ('topology = "range"', 'fleet.range_m: topology "range" needs range_m, the link range in '
                           'metres (e.g. range_m = 40)'),
    ('topology = "range"\nrange_m = 0', "fleet.range_m: must be > 0.0, got 0.0"),
    ('topology = "range"\nrange_m = "far"', "fleet.range_m: must be a finite number"),
    ('topology = "ring-k"\nrange_m = 40', 'fleet.range_m: only topology "range" takes range_m '
                                          "(topology is 'ring-k')"),
    ('range_m = 40', 'fleet.range_m: only topology "range" takes range_m'),
    ('topology = "range"\nrange_m = 40\nk = 2', 'fleet.k: only topology "ring-k" takes k'),
])
def test_scenario_range_errors(fleet: str, message: str) -> None:
    with pytest.raises(ScenarioError) as exc:
        parse(fleet)
    assert str(exc.value).startswith(message)
    assert "\n" not in str(exc.value)


def test_a_cn_fault_must_be_on_a_slot_link() -> None:
    base = 'uavs = 8\nradius_m = 32\ntopology = "range"\nrange_m = 55\n'
    ok = parse_scenario(tomllib.loads(f"[fleet]\n{base}\n[[faults]]\ntype = \"cn\"\n"
                                      "uavs = [1, 3]\nstart_s = 5\n"), "t")
    assert ok.faults[0].uavs == (1, 3)
    with pytest.raises(ScenarioError, match=r"1 and 5 are not linked in the range \(55 m\)"):
        parse_scenario(tomllib.loads(f"[fleet]\n{base}\n[[faults]]\ntype = \"cn\"\n"
                                     "uavs = [1, 5]\nstart_s = 5\n"), "t")


def test_live_takes_range_within_what_fleet_links_carries() -> None:
    check_live(parse('topology = "range"\nrange_m = 55'))  # flies: no error
    with pytest.raises(ScenarioError, match=r"^fleet.range_m: 1000 m links a follower to 7 "
                                            r"others .*at most 6 "):
        with_links_max(6, lambda: check_live(parse('topology = "range"\nrange_m = 1000')))


def with_links_max(n: int, f) -> None:
    from fleettrack.mavlink import framing
    old = framing.LINKS_MAX
    framing.LINKS_MAX = n
    try:
        f()
    finally:
        framing.LINKS_MAX = old


# -- the World and the batch engine ------------------------------------------------


def moving(sc: Scenario) -> np.ndarray:
    """(K, N, 2): the formation, which spreads out (second neighbours leave range) from 3 s
    to 6 s, while follower 1 flies 400 m off from 4 s to 9 s (no links at all), and then
    everyone comes back together."""
    K, n = sc.steps, sc.n_uavs
    t = sc.dt_s * np.arange(1, K + 1)
    home = formation_layout(n, sc.radius_m)
    pos = np.broadcast_to(home, (K, n, 2)).copy()
    spread = (t >= 3.0) & (t < 6.0)
    pos[spread] *= 1.4
    off = (t >= 4.0) & (t < 9.0)
    pos[off, 0] = (400.0, 0.0)
    return pos


def test_world_links_change_as_followers_move() -> None:
    sc = ranged("nominal", 12.0)
    static = generate(sc, 2, 3)
    assert static.in_range is not None and static.in_range.all()  # a rigid formation
    assert static.link_ok.all()
    w = generate(sc, 2, 3, positions=moving(sc))
    assert w.in_range is not None
    t = w.t_s
    k_spread, k_off, k_back = (int(np.searchsorted(t, s - 1e-9)) for s in (3.5, 7.0, 10.0))
    D = sc.graph.degree()
    assert D == 4
    # slots (left, right, left 2, right 2): spread out, only the ring links are in force
    assert w.in_range[k_spread, :2].all() and not w.in_range[k_spread, 2:].any()
    # UAV-1 away: no link of its own, and nobody links to it
    assert not w.in_range[k_off, :, 0].any()
    assert not w.link_ok[:, k_off, :, 0].any()
    assert not w.link_ok[:, k_off, :, 1, 0].any()  # UAV-2's left slot is UAV-1
    assert sc.graph.neighbours(3) == (2, 4, 1, 5)  # UAV-3: all but UAV-1 in force
    assert w.link_ok[:, k_off, :, 2][..., [0, 1, 3]].all()
    assert not w.link_ok[:, k_off, :, 2, 2].any()
    # back together: every link again
    assert w.in_range[k_back].all() and w.link_ok[:, k_back].all()
    # the draws are the static world's: only the links differ
    np.testing.assert_array_equal(w.z, static.z)


def test_positions_only_for_range() -> None:
    sc = scenario("nominal", 5.0)
    with pytest.raises(ValueError, match="range topology only"):
        generate(sc, 1, 1, positions=np.zeros((sc.steps, 8, 2)))
    sc = ranged("nominal", 5.0)
    with pytest.raises(ValueError, match=r"positions must be \(steps, uavs, 2\) = \(50, 8, 2\)"):
        generate(sc, 1, 1, positions=np.zeros((10, 8, 2)))


def with_faults(sc: Scenario) -> Scenario:
    return dataclasses.replace(sc, faults=(
        fault("bias", (2,), 2.0, end_s=10.0, x_m=12.0),
        fault("loc", (6,), 5.0, end_s=8.0),
        fault("cn", (1, 3), 1.0, end_s=3.5),  # a second-neighbour link (out of range 3-6 s)
        fault("cn", (5, 4), 2.0, direction="forward"),
        fault("link_loss", (7,), 1.0, p=0.4),
        fault("intermittent", (4,), 1.0, p=0.3),
    ))


CASES = {
    "icf-neighbour-test": lambda: with_faults(ranged("nominal", 12.0)),
    "icf-prediction-test": lambda: with_faults(ranged(
        "nominal", 12.0, fdi=dataclasses.replace(load_scenario(SCENARIO_DIR / "nominal.toml").fdi,
                                                 sensor_test="prediction"))),
    "ci": lambda: with_faults(ranged("nominal", 12.0, fusion=FusionConfig(rule="ci"))),
    "relay": lambda: with_faults(ranged(
        "nominal", 12.0, fusion=FusionConfig("relay", 3),
        fdi=dataclasses.replace(load_scenario(SCENARIO_DIR / "nominal.toml").fdi,
                                sensor_test="prediction"))),
    "icf-loss-n9": lambda: ranged(
        "nominal", 12.0, n=9, links=dataclasses.replace(
            load_scenario(SCENARIO_DIR / "nominal.toml").links, loss_p=0.2)),
}


@pytest.mark.heavy
@pytest.mark.parametrize("name", inner_loop(CASES, {"icf-neighbour-test", "relay"}))
def test_batch_equals_reference_on_a_moving_range_graph(name: str) -> None:
    sc = CASES[name]()
    batch = check_against_reference(sc, positions=moving(sc))
    if sc.faults:
        assert batch.cn.any() and batch.loc.any()


def test_a_follower_out_of_range_runs_its_local_filter() -> None:
    """UAV-1 away (4-9 s): each of its steps is a plain Kalman filter step (filterpy) from
    its last estimate with its own observation; before and after, it is fused."""
    sc = ranged("nominal", 12.0)
    w = generate(sc, 1, 7, positions=moving(sc))
    b = run_batch(w, record=True)
    assert b.P is not None and b.x is not None
    t = w.t_s
    off = np.flatnonzero((t >= 4.0 - 1e-9) & (t < 9.0 - 1e-9))
    kf, u = filterpy_filter(sc)
    for k in list(off[1:]) + [off[0] - 5, off[-1] + 5]:  # alone, then fused (not local)
        kf.x, kf.P = b.x[k - 1, 0, 0].copy(), b.P[k - 1, 0, 0].copy()
        kf.predict(u=u)
        assert w.delivered[0, k, 0]
        kf.update(w.z[0, k, 0], R=np.diag(w.var_m2[0]))
        local = np.allclose(b.x[k, 0, 0], kf.x, rtol=1e-9, atol=1e-9) and np.allclose(
            b.P[k, 0, 0], kf.P, rtol=1e-9, atol=1e-9)
        assert local == (k in off), k
    # and no CN alarm for the links that left range (they are away, not cut)
    assert not b.cn[off, 0].any()
    assert not b.cn[off, 0, 1, 0].any()  # UAV-2's slot for UAV-1


def test_static_range_graph_equals_ring_k2() -> None:
    """On the formation, range 55 m is ring-k k = 2: the same estimates (to rounding)."""
    rg = ranged("nominal", 10.0)
    k2 = dataclasses.replace(rg, topology=TopologySpec("ring-k", 2))
    a = run_batch(generate(rg, 3, 11), record=True)
    b = run_batch(generate(k2, 3, 11), record=True)
    assert a.x is not None and b.x is not None
    np.testing.assert_allclose(a.x, b.x, rtol=1e-9, atol=1e-9)


def test_montecarlo_on_range() -> None:
    sc = ranged("nominal", 20.0, fusion=FusionConfig("relay", 3),
                fdi=dataclasses.replace(load_scenario(SCENARIO_DIR / "nominal.toml").fdi,
                                        sensor_test="prediction"))
    out = evaluate(sc, 4, 1)
    assert out["mean"]["ratio_to_centralized"] < 1.05


def test_up_takes_range_with_relay_and_refuses_more_links_than_fleet_links_carries(
        tmp_path, capsys) -> None:
    import argparse

    from fleettrack.scenario.checks import check_live
    from tools import up
    p = tmp_path / "range.toml"
    p.write_text('[fleet]\ntopology = "range"\nrange_m = 40\n[fusion]\nrule = "relay"\n'
                 '[fdi]\nsensor_test = "prediction"\n')
    check_live(load_scenario(p))  # every rule flies on a range topology
    p.write_text('[fleet]\nuavs = 40\ntopology = "range"\nrange_m = 10000\n')
    parser = argparse.ArgumentParser()
    up.add_arguments(parser)
    assert up.run(parser.parse_args(["--scenario", str(p)])) == 2  # before anything starts
    err = capsys.readouterr().err
    assert "fleet.range_m: 10000 m links a follower to 39 others" in err
    assert "lower range_m" in err


def test_the_bound_on_a_range_graph_is_its_static_graphs() -> None:
    from fleettrack.evaluation.bound import ring_k, scenario_bound

    sc = ranged("nominal", 10.0, n=16)
    b = scenario_bound(sc)
    k2 = scenario_bound(sc, graph=ring_k(16, 2))
    assert b.mean_ratio == pytest.approx(k2.mean_ratio, rel=1e-12)
    assert 1.0 < b.mean_ratio < 1.02  # the table: 1.01 at N = 16
