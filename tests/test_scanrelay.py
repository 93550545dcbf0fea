"""The relay of scans: each follower's tracker on every scan it knows.

The oracle is the centralized tracker of the Monte Carlo (`tracker.Tracker` stepped on
all followers' scans of each instant) on the same seeded world: with as many rounds as
the ring's diameter every follower is it exactly; with fewer, one step later (the
delayed-information bound). A fleet whose followers share one `StepCache` is held to one
where each computes its own, under LOC, CN and a clutter-only sensor at once.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fleettrack.core.multitarget.fleetfusion import MultiTargetFdiConfig
from fleettrack.core.multitarget.scanrelay import (
    RelayedScan,
    ScanMessage,
    ScanRelayFleet,
    ScanRelayNode,
    StepCache,
)
from fleettrack.core.multitarget.tracker import Tracker
from fleettrack.core.multitarget.types import Scan, Track
from fleettrack.evaluation.mtfleet import TrackFaults, _clutter_scan, fleet_rule
from fleettrack.evaluation.mtworld import generate
from fleettrack.scenario import Scenario, load_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
R4 = 4.0 * np.eye(2)


def _short(name: str, duration_s: float) -> Scenario:
    return replace(load_scenario(str(SCENARIOS / name)), duration_s=duration_s)


def _same(a: tuple[Track, ...], b: tuple[Track, ...]) -> None:
    assert [t.track_id for t in a] == [t.track_id for t in b]
    for s, t in zip(a, b, strict=True):
        np.testing.assert_allclose(s.x, t.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(s.P, t.P, rtol=0, atol=1e-9)
        assert s.status == t.status


def _hops(scenario: Scenario, u: int) -> dict[int, int]:
    """Follower -> hops from u on the scenario's graph."""
    seen, edge = {u: 0}, [u]
    while edge:
        nxt = []
        for a in edge:
            for b in scenario.graph.neighbours(a):
                if b not in seen:
                    seen[b] = seen[a] + 1
                    nxt.append(b)
        edge = nxt
    return seen


def _relay(scenario: Scenario, rounds: int, share: bool = False,
           faults: TrackFaults | None = None) -> ScanRelayFleet:
    fleet = fleet_rule("relay", rounds, faults, share=share)(scenario, [])
    assert isinstance(fleet, ScanRelayFleet)
    return fleet


def test_with_the_diameters_rounds_every_follower_is_the_centralized_tracker() -> None:
    sc = _short("spread10.toml", 20.0)
    spec = sc.targets
    assert spec is not None
    world = generate(sc, 1, 5)
    centre = Tracker(spec.tracker_config(first_id=1))
    fleet = _relay(sc, rounds=4)  # the ring of 8: diameter 4
    confirmed = 0
    for k in range(sc.steps):
        scans = world.scans(0, k)
        expected = centre.step(scans)
        confirmed += len(expected)
        for got in fleet.step(scans[0].t_s, scans):
            _same(got, expected)
    assert confirmed > 5 * sc.steps  # the targets were tracked, not an empty picture


def test_with_fewer_rounds_a_follower_is_the_centralized_tracker_a_step_late() -> None:
    sc = _short("williams15.toml", 15.0)
    spec = sc.targets
    assert spec is not None
    world = generate(sc, 1, 2)
    rounds = 2  # scans from 3 and 4 hops away arrive in the next step
    fleet = _relay(sc, rounds)
    centre = Tracker(spec.tracker_config(first_id=1))
    hops = {u: _hops(sc, u) for u in range(1, sc.n_uavs + 1)}
    for k in range(sc.steps):
        scans = world.scans(0, k)
        got = fleet.step(scans[0].t_s, scans)
        for u in range(1, sc.n_uavs + 1):
            # the centralized tracker of the step before, on the scans within reach now
            oracle = centre.copy()
            oracle.step([s for j, s in enumerate(scans, start=1) if hops[u][j] <= rounds])
            _same(got[u - 1], oracle.tracks())
        centre.step(scans)
    assert all(node.late_dropped == 0 for node in fleet.nodes.values())


def test_a_shared_cache_is_each_followers_own_under_loc_cn_and_a_clutter_sensor() -> None:
    sc = _short("spread10.toml", 30.0)
    spec = sc.targets
    assert spec is not None
    faults = TrackFaults(12.0, loc=(3,), cn=((1, 2),), clutter_only=(6,))
    world = generate(sc, 1, 4)
    rng = np.random.default_rng(9)
    shared, own = _relay(sc, 3, True, faults), _relay(sc, 3, False, faults)
    for k in range(sc.steps):
        scans = []
        for u, scan in enumerate(world.scans(0, k), start=1):
            if scan.t_s >= faults.from_s and u in faults.clutter_only:
                scan = _clutter_scan(scan, rng, spec.clutter_rate, spec.area_m)
            scans.append(scan)
        t_s = scans[0].t_s
        for a, b in zip(shared.step(t_s, scans), own.step(t_s, scans), strict=True):
            _same(a, b)
    for u in range(1, sc.n_uavs + 1):
        assert shared.events(u) == own.events(u)
    computed_own = sum(n.cache.steps_computed for n in own.nodes.values())
    computed_shared = next(iter(shared.nodes.values())).cache.steps_computed
    assert computed_shared < 0.6 * computed_own
    # and the faults were found within a second: LOC by 3, CN by both ends, the
    # clutter-only sensor by its neighbours, whose verdict every follower heard
    onset = {(u, e.kind, e.about): e.t_s for u in shared.nodes for e in shared.events(u)
             if e.active}
    for key in [(3, "LOC", 3), (1, "CN", 2), (2, "CN", 1), (5, "SENSOR", 6), (7, "SENSOR", 6)]:
        assert faults.from_s <= onset[key] <= faults.from_s + 1.0, key
    assert not any(t < faults.from_s for t in onset.values())
    assert all(6 in node.isolated() for node in shared.nodes.values())


def _scan(t_s: float, *z: tuple[float, float]) -> Scan:
    return Scan(t_s, np.array(z, dtype=float).reshape(-1, 2), R4, 0.9, 1e-4)


def test_a_scan_older_than_the_lags_is_counted_and_dropped() -> None:
    sc = _short("williams15.toml", 5.0)
    assert sc.targets is not None
    node = ScanRelayNode(1, (2, 8), sc.targets.tracker_config(), lags=1)
    for k in range(3):
        node.begin(float(k), _scan(float(k), (10.0, 10.0)))
        late = RelayedScan(2, _scan(float(k - 2), (10.0, 11.0))) if k >= 2 else None
        node.combine(1, [ScanMessage(2, float(k), 0, (late,) if late else ())])
        node.final()
    assert node.late_dropped == 1
    # one step late is within lags = 1: fused, the step before stepped again
    node.begin(3.0, _scan(3.0, (10.0, 10.0)))
    node.combine(1, [ScanMessage(2, 3.0, 0, (RelayedScan(2, _scan(2.0, (10.0, 11.0))),))])
    before = node.cache.steps_computed
    node.final()
    assert node.late_dropped == 1 and node.cache.steps_computed == before + 2


def test_bad_arguments_are_refused_in_one_line() -> None:
    sc = _short("williams15.toml", 5.0)
    assert sc.targets is not None
    config = sc.targets.tracker_config()
    with pytest.raises(ValueError, match="lags must be >= 0"):
        ScanRelayNode(1, (2,), config, lags=-1)
    node = ScanRelayNode(1, (2,), config, MultiTargetFdiConfig(), cache=StepCache(config))
    with pytest.raises(ValueError, match="the scan is of t=1"):
        node.begin(0.0, _scan(1.0))
    with pytest.raises(ValueError, match=">= 1 round"):
        ScanRelayFleet([node], 0)
    with pytest.raises(ValueError, match="steps on the followers' scans"):
        ScanRelayFleet([node], 1).step(0.0)
