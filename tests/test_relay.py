"""The relay rule pinned to closed forms: the centralized filter on a complete graph, and
the delayed-information optimum (a filter over exactly the observations that can have
arrived) on sparse graphs; its batch mirror is held to the core in test_batch."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fleettrack.core.follower import FusionConfig
from fleettrack.core.topology import TopologySpec
from fleettrack.evaluation.batch import run_batch
from fleettrack.evaluation.reference import run_reference
from fleettrack.rules.relay.core import max_delay
from fleettrack.scenario import Scenario, ScenarioError, load_scenario, parse_scenario
from fleettrack.scenario.spec import FaultSpec
from fleettrack.scenario.world import World, generate
from tests.conftest import SCENARIO_DIR, filterpy_filter

TOL = 1e-9


def relay(n: int, spec: TopologySpec, rounds: int = 3, duration_s: float = 4.0,
          **changes) -> Scenario:
    sc = load_scenario(SCENARIO_DIR / "nominal.toml")
    return dataclasses.replace(sc, duration_s=duration_s, n_uavs=n, topology=spec,
                               radius_m=4.0 * n, fusion=FusionConfig("relay", rounds), **changes)


def filter_over(world: World, run: int, known: np.ndarray, k: int) -> tuple[np.ndarray,
                                                                            np.ndarray]:
    """A plain filterpy KF from the prior through step k over the delivered observations
    (t, j) with known[t, j] (sequential updates)."""
    sc = world.scenario
    kf, u = filterpy_filter(sc)
    for t in range(k + 1):
        kf.predict(u=u)
        for j in range(sc.n_uavs):
            if known[t, j] and world.delivered[run, t, j]:
                kf.update(world.z[run, t, j], R=np.diag(world.var_m2[j]))
    return kf.x.copy(), kf.P.copy()


@pytest.mark.heavy
def test_relay_on_a_complete_graph_is_the_centralized_filter() -> None:
    sc = relay(5, TopologySpec("complete"), rounds=1, faults=(
        FaultSpec("loc", (2,), 1.0, end_s=2.5), FaultSpec("intermittent", (4,), 0.5, p=0.5)))
    assert max_delay(sc.graph.hops(), 1) == 0
    world = generate(sc, 2, 11)
    K = world.steps
    everything = np.ones((K, sc.n_uavs), dtype=bool)
    for r in range(2):
        ref = run_reference(world, r)
        for k in range(K):
            x, P = filter_over(world, r, everything, k)
            for i in range(sc.n_uavs):
                np.testing.assert_allclose(ref.x[k, i], x, rtol=TOL, atol=TOL)
                np.testing.assert_allclose(ref.P[k, i], P, rtol=TOL, atol=TOL)
    batch = run_batch(world)
    np.testing.assert_allclose(batch.err2, np.repeat(batch.central_err2[:, :, None], 5, -1),
                               rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(("spec", "n", "rounds"), [
    (TopologySpec("ring"), 8, 3), (TopologySpec("ring"), 8, 1), (TopologySpec("ring"), 9, 2),
    (TopologySpec("ring-k", 2), 11, 1)])
def test_relay_is_the_delayed_information_optimum(spec: TopologySpec, n: int, rounds: int
                                                  ) -> None:
    """Follower i hears j's observation of step t at the end of step t + ceil(d_ij / r) - 1:
    its estimate is the filter over exactly those observations."""
    sc = relay(n, spec, rounds, duration_s=2.5)
    hops = sc.graph.hops()
    lag = np.maximum(0, np.ceil(hops / rounds).astype(int) - 1)
    assert max_delay(hops, rounds) == lag.max() == max(0, math.ceil(hops.max() / rounds) - 1)
    world = generate(sc, 1, 5)
    ref = run_reference(world, 0)
    K = world.steps
    steps = np.arange(K)
    for k in (0, 1, lag.max(), K // 2, K - 1):
        for i in (0, n // 2):
            known = steps[:, None] + lag[i][None, :] <= k  # (K, N): (t, j) arrived by k
            x, P = filter_over(world, 0, known, k)
            np.testing.assert_allclose(ref.x[k, i], x, rtol=TOL, atol=TOL)
            np.testing.assert_allclose(ref.P[k, i], P, rtol=TOL, atol=TOL)
    # and not the centralized filter: on a sparse graph the delays cost something
    x, _ = filter_over(world, 0, np.ones((K, n), dtype=bool), K - 1)
    assert not np.allclose(ref.x[K - 1, 0], x, rtol=1e-6, atol=1e-6)


def test_relay_refuses_the_neighbour_sensor_test() -> None:
    with pytest.raises(ScenarioError, match="relay.*prediction"):
        parse_scenario({"fusion": {"rule": "relay"}, "fdi": {"sensor_test": "neighbours"}})
    sc = parse_scenario({"fusion": {"rule": "relay"}})
    assert sc.fdi.sensor_test == "prediction" and sc.fusion.rounds == 3


def test_fleet_processes_take_relay() -> None:
    """relay flies live (FLEET_RELAY, tests/test_relay_wire.py and test_relay_live.py)."""
    from fleettrack.scenario.checks import check_live
    check_live(parse_scenario({"fusion": {"rule": "relay"}}))
    check_live(parse_scenario({}))
