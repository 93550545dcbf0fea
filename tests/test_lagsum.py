"""The lagsum rule pinned to the delayed-information optimum (a filter over exactly the
observations that can have arrived) on the ring and ring-k, equal to relay under link
loss where every path is one run round the ring, and refused on other graphs; its batch
mirror is held to the core in test_batch."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fleettrack.core.follower import FusionConfig
from fleettrack.core.topology import TopologySpec
from fleettrack.evaluation.reference import run_reference
from fleettrack.rules.relay.core import max_delay
from fleettrack.scenario import Scenario, ScenarioError, load_scenario, parse_scenario
from fleettrack.scenario.world import generate
from tests.conftest import SCENARIO_DIR
from tests.test_relay import filter_over

TOL = 1e-9


def lagsum(n: int, spec: TopologySpec, rounds: int = 3, duration_s: float = 2.5,
           rule: str = "lagsum", **changes) -> Scenario:
    sc = load_scenario(SCENARIO_DIR / "nominal.toml")
    return dataclasses.replace(sc, duration_s=duration_s, n_uavs=n, topology=spec,
                               radius_m=4.0 * n, fusion=FusionConfig(rule, rounds), **changes)


@pytest.mark.heavy
@pytest.mark.parametrize(("spec", "n", "rounds"), [
    (TopologySpec("ring"), 8, 3), (TopologySpec("ring"), 9, 1), (TopologySpec("ring"), 10, 2),
    (TopologySpec("ring-k", 2), 11, 1), (TopologySpec("ring-k", 2), 12, 2),
    (TopologySpec("complete"), 6, 1)])
def test_lagsum_is_the_delayed_information_optimum(spec: TopologySpec, n: int, rounds: int
                                                   ) -> None:
    """Follower i knows j's observation of step t from step t + ceil(d_ij / r) - 1 on: its
    estimate is the filter over exactly those observations, as relay's."""
    sc = lagsum(n, spec, rounds)
    hops = sc.graph.hops()
    lag = np.maximum(0, np.ceil(hops / rounds).astype(int) - 1)
    world = generate(sc, 1, 5)
    ref = run_reference(world, 0)
    K = world.steps
    steps = np.arange(K)
    for k in sorted({0, 1, int(lag.max()), K // 2, K - 1}):
        for i in range(n):
            known = steps[:, None] + lag[i][None, :] <= k  # (K, N): (t, j) arrived by k
            x, P = filter_over(world, 0, known, k)
            np.testing.assert_allclose(ref.x[k, i], x, rtol=TOL, atol=TOL)
            np.testing.assert_allclose(ref.P[k, i], P, rtol=TOL, atol=TOL)


def test_a_lost_message_delays_what_lagsum_knows_as_relay() -> None:
    """On the ring every follower's news comes one way round each side, so a lost message
    costs lagsum what it costs relay: the estimates are relay's, step by step (a seed where
    no loss falls where the two sides' runs meet; `test_where_the_runs_meet`)."""
    sc = lagsum(9, TopologySpec("ring"), 2, duration_s=4.0)
    sc = dataclasses.replace(sc, links=dataclasses.replace(sc.links, loss_p=0.3))
    ours = run_reference(generate(sc, 1, 7), 0)
    relay = dataclasses.replace(sc, fusion=FusionConfig("relay", 2))
    theirs = run_reference(generate(relay, 1, 7), 0)
    assert max_delay(sc.graph.hops(), 2) >= 1
    np.testing.assert_allclose(ours.x, theirs.x, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(ours.P, theirs.P, rtol=1e-8, atol=1e-8)


def test_where_the_runs_meet_a_loss_can_cost_lagsum_what_relay_has() -> None:
    """Where the two sides' runs meet (the far side of the ring), a lost message can leave no
    pair of run lengths that adds up to N - 1: the step is then known without its farthest
    observations (never one twice: the covariance is never smaller than relay's, which
    knows the union)."""
    sc = lagsum(8, TopologySpec("ring"), 1, duration_s=4.0)
    sc = dataclasses.replace(sc, links=dataclasses.replace(sc.links, loss_p=0.3))
    ours = run_reference(generate(sc, 1, 7), 0)
    relay = dataclasses.replace(sc, fusion=FusionConfig("relay", 1))
    theirs = run_reference(generate(relay, 1, 7), 0)
    tr_ours = np.trace(ours.P[:, :, :2, :2], axis1=2, axis2=3)
    tr_relay = np.trace(theirs.P[:, :, :2, :2], axis1=2, axis2=3)
    assert (tr_ours >= tr_relay * (1 - 1e-9)).all()
    same = np.isclose(tr_ours, tr_relay, rtol=1e-9)
    assert 0.2 < same.mean() < 1.0  # often relay's, not always


@pytest.mark.parametrize(("spec", "n", "rounds", "lags"), [
    (TopologySpec("ring"), 12, 1, 2), (TopologySpec("ring-k", 2), 14, 1, 1)])
def test_a_capped_window_is_the_optimum_over_the_nearer_observations(
        spec: TopologySpec, n: int, rounds: int, lags: int) -> None:
    """fusion.lags = L below the graph's largest delay: a step leaves the window L steps
    later, known from the followers whose delay is at most L. The estimate is the filter
    over exactly those observations, and every message holds L + 1 entries."""
    sc = lagsum(n, spec, rounds, duration_s=2.0)
    sc = dataclasses.replace(sc, fusion=FusionConfig("lagsum", rounds, lags))
    hops = sc.graph.hops()
    lag = np.maximum(0, np.ceil(hops / rounds).astype(int) - 1)
    assert lags < lag.max()
    world = generate(sc, 1, 5)
    ref = run_reference(world, 0)
    K = world.steps
    steps = np.arange(K)
    for k in sorted({0, lags, lags + 1, int(lag.max()) + 2, K - 1}):
        for i in range(n):
            known = (steps[:, None] + lag[i][None, :] <= k) & (lag[i][None, :] <= lags)
            x, P = filter_over(world, 0, known, k)
            np.testing.assert_allclose(ref.x[k, i], x, rtol=TOL, atol=TOL)
            np.testing.assert_allclose(ref.P[k, i], P, rtol=TOL, atol=TOL)


def test_only_lagsum_takes_lags() -> None:
    with pytest.raises(ScenarioError, match="only fusion.rule \"lagsum\" takes lags"):
        parse_scenario({"fusion": {"rule": "relay", "lags": 2}})
    assert parse_scenario({"fusion": {"rule": "lagsum", "lags": 2}}).fusion.lags == 2


def test_lagsum_refuses_other_graphs_and_the_neighbour_sensor_test() -> None:
    with pytest.raises(ScenarioError, match="lagsum.*prediction"):
        parse_scenario({"fusion": {"rule": "lagsum"}, "fdi": {"sensor_test": "neighbours"}})
    sc = parse_scenario({"fusion": {"rule": "lagsum"}})
    assert sc.fdi.sensor_test == "prediction"
    with pytest.raises(ScenarioError, match="lagsum.*ring, ring-k or complete.*'range'"):
        parse_scenario({"fusion": {"rule": "lagsum"},
                        "fleet": {"topology": "range", "range_m": 80.0}})


def test_lagsum_flies() -> None:
    """The codec routes FLEET_LAGSUM (tests/test_lagsum_wire.py, tests/test_lagsum_live.py):
    a live fleet takes the rule."""
    from fleettrack.scenario.checks import check_live
    check_live(parse_scenario({"fusion": {"rule": "lagsum"}}))


def test_lagsum_refuses_a_model_that_adapts_and_takes_cv_where_none_is_named(tmp_path):
    text = (SCENARIO_DIR / "nominal.toml").read_text().replace('rule = "icf"',
                                                                       'rule = "lagsum"')
    assert 'rule = "lagsum"' in text and 'model = "cv"' in text
    unnamed = tmp_path / "unnamed.toml"
    unnamed.write_text(text.replace('model = "cv"\n', ""))
    assert load_scenario(unnamed).target.model == "cv"
    adaptive = tmp_path / "adaptive.toml"
    adaptive.write_text(text.replace('model = "cv"', 'model = "adaptive"'))
    with pytest.raises(ScenarioError, match="lagsum.*fixed model"):
        load_scenario(adaptive)
