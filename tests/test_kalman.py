"""The filter against filterpy used directly and a textbook Joseph-form KF; late observations."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st

from fleettrack.core import models
from fleettrack.core.kalman import LateObservationError, TrackFilter, innovation_d2, predict_state
from fleettrack.core.types import FaultKind, Observation, VerdictState
from tests.conftest import make_scene, observe

MODELS = [
    models.ConstantVelocity(0.01),
    models.ConstantVelocity(2.0),
    models.PaperLTI(0.001, (8.0, 6.0), 0.01, 0.1),
    models.PaperLTI(0.05, (-3.0, 1.0), 0.3, 0.2),
]
MODEL_IDS = ["cv-0.01", "cv-2", "lti-paper", "lti-other"]


def random_spd(rng: np.random.Generator, n: int, lo: float = 0.5, hi: float = 20.0) -> np.ndarray:
    Qm, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return Qm @ np.diag(rng.uniform(lo, hi, n)) @ Qm.T


def sequence(rng: np.random.Generator, steps: int):
    """Variable dt, some steps without an observation, a random full R each observation."""
    t = 0.0
    for _ in range(steps):
        t += float(rng.choice([0.05, 0.1, 0.1, 0.1, 0.23, 0.5, 1.7]))
        if rng.random() < 0.2:
            yield t, None, None
        else:
            yield t, rng.normal(0.0, 50.0, 2), random_spd(rng, 2, 0.1, 30.0)


@pytest.mark.heavy
@pytest.mark.parametrize("model", MODELS, ids=MODEL_IDS)
def test_equals_filterpy_used_directly(model, rng) -> None:
    n = 2 * model.order
    x0 = rng.normal(0.0, 5.0, n)
    P0 = random_spd(rng, n)
    ours = TrackFilter(model, x0, P0, t0_s=3.0)
    ref = KalmanFilter(dim_x=n, dim_z=2)
    ref.x = x0.copy()
    ref.P = P0.copy()
    ref.H = models.position_H(model.order)
    ref.B = np.eye(n)
    t_prev = 3.0
    for t, z, R in sequence(rng, 300):
        dt = (t + 3.0) - t_prev
        t_prev = t + 3.0
        ref.F = models.F(model, dt)
        ref.Q = models.Q(model, dt)
        ref.predict(u=models.u(model, dt))
        ours.predict_to(t + 3.0)
        np.testing.assert_allclose(ours.x, ref.x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ours.P, ref.P, rtol=1e-12, atol=1e-12)
        if z is not None:
            ref.update(z, R=R)
            ours.update(z, R)
            np.testing.assert_allclose(ours.x, ref.x, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(ours.P, ref.P, rtol=1e-12, atol=1e-12)
    assert ours.t_s == pytest.approx(t_prev)


@pytest.mark.parametrize("model", MODELS, ids=MODEL_IDS)
def test_equals_textbook_joseph_form(model, rng) -> None:
    """A second oracle that is not filterpy: the equations of DESIGN.md section 2."""
    n = 2 * model.order
    x = rng.normal(0.0, 5.0, n)
    P = random_spd(rng, n)
    ours = TrackFilter(model, x, P, 0.0)
    H = models.position_H(model.order)
    I = np.eye(n)
    for t, z, R in sequence(rng, 200):
        dt = t - ours.t_s
        F, Q = models.F(model, dt), models.Q(model, dt)
        x = F @ x + models.u(model, dt)
        P = F @ P @ F.T + Q
        ours.predict_to(t)
        if z is not None:
            S = H @ P @ H.T + R
            K = P @ H.T @ np.linalg.inv(S)
            x = x + K @ (z - H @ x)
            P = (I - K @ H) @ P @ (I - K @ H).T + K @ R @ K.T
            ours.update(z, R)
        np.testing.assert_allclose(ours.x, x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ours.P, P, rtol=1e-9, atol=1e-9)


def test_predict_state_equals_filter_predict(rng) -> None:
    model = models.ConstantVelocity(0.3)
    x0, P0 = rng.normal(size=4), random_spd(rng, 4)
    f = TrackFilter(model, x0, P0, 1.0)
    f.predict_to(1.75)
    x, P = predict_state(model, x0, P0, 0.75)
    np.testing.assert_allclose(x, f.x, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(P, f.P, rtol=1e-14, atol=1e-14)


def test_late_observation_is_refused_and_changes_nothing() -> None:
    f = TrackFilter(models.ConstantVelocity(0.01), np.zeros(4), np.eye(4), 0.0)
    f.predict_to(1.0)
    x, P = f.x.copy(), f.P.copy()
    with pytest.raises(LateObservationError):
        f.predict_to(0.9)
    assert issubclass(LateObservationError, ValueError)
    assert f.t_s == 1.0
    np.testing.assert_array_equal(f.x, x)
    np.testing.assert_array_equal(f.P, P)
    f.predict_to(1.0)  # same time: nothing to do
    np.testing.assert_array_equal(f.P, P)


def test_shape_mismatch_is_refused() -> None:
    with pytest.raises(ValueError, match="do not fit"):
        TrackFilter(models.ConstantVelocity(0.01), np.zeros(2), np.eye(2), 0.0)
    with pytest.raises(ValueError, match="do not fit"):
        TrackFilter(models.PaperLTI(0.1, (1.0, 1.0), 0.1, 0.1), np.zeros(2), np.eye(4), 0.0)


def test_follower_drops_late_and_duplicate_observations(rng) -> None:
    """A late or repeated observation is counted and not fused: the state is as if none came."""
    scene_a = make_scene(3, rule="local")
    scene_b = make_scene(3, rule="local")
    a, b = scene_a.followers[0], scene_b.followers[0]
    dt = 0.1
    obs_prev = None
    for k in range(1, 40):
        t = k * dt
        obs = observe(rng, t)
        if k % 4 == 0 and obs_prev is not None:
            # deliver last step's observation again (duplicate, late) to a; nothing to b
            sa = a.begin_step(t, obs_prev)
            sb = b.begin_step(t, None)
        elif k % 4 == 2:
            late = Observation(t - 0.05, obs.z_m, obs.var_m2)  # stamped before the step
            sa = a.begin_step(t, late)
            sb = b.begin_step(t, None)
        else:
            sa = a.begin_step(t, obs)
            sb = b.begin_step(t, obs)
        assert sa.message.is_final and sb.message.is_final  # local: one stage
        np.testing.assert_array_equal(a.final.x, b.final.x)
        np.testing.assert_array_equal(a.final.P, b.final.P)
        obs_prev = obs
    assert a.counters.observations_late == 9 + 10
    assert b.counters.observations_late == 0
    assert a.counters.observations_used == b.counters.observations_used


def test_late_observations_do_not_keep_loc_quiet(rng) -> None:
    scene = make_scene(3, rule="local")
    f = scene.followers[1]
    verdicts = []
    for k in range(1, 20):
        t = k * 0.1
        obs = observe(rng, t if k <= 5 else 0.45)  # from step 6 on: stale timestamps
        verdicts += f.begin_step(t, obs).verdicts
    loc = [v for v in verdicts if v.kind is FaultKind.LOC]
    assert [(v.t_s, v.state) for v in loc] == [(pytest.approx(0.9), VerdictState.DETECTED)]
    assert f.counters.observations_late == 14


@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(
    model_ix=st.integers(0, len(MODELS) - 1),
    steps=st.lists(
        st.tuples(
            st.floats(1e-3, 5.0),  # dt
            st.booleans(),  # observed
            st.floats(1e-2, 1e3),  # R eigenvalue 1
            st.floats(1e-2, 1e3),  # R eigenvalue 2
            st.floats(0.0, np.pi),  # R rotation
        ),
        min_size=1,
        max_size=60,
    ),
)
def test_covariance_stays_symmetric_positive_definite(model_ix, steps) -> None:
    model = MODELS[model_ix]
    n = 2 * model.order
    f = TrackFilter(model, np.zeros(n), 25.0 * np.eye(n), 0.0)
    rng = np.random.default_rng(len(steps))
    t = 0.0
    for dt, observed, r1, r2, angle in steps:
        t += dt
        f.predict_to(t)
        if observed:
            c, s = np.cos(angle), np.sin(angle)
            U = np.array([[c, -s], [s, c]])
            R = U @ np.diag([r1, r2]) @ U.T
            f.update(rng.normal(0.0, 30.0, 2), R)
        P = f.P
        scale = np.max(np.abs(P))
        assert np.max(np.abs(P - P.T)) <= 1e-12 * scale
        assert np.linalg.eigvalsh(0.5 * (P + P.T)).min() > 0.0
        assert np.all(np.isfinite(f.x))


def test_innovation_d2_equals_the_textbook_form(rng) -> None:
    for model in (models.ConstantVelocity(0.3), models.ConstantVelocity(0.01)):
        n = 4
        for _ in range(20):
            A = rng.standard_normal((n, n))
            P = A @ A.T + np.eye(n)
            x = rng.standard_normal(n) * 10
            z = rng.standard_normal(2) * 10
            R = np.diag(rng.uniform(0.5, 9.0, 2))
            dt = float(rng.uniform(0.05, 0.5))
            xp, Pp = predict_state(model, x, P, dt)
            H = models.position_H(model.order)
            r = z - H @ xp
            want = float(r @ np.linalg.solve(H @ Pp @ H.T + R, r))
            got = innovation_d2(model, x, P, dt, z, R)
            assert got == pytest.approx(want, rel=1e-10)


def test_closed_form_2x2_inverse_is_numpys():
    from fleettrack.core.kalman import inv_2x2

    rng = np.random.default_rng(4)
    for _ in range(50):
        A = rng.standard_normal((2, 2))
        S = A @ A.T + 0.1 * np.eye(2)
        np.testing.assert_allclose(inv_2x2(S), np.linalg.inv(S), rtol=1e-12, atol=1e-12)
    with pytest.raises(np.linalg.LinAlgError):
        inv_2x2(np.ones((2, 2)))
    np.testing.assert_allclose(inv_2x2(3.0 * np.eye(3)), np.eye(3) / 3.0)  # not 2x2: numpy's
