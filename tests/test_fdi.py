"""FDI detectors on constructed sequences, and Follower-level verdicts in a hand-driven scene."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.stats import chi2

from fleettrack.core.fdi import FdiConfig, TimeoutDetector, WindowedChiSquare
from fleettrack.core.types import FINAL_STAGE, Estimate, FaultKind, Verdict, VerdictState
from tests.conftest import make_scene, observe

DT = 0.1


def t_of(k: int) -> float:
    """Step times as the engines make them: k * dt (not a running sum)."""
    return k * DT


# -- TimeoutDetector ------------------------------------------------------------------


def test_timeout_onset_and_clearance_timing_is_exact() -> None:
    det = TimeoutDetector(timeout_s=0.35, last_heard_s=0.0)
    changes = {}
    for k in range(1, 40):
        t = t_of(k)
        if k <= 10 or k >= 25:
            det.heard(t)
        change = det.check(t)
        if change is not None:
            changes[k] = change
    # last heard at 1.0; 1.3 - 1.0 = 0.3 <= 0.35, 1.4 - 1.0 = 0.4 > 0.35 -> onset at k = 14
    assert changes == {14: True, 25: False}


def test_timeout_boundary_uses_a_time_tolerance() -> None:
    det = TimeoutDetector(timeout_s=0.3, last_heard_s=0.1)
    # 0.1 + 0.3 in floats is 0.4000000000000001 > 0.4: silence of exactly the timeout is quiet
    assert det.check(0.1 + 0.3) is None
    assert det.check(0.4) is None
    assert det.check(0.40001) is True
    assert det.active
    assert det.check(0.5) is None  # still active: no new event
    det.heard(0.45)
    assert det.check(0.5) is False
    assert not det.active


def test_timeout_ignores_older_messages() -> None:
    det = TimeoutDetector(timeout_s=0.35, last_heard_s=1.0)
    det.heard(0.2)  # a delayed message from long ago does not move the clock back
    assert det.last_heard_s == 1.0
    assert det.check(1.3) is None


# -- WindowedChiSquare ---------------------------------------------------------------


def detector(window: int = 10, min_samples: int = 5, alpha: float = 1e-3) -> WindowedChiSquare:
    cfg = FdiConfig(alpha=alpha, window=window, min_samples=min_samples)
    return WindowedChiSquare(cfg.window, cfg.thresholds(), cfg.min_samples)


def test_thresholds_are_chi_square_quantiles() -> None:
    cfg = FdiConfig(alpha=1e-3, window=10, min_samples=5)
    th = cfg.thresholds()
    assert th.shape == (11,) and th[0] == np.inf
    for c in range(1, 11):
        assert th[c] == pytest.approx(chi2.ppf(1 - 1e-3, 2 * c), rel=1e-12)


def test_alarm_exactly_when_the_window_sum_exceeds_the_threshold() -> None:
    det = detector()
    th = det.thresholds
    for _ in range(4):
        det.push(th[5] / 4.0)
        assert not det.ready and not det.alarm  # fewer than min_samples: never alarms
    det.push(th[5] * 1e-9)  # now 5 samples summing to just above th[5]
    assert det.ready and det.samples == 5
    assert det.statistic > th[5] and det.alarm
    det2 = detector()
    for _ in range(5):
        det2.push(th[5] / 5.0 * (1 - 1e-9))
    assert det2.statistic < th[5] and not det2.alarm


def test_window_slides_and_missing_samples_take_a_slot() -> None:
    det = detector(window=4, min_samples=2)
    big = 10 * det.thresholds[4]
    det.push(big)
    det.push(0.0)
    assert det.alarm
    for _ in range(3):
        det.push(None)  # slots advance without samples: the big one falls out
    assert det.samples == 1 and det.statistic == 0.0 and not det.ready and not det.alarm
    det.push(None)
    assert det.samples == 0
    det.push(1.0)
    det.push(2.0)
    assert det.samples == 2 and det.statistic == 3.0
    assert not det.alarm  # 3 < chi2 quantile for 4 dof


def test_quiet_on_chi_square_input_at_the_expected_rate() -> None:
    """Each window sum of 10 chi2(2) samples is chi2(20): alarms in ~alpha of steps."""
    alpha = 0.01
    det = detector(alpha=alpha)
    rng = np.random.default_rng(5)
    steps = 20000
    alarms = 0
    for d2 in rng.chisquare(2, steps):
        det.push(float(d2))
        alarms += det.alarm
    rate = alarms / steps
    assert alpha / 3 < rate < 3 * alpha


def test_detects_an_offset() -> None:
    """Residuals with a 10 m bias on one axis, sigma 3 m: alarm within a few samples."""
    det = detector(alpha=1e-4)
    rng = np.random.default_rng(6)
    S = 9.0 + 0.5
    for _ in range(10):
        r = rng.normal(0.0, np.sqrt(S), 2)
        det.push(float(r @ r / S))
    assert not det.alarm
    first = None
    for k in range(10):
        r = rng.normal(0.0, np.sqrt(S), 2) + [10.0, 0.0]
        det.push(float(r @ r / S))
        if det.alarm and first is None:
            first = k
    assert first is not None and first <= 4
    assert det.alarm


@pytest.mark.parametrize(
    "kwargs",
    [{"loc_timeout_s": 0.0}, {"cn_timeout_s": -1.0}, {"alpha": 0.0}, {"alpha": 1.0},
     {"window": 0}, {"window": 5, "min_samples": 6}, {"min_samples": 0}],
)
def test_fdi_config_validation(kwargs) -> None:
    with pytest.raises(ValueError):
        FdiConfig(**kwargs)


# -- Follower level --------------------------------------------------------------------


def sensor_verdicts(verdicts: list[Verdict]) -> list[Verdict]:
    return [v for v in verdicts if v.kind is FaultKind.SENSOR]


@pytest.mark.parametrize("rule", ["icf", "ci"])
def test_offset_follower_isolates_itself_and_is_taken_back(rule) -> None:
    rng = np.random.default_rng(11)
    scene = make_scene(3, rule=rule)
    onset_k, end_k = 100, 200  # bias on UAV-1's east from t = 10 s to 20 s
    used_at_onset = used_during = 0
    for k in range(1, 300):
        t = t_of(k)
        bias = (10.0, 0.0) if onset_k <= k < end_k else (0.0, 0.0)
        obs = {1: observe(rng, t, offset_m=bias), 2: observe(rng, t), 3: observe(rng, t)}
        scene.step(t, obs)
        f1 = scene.followers[0]
        if k == onset_k + 10:
            used_at_onset = f1.counters.observations_used
        if k == end_k - 1:
            used_during = f1.counters.observations_used - used_at_onset
    assert used_during == 0  # isolated: its biased observations were not fused
    sv = sensor_verdicts(scene.verdicts)
    mine = [v for v in sv if v.reporter == 1]
    assert [(v.subject, v.state) for v in mine] == [
        (1, VerdictState.DETECTED),
        (1, VerdictState.CLEARED),
    ]
    detected, cleared = mine
    # the healthy followers do not blame themselves around the fault (isolation horizon 1 s);
    # a rare false alarm elsewhere is allowed (alpha 1e-4 per test), and they end healthy
    others = [v for v in sv if v.reporter != 1]
    assert not [v for v in others if v.t_s <= detected.t_s + 1.0 + 1e-9]
    assert sum(v.state is VerdictState.DETECTED for v in others) <= 1
    assert not scene.followers[1].isolated and not scene.followers[2].isolated
    assert all(v.kind is FaultKind.SENSOR for v in scene.verdicts)
    assert t_of(onset_k) - 1e-9 <= detected.t_s <= t_of(onset_k) + 1.0
    assert detected.peer == 0
    assert detected.statistic > FdiConfig().thresholds()[10] * 0.9
    # take-back: within the window length (plus the min-sample warm-up) after the bias ends
    assert t_of(end_k) - 1e-9 <= cleared.t_s <= t_of(end_k) + 1.5
    f1 = scene.followers[0]
    assert not f1.isolated
    assert f1.counters.observations_isolated > 0
    # the fleet kept tracking the truth
    truth = np.array([8.0 * t_of(299), 6.0 * t_of(299)])
    for final in scene.finals[-1]:
        assert np.linalg.norm(final.x[:2] - truth) < 3.0


def test_loc_verdict_when_observations_stop_and_clear_when_back() -> None:
    rng = np.random.default_rng(12)
    scene = make_scene(3)
    for k in range(1, 120):
        t = t_of(k)
        obs = {i: observe(rng, t) for i in (1, 2, 3) if not (i == 2 and 50 <= k < 80)}
        scene.step(t, obs)
    assert scene.verdicts == [
        # last observation at k = 49 (4.9 s); 5.3 - 4.9 = 0.4 > 0.35
        Verdict(t_of(53), 2, FaultKind.LOC, VerdictState.DETECTED, 2),
        Verdict(t_of(80), 2, FaultKind.LOC, VerdictState.CLEARED, 2),
    ]
    v = scene.verdicts[0]
    assert v.peer == 0 and v.reporter == v.subject == 2
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.t_s = 0.0  # type: ignore[misc]


@pytest.mark.parametrize("rule", ["icf", "ci", "local"])
def test_cn_verdict_when_a_neighbours_messages_stop(rule) -> None:
    rng = np.random.default_rng(13)
    scene = make_scene(4, rule=rule)  # ring 1-2-3-4-1
    for k in range(1, 100):
        t = t_of(k)
        obs = {i: observe(rng, t) for i in (1, 2, 3, 4)}
        cut = [(3, 2)] if 40 <= k < 70 else []  # UAV-2 stops hearing UAV-3, one direction
        scene.step(t, obs, cut)
    assert scene.verdicts == [
        Verdict(t_of(43), 2, FaultKind.CN, VerdictState.DETECTED, 2, peer=3),
        # heard again in step 70 after its check: cleared at the next check
        Verdict(t_of(71), 2, FaultKind.CN, VerdictState.CLEARED, 2, peer=3),
    ]
    assert all(isinstance(v, Verdict) for v in scene.verdicts)
    f2 = scene.followers[1]
    assert f2.expected() == (1, 3)


def test_cn_onset_stops_waiting_for_the_silent_neighbour() -> None:
    rng = np.random.default_rng(14)
    scene = make_scene(4)
    for k in range(1, 50):
        scene.step(t_of(k), {i: observe(rng, t_of(k)) for i in (1, 2, 3, 4)},
                   [(1, 2), (2, 1)] if k >= 20 else [])
    f2 = scene.followers[1]
    assert f2.expected() == (3,)
    reporters = {(v.reporter, v.peer) for v in scene.verdicts}
    assert reporters == {(1, 2), (2, 1)}


def test_isolation_needs_every_neighbour_to_disagree() -> None:
    """One wrong neighbour must not make a healthy follower drop its own sensor; all must."""
    rng = np.random.default_rng(15)
    scene = make_scene(4, rule="local")
    f = scene.followers[0]  # UAV-1, neighbours 4 and 2
    assert f.config.neighbours == (4, 2)
    P_nb = np.diag([0.5, 0.5, 0.05, 0.05])

    def neighbour_final(uav: int, t: float, offset: float) -> Estimate:
        x = np.array([8.0 * t + offset, 6.0 * t, 8.0, 6.0])
        return Estimate(uav, t, FINAL_STAGE, x, P_nb)

    isolated_at = None
    for k in range(1, 80):
        t = t_of(k)
        start = f.begin_step(t, observe(rng, t))
        assert start.message.is_final
        both_wrong = k >= 50
        f.receive(neighbour_final(2, t, 25.0))  # UAV-2's estimate is off by 25 m
        f.receive(neighbour_final(4, t, 25.0 if both_wrong else 0.0))
        if k < 50:
            assert not f.isolated, f"isolated at k={k} with a healthy neighbour agreeing"
        elif f.isolated and isolated_at is None:
            isolated_at = k
        scene.verdicts.extend(start.verdicts)
    assert f.pair_tests[2].alarm  # the test against the wrong neighbour did alarm
    assert isolated_at is not None and isolated_at <= 50 + 10
    sv = sensor_verdicts(scene.verdicts)
    assert [(v.reporter, v.subject, v.state) for v in sv] == [(1, 1, VerdictState.DETECTED)]
