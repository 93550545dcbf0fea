"""Track-to-track association, the fusion of track sets, fleet ids and their FDI.

The tracks are seeded truth plus Gaussian noise of a known covariance, or Kalman updates
of a common prior with seeded detections: inputs whose right answer is known in closed
form (the centralized update with every follower's detection).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fleettrack.core.multitarget import t2t
from fleettrack.core.multitarget.fleetfusion import (
    TRACK_RULES,
    ClutterTest,
    FusedTrack,
    LocalTrack,
    MultiTargetFdiConfig,
    TrackFusion,
    fleet_step,
)
from fleettrack.core.multitarget.fleetnode import FleetTracks, duplicates, used_detection
from fleettrack.core.multitarget.tracker import Tracker
from fleettrack.core.multitarget.types import Scan, Track, TrackStatus
from fleettrack.core.topology import TopologySpec, build
from fleettrack.evaluation.mtfleet import TrackFaults, fault_study, fleet_rule
from fleettrack.evaluation.mtt import simulate
from fleettrack.evaluation.mtworld import truth
from fleettrack.evaluation.trackids import Labelled, id_agreement, id_switches
from fleettrack.scenario import Scenario, load_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"

H = np.hstack([np.eye(2), np.zeros((2, 2))])
R = 4.0 * np.eye(2)


def _noisy(rng: np.random.Generator, truth: np.ndarray, P: np.ndarray) -> np.ndarray:
    return truth + rng.multivariate_normal(np.zeros(truth.shape[0]), P)


def _kalman(x: np.ndarray, P: np.ndarray, zs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """x, P updated with each z of zs (noise R): the centralized oracle."""
    for z in zs:
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ (z - H @ x)
        P = (np.eye(4) - K @ H) @ P
    return x, P


def _nodes(n: int, kind: str, rule: str, **fdi: float) -> dict[int, TrackFusion]:
    g = build(TopologySpec(kind), n)
    config = MultiTargetFdiConfig(**fdi)  # type: ignore[arg-type]
    return {u: TrackFusion(u, n, g.neighbours(u), g.neighbour_weights(u), TRACK_RULES[rule],
                           config)
            for u in range(1, n + 1)}


# -- track-to-track association ------------------------------------------------------


def test_permuted_partly_disjoint_lists_are_matched_right() -> None:
    rng = np.random.default_rng(7)
    truths = [np.array([40.0 * k, 25.0 * (k % 3), 1.0, -1.0]) for k in range(8)]
    P = np.diag([4.0, 4.0, 1.0, 1.0])
    a_targets = [0, 1, 2, 3, 4, 5]            # a sees 0..5
    b_targets = [7, 4, 2, 6, 0, 5]            # b sees some of them, in another order
    a = [(_noisy(rng, truths[k], P), P) for k in a_targets]
    b = [(_noisy(rng, truths[k], P), P) for k in b_targets]
    assoc = t2t.associate(a, b, t2t.gate_threshold())
    got = {(a_targets[i], b_targets[j]) for i, j in assoc.pairs}
    assert got == {(0, 0), (2, 2), (4, 4), (5, 5)}
    assert sorted(a_targets[i] for i in assoc.unmatched_a) == [1, 3]
    assert sorted(b_targets[j] for j in assoc.unmatched_b) == [6, 7]


def test_far_tracks_are_not_matched() -> None:
    P = np.diag([4.0, 4.0, 1.0, 1.0])
    a = [(np.array([0.0, 0.0, 0.0, 0.0]), P)]
    b = [(np.array([30.0, 0.0, 0.0, 0.0]), P)]  # d2 = 900 / 8 = 112.5, far past the gate
    assoc = t2t.associate(a, b, t2t.gate_threshold())
    assert assoc.pairs == () and assoc.unmatched_a == (0,) and assoc.unmatched_b == (0,)
    near = [(np.array([3.0, 0.0, 0.0, 0.0]), P)]  # d2 = 9 / 8, well inside
    assert t2t.associate(a, near, t2t.gate_threshold()).pairs == ((0, 0),)


def test_the_assignment_is_optimal_not_greedy() -> None:
    # a0 is nearest to b0, but a1 fits only b0: greedy would leave a1 unmatched.
    P = np.eye(2)
    a = [(np.array([0.0, 0.0]), P), (np.array([-3.0, 0.0]), P)]
    b = [(np.array([-1.0, 0.0]), P), (np.array([3.0, 0.0]), P)]
    assoc = t2t.associate(a, b, 10.0)
    assert set(assoc.pairs) == {(0, 1), (1, 0)}


def test_gate_refuses_a_bad_alpha() -> None:
    with pytest.raises(ValueError, match="alpha"):
        t2t.gate_threshold(0.0)


# -- the fusion of track sets --------------------------------------------------------


def _step_inputs(rng: np.random.Generator, n: int, truths: list[np.ndarray],
                 prior: list[tuple[np.ndarray, np.ndarray]], sees: dict[int, list[int]],
                 t_s: float = 1.0) -> tuple[dict[int, list[LocalTrack]],
                                            dict[int, list[np.ndarray]]]:
    """Each follower's tracks: the common prior of every target it holds, updated with
    its own detection of those it sees (`sees`), in a shuffled order, under its own ids."""
    tracks: dict[int, list[LocalTrack]] = {}
    zs: dict[int, list[np.ndarray]] = {k: [] for k in range(len(truths))}
    for u in range(1, n + 1):
        out = []
        for k in rng.permutation(len(truths)):
            x0, P0 = prior[k]
            if k in sees[u]:
                z = truths[k][:2] + rng.multivariate_normal(np.zeros(2), R)
                zs[k].append(z)
                x, P = _kalman(x0, P0, [z])
                det = (z, R)
            else:
                x, P, det = x0, P0, None
            tr = Track(u * 1000 + int(k), t_s, x, P, TrackStatus.CONFIRMED)
            out.append(LocalTrack(tr, (x0, P0), det))
        tracks[u] = out
    return tracks, zs


def _targets(k: int) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
    truths = [np.array([60.0 * i, 30.0 * (i % 2), 1.0, 0.5]) for i in range(k)]
    P0 = np.diag([9.0, 9.0, 1.0, 1.0])
    rng = np.random.default_rng(3)
    prior = [(_noisy(rng, t, P0), P0) for t in truths]
    return truths, prior


def test_icf_on_the_complete_graph_is_the_centralized_update() -> None:
    # Weights 1/N: one round is the exact average, so N times it is the prior once plus
    # every detection: the centralized Kalman update with all of them.
    n = 6
    truths, prior = _targets(3)
    rng = np.random.default_rng(11)
    sees = {u: [k for k in range(3) if (u + k) % 3 != 0] for u in range(1, n + 1)}
    tracks, zs = _step_inputs(rng, n, truths, prior, sees)
    out = fleet_step(_nodes(n, "complete", "icf"), 1.0, tracks, rounds=1)
    for k in range(3):
        x_c, P_c = _kalman(*prior[k], zs[k])
        for u in range(1, n + 1):
            (tr,) = [t for t in out[u] if t.track_id == min(v * 1000 + k for v in range(1, n + 1))]
            np.testing.assert_allclose(tr.x, x_c, rtol=0, atol=1e-9)
            np.testing.assert_allclose(tr.P, P_c, rtol=0, atol=1e-9)


def test_ci_is_the_average_information_of_the_holders() -> None:
    n = 4
    truths, prior = _targets(2)
    rng = np.random.default_rng(5)
    sees = {u: [0, 1] for u in range(1, n + 1)}
    tracks, _ = _step_inputs(rng, n, truths, prior, sees)
    out = fleet_step(_nodes(n, "complete", "ci"), 1.0, tracks, rounds=1)
    for k, fid in ((0, 1000), (1, 1001)):
        posts = [next(lt.track for lt in tracks[u] if lt.track.track_id % 1000 == k)
                 for u in range(1, n + 1)]
        V = np.mean([np.linalg.inv(t.P) for t in posts], axis=0)
        v = np.mean([np.linalg.inv(t.P) @ t.x for t in posts], axis=0)
        for u in range(1, n + 1):
            (tr,) = [t for t in out[u] if t.track_id == fid]
            np.testing.assert_allclose(tr.P, np.linalg.inv(V), atol=1e-9)
            np.testing.assert_allclose(tr.x, np.linalg.solve(V, v), atol=1e-9)


def test_ring_picture_every_follower_every_target_one_id() -> None:
    # Eight on the ring; each holds only the targets it sees (the rest it must adopt);
    # after enough rounds every follower reports all four, under one fleet id each.
    n, K = 8, 4
    truths, prior = _targets(K)
    rng = np.random.default_rng(21)
    sees = {u: [k for k in range(K) if (u + k) % 4 != 0] for u in range(1, n + 1)}
    tracks, zs = _step_inputs(rng, n, truths, prior, sees)
    for u in (3, 6):  # two that hold only what they see
        tracks[u] = [lt for lt in tracks[u] if lt.detection is not None]
    out = fleet_step(_nodes(n, "ring", "icf"), 1.0, tracks, rounds=6)
    ids = {}
    for u in range(1, n + 1):
        assert len(out[u]) == K, (u, [t.track_id for t in out[u]])
        for tr in out[u]:
            k = int(np.argmin([np.linalg.norm(tr.x[:2] - t[:2]) for t in truths]))
            ids.setdefault(k, set()).add(tr.track_id)
    # one id per target, the smallest of those associated with it
    assert {k: min(v) for k, v in ids.items()} == {k: min(s) for k, s in ids.items()}
    assert all(len(v) == 1 for v in ids.values()), ids
    # and the fused estimate beats a single follower's: nearer the centralized one
    for u in range(1, n + 1):
        for tr in out[u]:
            k = int(np.argmin([np.linalg.norm(tr.x[:2] - t[:2]) for t in truths]))
            x_c, P_c = _kalman(*prior[k], zs[k])
            local = _kalman(*prior[k], zs[k][:1])[1]
            assert np.trace(tr.P[:2, :2]) < np.trace(local[:2, :2])
            d2 = (tr.x - x_c)[:2] @ np.linalg.solve(tr.P[:2, :2], (tr.x - x_c)[:2])
            assert d2 < 1.0


def test_fleet_ids_persist_from_step_to_step() -> None:
    n, K = 5, 3
    truths, prior = _targets(K)
    rng = np.random.default_rng(2)
    nodes = _nodes(n, "ring", "icf")
    sees = {u: list(range(K)) for u in range(1, n + 1)}
    first = {}
    for step in range(3):
        tracks, _ = _step_inputs(rng, n, truths, prior, sees, t_s=float(step))
        out = fleet_step(nodes, float(step), tracks, rounds=3)
        got = {u: sorted(t.track_id for t in out[u]) for u in out}
        if step == 0:
            first = got
        assert got == first
    assert all(v == [1000, 1001, 1002] for v in first.values())


def test_a_tentative_track_is_not_adopted() -> None:
    n = 4
    truths, prior = _targets(1)
    x0, P0 = prior[0]
    tracks = {u: [] for u in range(1, n + 1)}
    tracks[1] = [LocalTrack(Track(1000, 1.0, x0, P0, TrackStatus.TENTATIVE), None, None)]
    out = fleet_step(_nodes(n, "ring", "icf"), 1.0, tracks, rounds=3)  # type: ignore[arg-type]
    assert [len(out[u]) for u in range(1, n + 1)] == [1, 0, 0, 0]


# -- FDI ------------------------------------------------------------------------------


def test_clutter_test_is_a_binomial_tail_over_its_window() -> None:
    t = ClutterTest(window=2, p_detect=0.9, alpha=1e-4, clear_alpha=0.05)
    assert [t.push(4, 4), t.push(3, 4)] == [None, None]  # healthy: 7 of 8
    assert t.push(0, 0) is None  # no evidence: nothing moves
    assert t.push(0, 4) is None  # 3 of 8: P(<= 3) = 4.3e-4, above alpha
    assert t.push(0, 4) is True and t.active  # 0 of 8: 1e-8
    assert t.push(1, 4) is None  # 1 of 8: 7.4e-7, still faulty
    assert t.push(4, 4) is None  # 5 of 8: P(<= 5) = 0.038, below clear_alpha: stays
    assert t.push(4, 4) is False  # 8 of 8: clears


def _scan_tracks(rng: np.random.Generator, n: int, truths: list[np.ndarray],
                 prior: list[tuple[np.ndarray, np.ndarray]], clutter_only: int | None,
                 t_s: float) -> dict[int, list[LocalTrack]]:
    tracks: dict[int, list[LocalTrack]] = {}
    for u in range(1, n + 1):
        out = []
        for k, (x0, P0) in enumerate(prior):
            det = None
            if u == clutter_only:
                if rng.random() < 0.05:  # clutter in a gate (twice lambda 10's rate here)
                    det = (x0[:2] + rng.normal(0, 2.5, 2), R)
            elif rng.random() < 0.9:
                det = (truths[k][:2] + rng.multivariate_normal(np.zeros(2), R), R)
            x, P = _kalman(x0, P0, [det[0]] if det else [])
            out.append(LocalTrack(Track(u * 1000 + k, t_s, x, P, TrackStatus.CONFIRMED),
                                  (x0, P0), det))
        tracks[u] = out
    return tracks


@pytest.mark.heavy
def test_a_clutter_only_follower_is_flagged_by_its_neighbours_and_only_it() -> None:
    n, K, dt = 8, 4, 0.1
    truths, prior = _targets(K)
    rng = np.random.default_rng(9)
    nodes = _nodes(n, "ring", "icf")
    onset = None
    for step in range(200):
        t = step * dt
        faulty = 5 if step >= 20 else None
        fleet_step(nodes, t, _scan_tracks(rng, n, truths, prior, faulty, t), rounds=2)
        sensor = [(u, e) for u in nodes for e in nodes[u].events if e.kind == "SENSOR"]
        if faulty and onset is None and {u for u, _ in sensor} == {4, 6}:
            onset = t
    assert {(u, e.about, e.active) for u, e in sensor} == {(4, 5, True), (6, 5, True)}
    assert onset is not None and onset - 2.0 <= 0.1 + 1e-9  # its second faulty step


def test_loc_and_cn_are_the_timeouts_of_today() -> None:
    n, dt = 4, 0.1
    truths, prior = _targets(1)
    rng = np.random.default_rng(1)
    nodes = _nodes(n, "ring", "icf", loc_timeout_s=0.35, cn_timeout_s=0.35)

    def cut(sender: int, receiver: int, stage: int) -> bool:
        return {sender, receiver} != {1, 2}

    for step in range(1, 11):
        t = step * dt
        scanned = {u: not (u == 3 and step > 2) for u in range(1, n + 1)}
        fleet_step(nodes, t, _scan_tracks(rng, n, truths, prior, None, t), rounds=2,
                   scanned=scanned, delivered=cut if step > 2 else None)
    loc = [(u, e.t_s) for u in nodes for e in nodes[u].events if e.kind == "LOC"]
    cn = sorted((u, e.about) for u in nodes for e in nodes[u].events if e.kind == "CN")
    assert [u for u, _ in loc] == [3] and loc[0][1] == pytest.approx(0.6)
    assert cn == [(1, 2), (2, 1)]


# -- with the real tracker, in the Monte Carlo -----------------------------------------


def test_used_detection_is_the_kalman_updates_own() -> None:
    x0, P0 = np.array([10.0, 20.0, 1.0, -1.0]), np.diag([9.0, 9.0, 1.0, 1.0])
    z, Rz = np.array([13.0, 18.0]), np.array([[4.0, 1.0], [1.0, 3.0]])
    S = H @ P0 @ H.T + Rz
    K = P0 @ H.T @ np.linalg.inv(S)
    post = (x0 + K @ (z - H @ x0), (np.eye(4) - K @ H) @ P0)
    got = used_detection((x0, P0), post)
    assert got is not None
    np.testing.assert_allclose(got[0], z, atol=1e-9)
    np.testing.assert_allclose(got[1], Rz, atol=1e-9)
    assert used_detection((x0, P0), (x0, P0)) is None


def test_duplicates_go_crossing_targets_stay() -> None:
    P = np.diag([1.0, 1.0, 0.05, 0.05])
    a = FusedTrack(Track(7, 0.0, np.array([0.0, 0.0, 1.0, 0.0]), P, TrackStatus.CONFIRMED),
                   7, 0.9)
    same = FusedTrack(Track(3, 0.0, np.array([0.5, 0.3, 1.0, 0.0]), P,
                            TrackStatus.CONFIRMED), 3, 0.6)
    crossing = FusedTrack(Track(5, 0.0, np.array([0.5, 0.3, 0.0, 1.0]), P,
                                TrackStatus.CONFIRMED), 5, 0.9)
    gate = t2t.gate_threshold(0.01, dims=4)
    assert duplicates([a, same, crossing], gate) == [same]  # less support goes


def test_id_switches_and_agreement() -> None:
    truths = [Labelled([[0.0, 0.0], [50.0, 0.0]], [0, 1]) for _ in range(3)]
    steady = [Labelled([[0.5, 0.0], [50.5, 0.0]], [7, 9]) for _ in range(3)]
    swapped = steady[:2] + [Labelled([[0.5, 0.0], [50.5, 0.0]], [9, 7])]
    assert id_switches(truths, steady, 10.0) == 0
    assert id_switches(truths, swapped, 10.0) == 2
    assert id_agreement(truths, [steady, steady], 10.0) == 1.0
    assert id_agreement(truths, [steady, swapped], 10.0) == pytest.approx(4 / 6)


def _short(name: str, duration_s: float) -> Scenario:
    return replace(load_scenario(str(SCENARIOS / name)), duration_s=duration_s)


@pytest.mark.heavy
def test_fleet_beats_local_and_agrees_on_ids_with_the_real_tracker() -> None:
    scenario = _short("spread10.toml", 25.0)
    made: list[FleetTracks] = []
    fused_log: list[list[tuple[Track, ...]]] = []

    def rule(sc: Scenario, trackers: Sequence[Tracker]) -> FleetTracks:
        fleet = fleet_rule("icf", rounds=6, created=made)(sc, trackers)
        assert isinstance(fleet, FleetTracks)
        step = fleet.step

        def logged(t_s: float, scans: Sequence[Scan] | None = None
                   ) -> list[tuple[Track, ...]]:
            out = step(t_s, scans)
            fused_log.append(out)
            return out

        fleet.step = logged  # type: ignore[method-assign,assignment]
        return fleet

    out = simulate(scenario, 1, 3, rule=rule, central=False)
    local = np.sqrt(out["local"][0, 5:, :, 0].mean(axis=0))
    fleet = np.sqrt(out["fleet"][0, 5:, :, 0].mean(axis=0))
    assert np.all(fleet < local), (fleet, local)
    assert np.sqrt(np.mean(fleet**2)) < 0.7 * np.sqrt(np.mean(local**2)), (fleet, local)
    paths = truth(scenario)
    truths = [Labelled(paths.at(k)[1], paths.at(k)[0].tolist()) for k in range(5, 25)]
    per = [[Labelled(np.array([t.position for t in fused_log[k][i]]).reshape(-1, 2),
                     [t.track_id for t in fused_log[k][i]]) for k in range(5, 25)]
           for i in range(scenario.n_uavs)]
    assert id_agreement(truths, per, 10.0) >= 0.95
    assert sum(id_switches(truths, p, 10.0) for p in per) <= 2


@pytest.mark.heavy
def test_fault_study_flags_a_clutter_only_sensor_and_loc_within_a_second() -> None:
    scenario = _short("williams15.toml", 30.0)
    both = TrackFaults(20.0, loc=(3,), clutter_only=(6,))
    out = fault_study(scenario, 1, 2, both, rounds=4)
    assert out["detected_within_1s"] == 1.0 and out["max_delay_s"] <= 1.0
    assert out["fault_free_alarms"] == 0
    assert sorted(map(tuple, out["watchers"])) == [(3, "LOC", 3), (5, "SENSOR", 6),
                                                    (7, "SENSOR", 6)]


def test_a_rule_without_a_multi_target_form_is_refused_with_what_to_use() -> None:
    scenario = _short("williams15.toml", 3.0)
    with pytest.raises(ValueError, match="'icf' or 'ci' or 'relay', not 'lagsum'"):
        simulate(scenario, 1, 1, rule=fleet_rule(rule="lagsum"), central=False)
