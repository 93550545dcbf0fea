"""Motion models against closed forms; the filter's steady state against the Riccati equation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm, solve_discrete_are

from fleettrack.core import models
from fleettrack.core.kalman import TrackFilter


def van_loan(A: np.ndarray, Qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of dx = A x dt + dw, E[dw dw'] = Qc dt (van Loan 1978)."""
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = Qc
    M[n:, n:] = A.T
    G = expm(M * dt)
    F = G[n:, n:].T
    return F, F @ G[:n, n:]


def cv_continuous(q_a: float) -> tuple[np.ndarray, np.ndarray]:
    """Full 4-state continuous CV model, derivative-major [x, y, vx, vy]."""
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    Qc = np.diag([0.0, 0.0, q_a, q_a])
    return A, Qc


@pytest.mark.parametrize("dt", [0.01, 0.1, 0.37, 1.0, 4.0])
@pytest.mark.parametrize("q_a", [0.01, 0.5, 3.0])
def test_cv_F_Q_equal_van_loan(dt: float, q_a: float) -> None:
    model = models.ConstantVelocity(q_a)
    F_ref, Q_ref = van_loan(*cv_continuous(q_a), dt)
    np.testing.assert_allclose(models.F(model, dt), F_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(models.Q(model, dt), Q_ref, rtol=1e-9, atol=1e-15)
    np.testing.assert_array_equal(models.u(model, dt), np.zeros(4))


def test_cv_steps_compose() -> None:
    """Two steps of the exact discretisation are one step of their sum."""
    model = models.ConstantVelocity(0.2)
    a, b = 0.13, 0.29
    F_a, F_b = models.F(model, a), models.F(model, b)
    np.testing.assert_allclose(F_b @ F_a, models.F(model, a + b), atol=1e-14)
    Q_two = F_b @ models.Q(model, a) @ F_b.T + models.Q(model, b)
    np.testing.assert_allclose(Q_two, models.Q(model, a + b), rtol=1e-12)


def test_full_matrix_layout_is_derivative_major() -> None:
    model = models.ConstantVelocity(1.0)
    F = models.F(model, 0.5)
    x = np.array([1.0, 2.0, 3.0, 4.0])  # x, y, vx, vy
    np.testing.assert_allclose(F @ x, [1.0 + 1.5, 2.0 + 2.0, 3.0, 4.0])
    H = models.position_H(2)
    np.testing.assert_array_equal(H @ x, [1.0, 2.0])
    np.testing.assert_array_equal(models.position_H(1), np.eye(2))


def lti() -> models.PaperLTI:
    return models.PaperLTI(gamma=0.001, b_mps=(8.0, 6.0), q_m2=0.01, dt0_s=0.1)


def test_lti_nominal_step_is_the_paper() -> None:
    m = lti()
    np.testing.assert_array_equal(models.F(m, 0.1), (1 - 0.001) * np.eye(2))
    np.testing.assert_array_equal(models.Q(m, 0.1), 0.01 * np.eye(2))
    np.testing.assert_allclose(models.u(m, 0.1), [0.8, 0.6], rtol=1e-15)


@pytest.mark.parametrize("n", [2, 3, 7, 10])
def test_lti_fractional_steps_compose(n: int) -> None:
    """n steps of dt0/n: F composes to (1 - gamma) exactly, Q and u scale with dt."""
    m = lti()
    dt = m.dt0_s / n
    F_small = models.F(m, dt)
    np.testing.assert_allclose(np.linalg.matrix_power(F_small, n), models.F(m, m.dt0_s),
                               rtol=1e-13)
    np.testing.assert_allclose(models.Q(m, dt) * n, models.Q(m, m.dt0_s), rtol=1e-13)
    np.testing.assert_allclose(models.u(m, dt) * n, models.u(m, m.dt0_s), rtol=1e-13)
    # the mean after n small steps matches one nominal step to O(gamma b dt0)
    x0 = np.array([100.0, -50.0])
    x = x0.copy()
    for _ in range(n):
        x = F_small @ x + models.u(m, dt)
    one = models.F(m, m.dt0_s) @ x0 + models.u(m, m.dt0_s)
    assert np.max(np.abs(x - one)) < 2 * m.gamma * 8.0 * m.dt0_s


def test_lti_longer_step_composes() -> None:
    m = lti()
    F_big = models.F(m, 0.25)
    np.testing.assert_allclose(F_big, (1 - 0.001) ** 2.5 * np.eye(2), rtol=1e-14)
    np.testing.assert_allclose(models.F(m, 0.15) @ models.F(m, 0.1), F_big, rtol=1e-14)


def test_velocity_of() -> None:
    cv = models.ConstantVelocity(0.01)
    assert models.velocity_of(cv, np.array([1.0, 2.0, 3.0, 4.0]), 0.1) == (3.0, 4.0)
    m = lti()
    vx, vy = models.velocity_of(m, np.array([0.0, 0.0]), 0.1)
    assert vx == pytest.approx(8.0) and vy == pytest.approx(6.0)
    vx, _ = models.velocity_of(m, np.array([1000.0, 0.0]), 0.1)
    assert vx == pytest.approx(8.0 - 0.001 * 1000.0 / 0.1)


@pytest.mark.parametrize("dt", [0.1, 0.37, 1.0, 4.0])
def test_ca_F_Q_equal_van_loan(dt: float) -> None:
    """White jerk: position, velocity and acceleration per axis, derivative-major."""
    q_j = 0.3
    A = np.zeros((6, 6))
    A[0, 2] = A[1, 3] = A[2, 4] = A[3, 5] = 1.0
    F_ref, Q_ref = van_loan(A, np.diag([0.0, 0.0, 0.0, 0.0, q_j, q_j]), dt)
    model = models.ConstantAcceleration(q_j)
    np.testing.assert_allclose(models.F(model, dt), F_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(models.Q(model, dt), Q_ref, rtol=1e-9, atol=1e-15)
    assert model.order == 3 and models.velocity_of(model, np.arange(6.0), dt) == (2.0, 3.0)


@pytest.mark.parametrize(
    "build",
    [
        lambda: models.ConstantVelocity(-1.0),
        lambda: models.ConstantVelocity(float("nan")),
        lambda: models.ConstantAcceleration(-1.0),
        lambda: models.PaperLTI(0.0, (1.0, 1.0), 0.1, 0.1),
        lambda: models.PaperLTI(1.0, (1.0, 1.0), 0.1, 0.1),
        lambda: models.PaperLTI(0.1, (1.0, 1.0), -0.1, 0.1),
        lambda: models.PaperLTI(0.1, (1.0, 1.0), 0.1, 0.0),
    ],
)
def test_model_validation(build) -> None:
    with pytest.raises(ValueError):
        build()


def steady_state(model: models.MotionModel, dt: float, r: float, steps: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Run a TrackFilter with an observation every step; return (prior P, posterior P)."""
    n = 2 * model.order
    f = TrackFilter(model, np.zeros(n), 100.0 * np.eye(n), 0.0)
    R = r * np.eye(2)
    prior = f.P
    for k in range(1, steps + 1):
        f.predict_to(k * dt)
        prior = f.P.copy()
        f.update(rng.normal(0.0, 10.0, 2), R)
    return prior, f.P.copy()


@pytest.mark.heavy
@pytest.mark.parametrize(
    ("model", "steps"),
    [
        (models.ConstantVelocity(0.01), 6000),
        (models.ConstantVelocity(1.0), 2000),
        (models.PaperLTI(0.001, (8.0, 6.0), 0.01, 0.1), 2000),
        (models.PaperLTI(0.2, (1.0, -1.0), 0.5, 0.1), 500),
    ],
    ids=["cv-slow", "cv-fast", "lti-paper", "lti-strong"],
)
def test_filter_steady_state_is_the_dare_solution(model, steps, rng) -> None:
    dt, r = 0.1, 9.0
    F, Q, H = models.F(model, dt), models.Q(model, dt), models.position_H(model.order)
    R = r * np.eye(2)
    # Filter Riccati equation = the control DARE on the transposed (dual) problem.
    P_prior = solve_discrete_are(F.T, H.T, Q, R)
    S = H @ P_prior @ H.T + R
    P_post = P_prior - P_prior @ H.T @ np.linalg.solve(S, H @ P_prior)
    prior, post = steady_state(model, dt, r, steps, rng)
    np.testing.assert_allclose(prior, P_prior, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(post, P_post, rtol=1e-6, atol=1e-9)


@pytest.mark.heavy
def test_adaptive_levels_follow_the_target_and_inflate_the_covariance() -> None:
    """A still target's observations settle the levels low; a manoeuvring one's (a reversal
    every 4 s at 3 m/s^2) raise them, and the step's inflation is the level's excess."""
    model = models.AdaptiveCV()
    rng = np.random.default_rng(7)
    dt, R = 0.1, np.eye(2) * 9.0
    x0, P0 = np.zeros(4), np.diag([100.0, 100.0, 9.0, 9.0])

    def fly(accel: float) -> models.ModeProbabilities:
        modes = model.adaptation(x0, P0)
        p, v = np.zeros(2), np.zeros(2)
        for k in range(600):
            a = accel * (1.0 if (k // 40) % 2 == 0 else -1.0)
            v = v + a * dt
            p = p + v * dt
            modes.advance(p + rng.normal(0.0, 3.0, 2), R, dt)
        return modes

    still, moving = fly(0.0), fly(3.0)
    assert still.q_last < 0.05 < 1.0 < moving.q_last
    q = np.array(model.q_modes)
    assert still.mu[q <= 0.011].sum() > 0.8 and moving.mu[q >= 0.99].sum() > 0.8
    infl = moving.inflation()
    np.testing.assert_allclose(infl, (moving.q_last - model.q_modes[0]) * models.cv_unit(dt))
    M = len(model.q_modes)
    assert model.adaptation(x0, P0).mu.tolist() == [1.0 / M] * M  # nothing known at first
    assert models.ConstantVelocity(1.0).adaptation(x0, P0) is None


def test_adaptive_model_refuses_bad_levels() -> None:
    with pytest.raises(ValueError, match="increasing"):
        models.AdaptiveCV(q_modes=(1.0, 0.1))
    with pytest.raises(ValueError, match="sojourn_s"):
        models.AdaptiveCV(sojourn_s=0.0)


@pytest.mark.heavy
def test_adaptive_ca_levels_settle_on_a_turn_and_rise_on_jerks() -> None:
    """The jerk bank: a steady turn (a constant-magnitude acceleration turning slowly, as a
    car on a bend) keeps the levels low; an acceleration that flips sign every 4 s (a
    multicopter's reversals) raises them; the inflation is the level's excess
    over the lowest, times the step's unit CA noise."""
    model = models.AdaptiveCA()
    rng = np.random.default_rng(11)
    dt, R = 0.1, np.eye(2) * 9.0
    x0, P0 = np.zeros(6), np.diag([100.0, 100.0, 25.0, 25.0, 1.0, 1.0])

    def fly(turn: bool) -> models.ModeProbabilities:
        modes = model.adaptation(x0, P0)
        w = 5.0 / 150.0
        p, v = np.zeros(2), np.array([-8.0, 0.0])
        for k in range(1, 301):
            if turn:  # 5 m/s on a 150 m circle
                t = k * dt
                p = 150.0 * np.array([np.sin(w * t), 1.0 - np.cos(w * t)])
            else:  # +-4 m/s^2 along east, flipped every 4 s
                v = v + np.array([4.0 if (k // 40) % 2 == 0 else -4.0, 0.0]) * dt
                p = p + v * dt
            seen = k % 2 == 0  # 5 Hz observations
            modes.advance(p + rng.normal(0.0, 3.0, 2) if seen else None, R, dt)
        return modes

    turn, jerky = fly(True), fly(False)
    assert turn.q_last < 0.01 < 1.0 < jerky.q_last
    np.testing.assert_allclose(jerky.inflation(),
                               (jerky.q_last - model.q_modes[0]) * models.ca_unit(dt))
    f = TrackFilter(model, x0, P0, 0.0)
    assert f.modes is not None and f.P.shape == (6, 6)
    np.testing.assert_allclose(models.Q(model, dt),
                               model.q_modes[0] * models.full_matrix(models.ca_unit(dt)))
    with pytest.raises(ValueError, match="increasing"):
        models.AdaptiveCA(q_modes=(1.0, 0.1))
