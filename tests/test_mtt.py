"""The multi-target world, the per-follower tracker and its Monte Carlo."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fleettrack.core import models
from fleettrack.core.kalman import TrackFilter
from fleettrack.core.multitarget.associate import GNN, JPDA, _cheap, _exact, clusters
from fleettrack.core.multitarget.gating import Gating
from fleettrack.core.multitarget.tracker import Tracker, TrackerConfig
from fleettrack.core.multitarget.types import Scan, TrackStatus
from fleettrack.evaluation import mtt, mtworld
from fleettrack.scenario import ScenarioError, load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
WILLIAMS = ROOT / "scenarios" / "williams15.toml"
R4 = 4.0 * np.eye(2)
ASSOCIATORS = [GNN(), JPDA()]


def _scenario(**targets: object) -> object:
    data = tomllib.loads(WILLIAMS.read_text())
    data["targets"].update(targets)
    return parse_scenario(data, name="t")


def _track_world(sc, assoc, run: int = 0):  # type: ignore[no-untyped-def]
    """One follower's tracker over run `run`: per step, {track id: position}."""
    world = mtworld.generate(sc, run + 1, 7)
    spec = replace(sc.targets, tracker="gnn")
    tr = Tracker(replace(spec.tracker_config(), associator=assoc))
    steps = []
    for k in range(world.steps):
        tr.step([world.scan(run, k, 0)])
        steps.append({t.track_id: t.position for t in tr.tracks()})
    return world.truth, steps


def _nearest(positions: dict, p: np.ndarray) -> int:  # type: ignore[type-arg]
    return min(positions, key=lambda i: float(np.linalg.norm(positions[i] - p)))


@pytest.mark.parametrize("assoc", ASSOCIATORS, ids=["gnn", "jpda"])
def test_a_crossing_pair_keeps_two_tracks_and_their_ids(assoc) -> None:  # type: ignore[no-untyped-def]
    sc = _scenario(layout="crossing", count=2, dying=0, speed_mps=2.0, p_detect=1.0,
                   clutter_rate=0.0)
    truth, steps = _track_world(sc, assoc)
    mid = (truth.t_s.size - 1) // 2
    before, after = mid - 10, steps.__len__() - 1
    assert np.linalg.norm(truth.x[mid, 0, :2] - truth.x[mid, 1, :2]) < 1e-9  # they cross
    ids_before = [_nearest(steps[before], truth.x[before, j, :2]) for j in range(2)]
    ids_after = [_nearest(steps[after], truth.x[after, j, :2]) for j in range(2)]
    assert len(steps[after]) == 2 and ids_before == ids_after and len(set(ids_after)) == 2
    for j in range(2):
        assert np.linalg.norm(steps[after][ids_after[j]] - truth.x[after, j, :2]) < 4.0


@pytest.mark.parametrize("assoc", ASSOCIATORS, ids=["gnn", "jpda"])
def test_a_birth_is_confirmed_after_m_hits_and_a_death_dropped(assoc) -> None:  # type: ignore[no-untyped-def]
    sc = _scenario(layout="spread", count=2, dying=0, p_detect=1.0, clutter_rate=0.0,
                   birth_s=[0.0, 20.0], death_s=[50.0, 81.5])
    truth, steps = _track_world(sc, assoc)
    counts = [len(s) for s in steps]
    m = sc.targets.confirm_hits
    # target 0 from step 1, target 1 born at t = 20 s (index 19): confirmed at its m-th
    # detection; target 0 gone at t = 50 s (index 49): dropped after delete_misses scans
    assert counts[m - 2] == 0 and counts[m - 1] == 1
    assert counts[19 + m - 2] == 1 and counts[19 + m - 1] == 2
    gone = 49 + sc.targets.delete_misses - 1  # misses at indices 49, 50, ...
    assert counts[gone - 1] == 2 and counts[gone] == 1 and counts[-1] == 1


@pytest.mark.parametrize("assoc", ASSOCIATORS, ids=["gnn", "jpda"])
def test_clutter_alone_confirms_no_track(assoc) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(5)
    tr = Tracker(TrackerConfig(associator=assoc))
    started = 0
    for k in range(1, 201):
        z = rng.random((rng.poisson(10.0), 2)) * 300.0
        started += z.shape[0]
        assert tr.step([Scan(float(k), z, R4, 0.9, 10.0 / 300.0**2)]) == ()
    assert started > 1800 and len(tr) > 0  # tentative tracks came and went, none confirmed


@pytest.mark.parametrize(("assoc", "tol"), [(GNN(), 1e-9), (JPDA(), 1e-6)], ids=["gnn", "jpda"])
def test_one_target_no_clutter_is_the_single_target_filter(assoc, tol) -> None:  # type: ignore[no-untyped-def]
    """Once the first detection started its track, the tracker's estimate is
    kalman.TrackFilter's on the same detections, started where the track was."""
    rng = np.random.default_rng(3)
    model = models.ConstantVelocity(0.01)
    tr = Tracker(TrackerConfig(model=model, associator=assoc, p_gate=0.999999))
    F = models.F(model, 1.0)
    x = np.array([10.0, 20.0, 1.0, 0.5])
    kf = None
    worst = 0.0
    for k in range(1, 81):
        x = F @ x
        z = x[:2] + 2.0 * rng.standard_normal(2)
        tr.step([Scan(float(k), z[None], R4)])
        if kf is None:
            P0 = np.zeros((4, 4))
            P0[:2, :2] = R4
            P0[2, 2] = P0[3, 3] = tr.config.init_sigma_mps**2
            kf = TrackFilter(model, np.array([*z, 0.0, 0.0]), P0, float(k))
        else:
            kf.predict_to(float(k))
            kf.update(z, R4)
        assert len(tr) == 1
        worst = max(worst, float(np.abs(tr.x[0] - kf.x).max()),
                    float(np.abs(tr.P[0] - kf.P).max()))
    assert worst <= tol
    assert tr.tracks()[0].status is TrackStatus.CONFIRMED


def test_jpda_enumeration_is_exact_and_the_cheap_one_close() -> None:
    """Two tracks sharing two detections: the marginals by hand; the cheap form agrees on
    the choices."""
    G = np.array([[2.0, 1.0], [0.5, 3.0]])
    B = np.array([0.2, 0.3])
    # events (track 0, track 1): (-,-) (-,0) (-,1) (0,-) (0,1) (1,-) (1,0)
    w = {(-1, -1): B[0] * B[1], (-1, 0): B[0] * G[1, 0], (-1, 1): B[0] * G[1, 1],
         (0, -1): G[0, 0] * B[1], (0, 1): G[0, 0] * G[1, 1], (1, -1): G[0, 1] * B[1],
         (1, 0): G[0, 1] * G[1, 0]}
    total = sum(w.values())
    want = np.zeros((2, 2))
    for (a, b), v in w.items():
        if a >= 0:
            want[0, a] += v / total
        if b >= 0:
            want[1, b] += v / total
    assert np.allclose(_exact(G, B), want, atol=1e-12)
    cheap = _cheap(G, B)  # an approximation: the same choices, rows within 1
    assert np.array_equal(cheap.argmax(axis=1), want.argmax(axis=1))
    assert np.all(cheap.sum(axis=1) < 1.0) and np.abs(cheap - want).max() < 0.3
    assert clusters(np.array([[True, False, False], [False, False, True]])) == [
        ([0], [0]), ([1], [2])]


def _least_cost_assignment(gated: np.ndarray, ll: np.ndarray) -> np.ndarray:
    """By brute force: of the one-to-one assignments, one with the most gated pairs and
    of those the least cost -ln N; its gated pairs, one-hot."""
    from itertools import permutations

    n, m = gated.shape
    flip = n > m
    if flip:
        gated, ll = gated.T, ll.T
    best, want = np.inf, np.zeros(gated.shape)
    for cols in permutations(range(gated.shape[1]), gated.shape[0]):
        pairs = [(i, j) for i, j in enumerate(cols) if gated[i, j]]
        cost = -1e6 * len(pairs) - sum(ll[i, j] for i, j in pairs)
        if cost < best:
            best, want = cost, np.zeros(gated.shape)
            for i, j in pairs:
                want[i, j] = 1.0
    return want.T if flip else want


def test_gnn_is_the_least_cost_assignment_inside_the_gates() -> None:
    """On seeded gatings, sparse (one-to-one: no assignment to solve) and dense, GNN's
    weights are the least-cost assignment's, found by brute force over every one."""
    rng = np.random.default_rng(5)
    one_to_one = 0
    for _ in range(300):
        n, m = int(rng.integers(0, 5)), int(rng.integers(0, 5))
        gated = rng.random((n, m)) < rng.choice([0.15, 0.6])
        ll = rng.normal(-3.0, 2.0, (n, m))
        g = Gating(np.zeros((n, m, 2)), np.zeros((n, 2, 2)), np.zeros((n, 2, 2)),
                   np.zeros((n, m)), gated, ll)
        a = GNN().associate(g, 0.9, 0.99, 1e-4)
        assert np.array_equal(a.beta, _least_cost_assignment(gated, ll)), (gated, ll)
        assert np.array_equal(a.claimed, a.beta.any(axis=0))
        one_to_one += int(gated.sum() == gated.any(axis=1).sum() == gated.any(axis=0).sum())
    assert 30 < one_to_one < 270  # both kinds were drawn


def test_jpda_caps_its_hypotheses() -> None:
    """A cluster past max_hypotheses takes the cheap form: still weights, rows <= 1."""
    from fleettrack.core.multitarget.gating import gate

    x = np.zeros((4, 4))
    x[:, 0] = np.arange(4) * 0.5
    P = np.broadcast_to(np.eye(4) * 4.0, (4, 4, 4)).copy()
    z = np.stack([np.arange(4) * 0.5 + 0.1, np.zeros(4)], axis=1)
    g = gate(x, P, z, R4, 9.21)
    exact = JPDA().associate(g, 0.9, 0.99, 1e-4).beta
    capped = JPDA(max_hypotheses=10).associate(g, 0.9, 0.99, 1e-4).beta
    assert not np.allclose(exact, capped)
    assert np.all(capped.sum(axis=1) <= 1.0) and np.abs(exact - capped).max() < 0.5


def test_the_world_is_seeded_and_draws_p_d_clutter_and_view() -> None:
    sc = _scenario(fov_radius_m=100.0, count=4)
    alone = mtworld.generate(sc, 1, 11, first_run=2)
    among = mtworld.generate(sc, 3, 11)
    assert all(np.array_equal(a, b) for a, b in zip(alone.z[0][40], among.z[2][40],
                                                    strict=True))
    world = mtworld.generate(_scenario(clutter_rate=0.0, p_detect=0.7), 4, 1)
    n = sum(z.shape[0] for run in world.z for row in run for z in row)
    present = int(world.truth.present.sum()) * sc.n_uavs * 4
    assert abs(n / present - 0.7) < 0.02
    clutter = mtworld.generate(_scenario(p_detect=1e-9, clutter_rate=10.0), 4, 1)
    counts = [z.shape[0] for run in clutter.z for row in run for z in row]
    assert abs(np.mean(counts) - 10.0) < 0.3
    centre = alone.followers_m
    for i, z in enumerate(alone.z[0][10]):
        assert np.all(np.linalg.norm(z - centre[i], axis=1) <= 100.0 + 1e-9)
        assert np.all(np.diff(z[:, 0]) >= 0)  # sorted by east: no identity in the order


def test_williams_paths_meet_at_step_41_and_one_dies_there() -> None:
    sc = load_scenario(WILLIAMS)
    truth = mtworld.truth(sc)
    assert truth.x.shape == (81, 4, 4)
    assert np.all(np.abs(truth.x[40, :, :2] - 150.0) < 2.0)
    assert truth.present[:40].all() and not truth.present[40:, 0].any()
    assert truth.present[40:, 1:].all()


@pytest.mark.parametrize(("key", "value", "words"), [
    ("layout", "circle", "targets.layout"),
    ("dying", 2, "dying"),  # spread below
    ("birth_s", [0.0], "targets.birth_s"),
    ("p_detect", 0.0, "targets.p_detect"),
    ("tracker", "mht", "targets.tracker"),
    ("confirm_hits", 7, "targets.confirm_hits"),
    ("colour", 1, "targets.colour: unknown field"),
    ("p_detect", [0.9, 0.8], "targets.p_detect: a list gives each of the 8"),
])
def test_a_wrong_targets_section_is_refused_in_one_line(key, value, words) -> None:  # type: ignore[no-untyped-def]
    extra = {"layout": "spread"} if key == "dying" else {}
    with pytest.raises(ScenarioError) as err:
        _scenario(**{key: value, **extra})
    assert words in str(err.value) and "\n" not in str(err.value)


def test_monte_carlo_scores_local_central_and_a_rule() -> None:
    sc = replace(load_scenario(WILLIAMS), duration_s=30.0, n_uavs=4)
    calls = []

    class Own:
        """A rule that fuses nothing: each follower keeps its own tracks."""

        def __init__(self, scenario, trackers) -> None:  # type: ignore[no-untyped-def]
            self.trackers = trackers

        def step(self, t_s: float, scans):  # type: ignore[no-untyped-def]
            calls.append(t_s)
            for tr, scan in zip(self.trackers, scans, strict=True):
                tr.step([scan])
            return [t.tracks() for t in self.trackers]

    out = mtt.simulate(sc, 2, 1, rule=Own)
    assert out["local"].shape == (2, 30, 4, 4) and len(calls) == 60
    assert np.array_equal(out["fleet_switches"], out["local_switches"])
    assert np.array_equal(out["fleet"], out["local"])
    d2 = out["local"][..., 0]
    assert np.allclose(d2, out["local"][..., 1] + out["local"][..., 2] + out["local"][..., 3])
    summary = mtt.evaluate(sc, 2, 1)
    assert summary["central"]["rms_gospa"] < summary["local"]["rms_gospa"]


@pytest.mark.io
def test_montecarlo_command_runs_a_targets_scenario(tmp_path: Path) -> None:
    out = tmp_path / "s.json"
    run = subprocess.run([sys.executable, "-m", "fleettrack", "montecarlo", str(WILLIAMS),
                          "--runs", "1", "--quiet", "--json", str(out)],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    summary = json.loads(out.read_text())
    assert summary["runs"] == 1 and summary["local"]["rms_gospa"] > 0
    assert "GOSPA" in run.stdout


def test_an_id_switch_is_counted_once_per_change() -> None:
    score = mtt._Scorer(2, 10.0, 2.0)
    X = np.array([[0.0, 0.0], [50.0, 0.0]])
    ids = np.array([0, 1])
    for track_ids in ([5, 6], [5, 6], [6, 5], [6, 5]):  # the pair swaps once
        score(ids, X, np.array(track_ids), X + 0.5)
    score(ids[:1], X[:1], np.array([9]), np.zeros((1, 2)) + 20.0)  # none assigned: no switch
    assert score.switches == 2


def test_each_follower_may_have_its_own_p_d_and_it_flies_live() -> None:
    from fleettrack.scenario.checks import check_live

    p = [1.0, 0.5, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2]
    sc = _scenario(p_detect=p, clutter_rate=0.0)
    world = mtworld.generate(sc, 4, 1)
    seen = np.array([[sum(row[i].shape[0] for row in run) for i in range(8)]
                     for run in world.z]).sum(axis=0) / (4 * int(world.truth.present.sum()))
    assert np.allclose(seen, p, atol=0.04) and world.scan(0, 0, 7).p_detect == 0.2
    check_live(replace(sc, fusion=replace(sc.fusion, rule="icf")))  # tests/test_mtlive.py


def test_a_step_of_many_scans_misses_a_track_that_few_of_them_hit() -> None:
    """The centralized step: a track hit by 1 of 8 scans a step is dropped after
    delete_misses steps; one hit by 7 of 8 (p_D about 0.9) is kept."""
    here = np.array([[100.0, 100.0]])
    none = np.zeros((0, 2))
    for hits, kept in ((1, False), (7, True)):
        tr = Tracker(TrackerConfig())
        for k in range(1, 6):
            tr.step([Scan(float(k), here, R4)])
        assert len(tr.tracks()) == 1
        for k in range(6, 6 + tr.config.delete_misses):
            tr.step([Scan(float(k), here if i < hits else none, R4) for i in range(8)])
        assert (len(tr.tracks()) == 1) is kept
