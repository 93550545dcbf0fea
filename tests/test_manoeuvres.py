"""Manoeuvring targets: paths, observation schedules, the neighbour-observation
sensor test that tells a manoeuvre from a sensor fault, and scoring against the target."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest

from fleettrack import cli
from fleettrack.core.fdi import FdiConfig, NeighbourObservationTest
from fleettrack.core.follower import Follower, FollowerConfig, FusionConfig
from fleettrack.core.models import ConstantVelocity
from fleettrack.core.types import FaultKind, Observation, VerdictState
from fleettrack.evaluation import metrics
from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.paths import Leg, ManoeuvrePath
from fleettrack.scenario import ScenarioError, load_scenario, parse_scenario
from fleettrack.scenario.world import generate
from fleettrack.targets import capture_truth, fix_gaps, read_fixes
from tests.conftest import SCENARIO_DIR, Scene, inner_loop, shortened
from tests.test_targets import SMALL, write_capture

DT = 0.1


# -- paths ---------------------------------------------------------------------------


def test_out_and_back_stops_reverses_and_keeps_its_limits() -> None:
    path = ManoeuvrePath((Leg(20.0, 7.0, course_deg=90.0), Leg(5.0, 0.0),
                          Leg(20.0, 7.0, course_deg=270.0), Leg(5.0, 0.0)), accel_mps2=3.0)
    tr = path.truth((10.0, -5.0), DT, 500, 2)
    speed = np.hypot(tr[:, 2], tr[:, 3])
    accel = np.linalg.norm(np.diff(tr[:, 2:], axis=0), axis=-1) / DT
    assert speed.max() == pytest.approx(7.0) and accel.max() <= 3.0 + 1e-9
    assert np.abs(tr[:, 1] + 5.0).max() < 1e-9  # east and back west only
    k_far = int(np.argmax(tr[:, 0]))
    # 20 s at 7 m/s less the acceleration's 7^2 / (2 * 3) m, then the stop's 7^2 / (2 * 3) m
    assert tr[k_far, 0] - 10.0 == pytest.approx(140.0, abs=0.05)
    assert speed[int(23.0 / DT)] == 0.0  # a full stop in the stop leg
    assert tr[int(44.0 / DT), 2] < 0 and tr[int(49.5 / DT), 0] == pytest.approx(10.0, abs=0.2)
    # the velocity is the derivative of the position
    # (within a · dt / 8 where the acceleration switches inside a step)
    mid = 0.5 * (tr[1:, 2:] + tr[:-1, 2:])
    assert np.abs(np.diff(tr[:, :2], axis=0) / DT - mid).max() < 3.0 * DT / 8 + 1e-9


def test_coordinated_turn_has_the_asked_rate_and_radius() -> None:
    path = ManoeuvrePath((Leg(40.0, 5.0, turn_deg_s=20.0),), accel_mps2=2.0)
    tr = path.truth((0.0, 0.0), DT, 400, 2)
    course = np.unwrap(np.arctan2(tr[:, 2], tr[:, 3]))
    rate = np.degrees(np.diff(course[100:])) / DT
    assert np.allclose(rate, 20.0, atol=1e-6)  # clockwise seen from above: course grows
    xy = tr[100:280, :2]  # one whole circle: 360 / 20 = 18 s
    centre = xy.mean(axis=0)
    radius = np.linalg.norm(xy - centre, axis=-1)
    assert radius == pytest.approx(np.full_like(radius, 5.0 / math.radians(20.0)), rel=0.05)


def test_path_limits_are_refused_with_what_to_change() -> None:
    with pytest.raises(ValueError, match="lateral acceleration"):
        ManoeuvrePath((Leg(10.0, 10.0, turn_deg_s=30.0),))
    with pytest.raises(ValueError, match="speed_mps"):
        Leg(10.0, 12.0)
    with pytest.raises(ValueError, match="accel_mps2"):
        ManoeuvrePath((Leg(10.0, 5.0),), accel_mps2=4.0)


BASE = {"run": {"dt_s": 0.1, "duration_s": 60.0},
        "target": {"path": "manoeuvre", "legs": [{"duration_s": 10.0, "speed_mps": 5.0}]}}


def with_(**tables) -> dict:
    out = json.loads(json.dumps(BASE))
    for k, v in tables.items():
        out.setdefault(k, {}).update(v)
    return out


@pytest.mark.parametrize(("data", "pieces"), [
    (with_(target={"legs": []}), ["target.legs", "[[target.legs]]"]),
    (with_(target={"legs": [{"speed_mps": 5.0}]}), ["target.legs[0].duration_s", "missing"]),
    (with_(target={"legs": [{"duration_s": 5.0, "spin": 1}]}), ["target.legs[0].spin"]),
    (with_(target={"legs": [{"duration_s": 5.0, "speed_mps": 11.0}]}), ["speed_mps", "10"]),
    (with_(target={"accel_mps2": 5.0}), ["target.accel_mps2", "3"]),
    (with_(target={"legs": [{"duration_s": 5.0, "speed_mps": 9.0, "turn_deg_s": 30.0}]}),
     ["target.legs[0]", "lateral acceleration"]),
    (with_(target={"from_tlog": "x.tlog"}), ["target.path", "from_tlog"]),
    (with_(sensor={"rate_hz": 3.0}), ["sensor.rate_hz", "whole number of steps"]),
    (with_(sensor={"rate_hz": 20.0}), ["sensor.rate_hz", "<="]),
    (with_(sensor={"rate_hz": 1.0}), ["fdi.loc_timeout_s", "observation period"]),
    (with_(sensor={"gaps_s": [[5.0, 2.0]]}), ["sensor.gaps_s[0]", "start_s < end_s"]),
    (with_(fdi={"sensor_test": "vote"}), ["fdi.sensor_test", "neighbours"]),
    (with_(fdi={"sensor_test": "neighbours"}, fusion={"rule": "local"}),
     ["fdi.sensor_test", "local"]),
])
def test_bad_manoeuvre_scenarios_name_the_field(data: dict, pieces: list[str]) -> None:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(data)
    for piece in pieces:
        assert piece in str(info.value), (piece, str(info.value))


def test_observation_schedule_rate_and_gaps() -> None:
    sc = parse_scenario(with_(sensor={"rate_hz": 2.0, "gaps_s": [[10.0, 20.0]]},
                              fdi={"loc_timeout_s": 0.8}))
    world = generate(sc, 2, 3)
    due = world.delivered[0, :, 0]
    np.testing.assert_array_equal(world.delivered[0], np.repeat(due[:, None], 8, axis=1))
    t = world.t_s[due]
    assert np.allclose(np.diff(t[t < 10.0]), 0.5) and not ((t >= 10.0 - 1e-9) & (t < 20.0)).any()
    assert t[t >= 10.0][0] == pytest.approx(20.0)
    (gap,) = [lb for lb in world.labels if lb.type == "gap"]
    assert gap.kind is FaultKind.LOC and gap.uavs == tuple(range(1, 9))
    # the path is the manoeuvre's, the same in every run
    np.testing.assert_array_equal(world.truth[0], world.truth[1])
    assert np.hypot(world.truth[0, -1, 2], world.truth[0, -1, 3]) == pytest.approx(5.0)


# -- the neighbour-observation sensor test, in a hand-driven scene --------------------


def scene(n: int = 4, rule: str = "icf") -> Scene:
    fdi = FdiConfig(sensor_test="neighbours")
    model = ConstantVelocity(1.0)
    x0 = np.array([0.0, 0.0, 0.0, 0.0])
    P0 = np.diag([100.0, 100.0, 4.0, 4.0])
    return Scene([Follower(FollowerConfig(uav=i, n=n, model=model, dt_s=DT, fdi=fdi,
                                          fusion=FusionConfig(rule=rule)), x0, P0, 0.0)  # type: ignore[arg-type]
                  for i in range(1, n + 1)])


def stop_and_go(t: float) -> np.ndarray:
    """Harder than any real target: out at 10 m/s, stop, back at 10 m/s, every 4 s, with
    instant speed changes (a CV prediction misses by metres at every change)."""
    phase = int(t // 4.0) % 3
    return np.array([{0: 10.0 * (t % 4.0), 1: 40.0, 2: 40.0 - 10.0 * (t % 4.0)}[phase], 0.0])


def obs(rng: np.random.Generator, t: float, offset: tuple[float, float] = (0.0, 0.0)
        ) -> Observation:
    z = stop_and_go(t) + np.asarray(offset) + 3.0 * rng.standard_normal(2)
    return Observation(t, (float(z[0]), float(z[1])), (9.0, 9.0))


def sensor_verdicts(s: Scene) -> list[tuple[int, VerdictState, float]]:
    return [(v.reporter, v.state, v.t_s) for v in s.verdicts if v.kind is FaultKind.SENSOR]


@pytest.mark.heavy
@pytest.mark.parametrize("rule", inner_loop(["icf", "ci"], {"icf"}))
def test_a_manoeuvre_isolates_nobody(rule: str) -> None:
    rng = np.random.default_rng(1)
    s = scene(6, rule)
    for k in range(1, 600):
        t = k * DT
        s.step(t, {i: obs(rng, t) for i in range(1, 7)})
    assert sensor_verdicts(s) == []


@pytest.mark.heavy
def test_a_biased_follower_is_isolated_during_manoeuvres_and_taken_back_after() -> None:
    rng = np.random.default_rng(2)
    s = scene(6)
    for k in range(1, 500):
        t = k * DT
        biased = 100 <= k < 300
        s.step(t, {i: obs(rng, t, (10.0, 0.0) if (i == 3 and biased) else (0.0, 0.0))
                   for i in range(1, 7)})
        if k == 299:
            assert s.followers[2].isolated
    sv = sensor_verdicts(s)
    assert [(r, st) for r, st, _ in sv] == [(3, VerdictState.DETECTED), (3, VerdictState.CLEARED)]
    assert 10.0 < sv[0][2] <= 11.0  # within a second of the onset at 10 s
    assert 30.0 < sv[1][2] <= 31.5  # taken back once the fault ends at 30 s
    assert not s.followers[2].isolated


def test_common_mode_evidence_and_suspect_neighbours_isolate_nobody() -> None:
    """Neighbours that disagree among themselves are no evidence against a follower."""
    rng = np.random.default_rng(3)
    s = scene(4)  # ring 1-2-3-4: UAV-2's neighbours are 1 and 3
    for k in range(1, 300):
        t = k * DT
        s.step(t, {1: obs(rng, t, (12.0, 0.0)), 2: obs(rng, t), 3: obs(rng, t, (-12.0, 0.0)),
                   4: obs(rng, t, (0.0, 12.0)) if k > 100 else obs(rng, t)})
    isolated_ever = {r for r, st, _ in sensor_verdicts(s) if st is VerdictState.DETECTED}
    assert 2 not in isolated_ever  # its two neighbours are off in opposite directions
    assert len(isolated_ever) <= 2


@pytest.mark.heavy
def test_no_two_neighbours_isolated_together() -> None:
    """Every follower's sensor off in its own direction: the fleet must keep most sensors."""
    rng = np.random.default_rng(4)
    s = scene(6)
    offsets = {i: (15.0 * math.cos(i), 15.0 * math.sin(i)) for i in range(1, 7)}
    most = 0
    for k in range(1, 300):
        t = k * DT
        s.step(t, {i: obs(rng, t, offsets[i]) for i in range(1, 7)})
        iso = [f.isolated for f in s.followers]
        most = max(most, sum(iso))
        for i in range(6):
            assert not (iso[i] and iso[(i + 1) % 6]), f"UAV-{i + 1} and its neighbour, k={k}"
    assert most <= 3


def test_neighbour_test_needs_both_neighbours() -> None:
    test = NeighbourObservationTest(FdiConfig(min_samples=2, window=4), (1, 3))
    z, R = np.array([50.0, 0.0]), np.eye(2) * 9.0
    for _ in range(6):  # own far from a single neighbour: no majority, no isolation
        assert test.at_round(False, (z, R), [(np.zeros(2), R), None]) is None
    assert not test.own[0].ready
    for _ in range(2):
        change = test.at_round(False, (z, R), [(np.zeros(2), R), (np.zeros(2), R)])
    assert change is True


# -- scoring against the target ------------------------------------------------------


def test_lost_track_is_scored_against_the_target() -> None:
    K, R, N = 200, 3, 4
    t = DT * np.arange(1, K + 1)
    err2 = np.ones((K, R, N))
    err2[100:130, 1, 2] = 20.0**2  # 3 s lost: a lost-track run
    err2[150:160, 2, 0] = 16.0**2  # 1 s: an episode, not a lost run
    err2[10:20, 0, 0] = 50.0**2  # before 5 s: not judged
    out = metrics.score_target(err2, t, np.ones(K, dtype=bool), 3.0, DT)
    assert out["max_error_m"] == pytest.approx(20.0)
    assert out["lost_track_runs"] == 1 and out["lost_track_episodes"] == 2
    judged = (t >= 5.0 - 1e-9).sum() * R * N
    assert out["lost_track_fraction"] == pytest.approx(40 / judged)
    assert out["recovery_s"] == pytest.approx(2.0)  # median of 3 s and 1 s
    assert not out["good"]
    scored = ~metrics.in_intervals(t, [(10.0, 13.5)])
    out = metrics.score_target(err2, t, scored, 3.0, DT)
    assert out["lost_track_runs"] == 0 and out["unscored_s"] == pytest.approx(3.5)


@pytest.mark.heavy
@pytest.mark.parametrize("stem", ["manoeuvre", "turns", "gaps", "manoeuvre-1hz"])
def test_manoeuvring_scenarios_never_lose_the_target(stem: str) -> None:
    sc = load_scenario(SCENARIO_DIR / f"{stem}.toml")
    s = evaluate(sc, 6, 5)
    tr = s["tracking"]
    assert tr["lost_track_runs"] == 0 and tr["good"], tr
    assert tr["max_error_m"] < 5 * sc.sensor.sigma_m
    assert s["fdi"]["false_alarms_by_kind_per_10k_steps"]["SENSOR"] < 3.0
    assert s["mean"]["ratio_to_centralized"] < 1.12
    if stem == "gaps":
        assert tr["unscored_s"] == pytest.approx(65.0)


@pytest.mark.heavy
@pytest.mark.parametrize("stem", inner_loop(["manoeuvre-bias", "turns-bias"], {"turns-bias"}))
def test_bias_during_manoeuvres_is_found_on_the_right_follower(stem: str) -> None:
    s = evaluate(load_scenario(SCENARIO_DIR / f"{stem}.toml"), 8, 6)
    (f,) = [f for f in s["fdi"]["faults"] if f["type"] == "bias"]
    assert f["detected_fraction"] == 1.0 and f["isolated_fraction"] == 1.0
    assert f["median_delay_s"] <= 1.0
    assert s["tracking"]["lost_track_runs"] == 0


# -- captures ------------------------------------------------------------------------


def test_fix_gaps_are_found_reported_and_not_scored(tmp_path: Path, caplog) -> None:
    path = write_capture(tmp_path / "c.tlog", duration_s=60.0, rate_hz=1.0)
    fx = read_fixes(path)
    keep = (fx.t_s < 20.0) | (fx.t_s > 32.0)
    gapped = dataclasses.replace(fx, t_s=fx.t_s[keep], east_m=fx.east_m[keep],
                                 north_m=fx.north_m[keep])
    assert fix_gaps(gapped, 5.0) == ((19.0, 33.0),)
    assert fix_gaps(fx, 5.0) == ()
    sc = parse_scenario({"run": {"duration_s": 50.0}, "target": {"max_gap_s": 0.5}})
    with caplog.at_level(logging.WARNING, logger="fleettrack.targets"):
        cap = capture_truth(path, sc)
    assert len(cap.gaps_s) == 60 and "no fix" in caplog.text  # every 1 s step is > 0.5 s
    assert "not scored" in cap.describe(path)


@pytest.mark.skipif(not SMALL.exists(), reason="real capture not available")
@pytest.mark.slow  # reads the real capture (~1.3 s)
def test_montecarlo_flies_the_scenarios_capture_for_the_asked_duration(tmp_path: Path,
                                                                        monkeypatch) -> None:
    repo = SCENARIO_DIR.parent
    monkeypatch.chdir(repo)  # target.from_tlog is relative to the current directory
    out = tmp_path / "mc.json"
    rc = cli.main(["montecarlo", "--scenario", "scenarios/real-flight.toml", "--runs", "2",
                   "--duration", "40", "--quiet", "--json", str(out)])
    assert rc == 0
    s = json.loads(out.read_text())
    assert s["target_from"] == "../shared/data/ardusub_small.tlog"
    assert s["steps"] == 400 and s["tracking"]["lost_track_runs"] == 0
    # the capture, not the scenario's simulated target: the same as --target-from
    rc = cli.main(["montecarlo", "--scenario", "scenarios/real-flight.toml", "--runs", "2",
                   "--duration", "40", "--quiet", "--json", str(out), "--target-from",
                   str(SMALL)])
    assert json.loads(out.read_text())["mean"] == s["mean"]
    full = load_scenario(repo / "scenarios" / "real-flight.toml")
    assert full.duration_s >= read_fixes(SMALL).t_s[-1] - 1.0  # the whole capture


def test_montecarlo_refuses_a_missing_capture(tmp_path: Path, capsys) -> None:
    sc = (SCENARIO_DIR / "real-flight.toml").read_text().replace(
        '"../shared/data/ardusub_small.tlog"', f'"{tmp_path / "gone.tlog"}"')
    p = tmp_path / "s.toml"
    p.write_text(sc)
    assert cli.main(["montecarlo", "--scenario", str(p), "--runs", "1", "--quiet"]) == 2
    assert "no such capture file" in capsys.readouterr().err
    assert cli.main(["montecarlo", "--scenario", str(p), "--runs", "1", "--quiet",
                     "--duration", "0"]) == 2


@pytest.mark.slow  # a Monte Carlo over the real capture (~0.6 s)
@pytest.mark.skipif(not SMALL.exists(), reason="real capture not available")
def test_real_ardusub_path_as_target_with_the_neighbour_test() -> None:
    sc = shortened(load_scenario(SCENARIO_DIR / "real-flight.toml"), 120.0)
    cap = capture_truth(SMALL, sc)
    s = evaluate(sc, 4, 2, truth=cap.truth, truth_gaps_s=cap.gaps_s)
    assert s["tracking"]["lost_track_runs"] == 0 and s["tracking"]["good"]
    assert s["fdi"]["false_alarms_by_kind_per_10k_steps"]["SENSOR"] < 3.0


@pytest.mark.heavy
def test_a_lost_track_is_noticed_reinitialised_and_said() -> None:
    """The target jumps 60 m (as if it had flown unseen through a long gap): observations
    that agree with each other no longer fit any follower's estimate; each re-initialises
    from them, says so with a TRACK verdict, and clears it once its estimate fits again."""
    rng = np.random.default_rng(7)
    s = scene(6)
    jump = (60.0, 0.0)
    for k in range(1, 400):
        t = k * DT
        s.step(t, {i: obs(rng, t, jump if k >= 200 else (0.0, 0.0)) for i in range(1, 7)})
        if k == 199:
            assert not [v for v in s.verdicts if v.kind is FaultKind.TRACK]
    track = [(v.reporter, v.state, v.t_s) for v in s.verdicts if v.kind is FaultKind.TRACK]
    detected = [(r, t_s) for r, st, t_s in track if st is VerdictState.DETECTED]
    assert sorted(r for r, _ in detected) == [1, 2, 3, 4, 5, 6], track
    assert all(20.0 - 1e-9 <= t_s <= 21.0 for _, t_s in detected)
    assert sorted(r for r, st, _ in track if st is VerdictState.CLEARED) == [1, 2, 3, 4, 5, 6]
    assert sensor_verdicts(s) == []  # common-mode: nobody's sensor is blamed
    for f in s.followers:
        assert 1 <= f.counters.reinitialised <= 2
        assert f.final is not None
        truth = stop_and_go(f.final.t_s) + np.array(jump)
        assert np.linalg.norm(f.final.x[:2] - truth) < 5.0
