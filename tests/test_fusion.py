"""Fusion rules: information form, ICF consensus, covariance intersection; Follower P invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import sqrtm

from fleettrack.core import fusion, models
from fleettrack.core.kalman import TrackFilter
from fleettrack.core.topology import ring_neighbours
from fleettrack.core.types import FINAL_STAGE, Contribution, Estimate
from fleettrack.mavlink.codec import _CONTRIBUTION_SETTERS, _trusted  # the codec's own
from tests.conftest import make_scene, observe


def spd_from(values: list[float], angle: float, n: int) -> np.ndarray:
    """An SPD matrix with eigenvalues `values` (first n) and a rotation in the first plane."""
    c, s = np.cos(angle), np.sin(angle)
    U = np.eye(n)
    U[:2, :2] = [[c, -s], [s, c]]
    if n == 4:
        # couple position and velocity too
        V = np.eye(4)
        V[np.ix_([0, 2], [0, 2])] = [[c, s], [-s, c]]
        U = U @ V
    return U @ np.diag(values[:n]) @ U.T


def test_information_round_trip(rng) -> None:
    A = rng.standard_normal((4, 4))
    P = A @ A.T + 0.5 * np.eye(4)
    x = rng.standard_normal(4)
    v, V = fusion.to_information(x, P)
    np.testing.assert_allclose(V @ P, np.eye(4), atol=1e-10)
    x2, P2 = fusion.from_information(v, V)
    np.testing.assert_allclose(x2, x, atol=1e-10)
    np.testing.assert_allclose(P2, P, rtol=1e-10)
    np.testing.assert_array_equal(P2, P2.T)


def ring_consensus(states: list[tuple[np.ndarray, np.ndarray]], iterations: int,
                   epsilon: float = 1.0 / 3.0) -> list[tuple[np.ndarray, np.ndarray]]:
    n = len(states)
    for _ in range(iterations):
        states = [
            fusion.consensus_iteration(
                *states[i], [states[j - 1] for j in ring_neighbours(i + 1, n)], epsilon
            )
            for i in range(n)
        ]
    return states


@pytest.mark.parametrize("k", [0, 1, 2, 3])
@pytest.mark.parametrize("n", [2, 4])
def test_packed_consensus_is_the_matrix_step_to_the_last_bit(rng, n, k) -> None:
    def state():
        A = rng.standard_normal((n, n))
        return rng.standard_normal(n), A @ A.T + np.eye(n)

    own, neighbours = state(), [state() for _ in range(k)]
    v, V = fusion.consensus_iteration(*own, neighbours, 1.0 / 3.0)
    packed = fusion.consensus_packed(fusion.pack_information(*own),
                                     [fusion.pack_information(*s) for s in neighbours], 1.0 / 3.0)
    assert packed == fusion.pack_information(v, V)  # exactly: the same operations, in order
    v2, V2 = fusion.unpack_information(packed, n)
    assert np.array_equal(v2, v) and np.array_equal(V2, V)  # V symmetric: the upper half says all


def test_contribution_reads_like_an_information_estimate(rng) -> None:
    A = rng.standard_normal((4, 4))
    v, V = rng.standard_normal(4), A @ A.T + np.eye(4)
    c = Contribution(3, 0.5, 1, 4, fusion.pack_information(v, V))
    assert c.information and not c.is_final
    assert np.array_equal(c.x, v) and np.array_equal(c.P, V)
    assert fusion.contribution_values(c) is c.values
    est = Estimate(3, 0.5, 1, v, V, information=True)
    assert fusion.contribution_values(est) == c.values
    x, P = fusion.from_information(v, V)  # a peer sending covariances: converted
    np.testing.assert_allclose(fusion.contribution_values(Estimate(3, 0.5, 1, x, P)), c.values,
                               rtol=1e-9)
    with pytest.raises(ValueError, match="non-finite"):
        Contribution(3, 0.5, 1, 2, (math.nan, 0.0, 1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="values"):
        Contribution(3, 0.5, 1, 4, c.values[:-1])
    with pytest.raises(ValueError, match="stage"):
        Contribution(3, 0.5, FINAL_STAGE, 4, c.values)
    d = _trusted(Contribution, _CONTRIBUTION_SETTERS, 3, 0.5, 1, 4, c.values)  # codec-checked
    assert (d.uav, d.t_s, d.stage, d.dim, d.values) == (3, 0.5, 1, 4, c.values)


def test_consensus_preserves_the_sum_and_reaches_the_average(rng) -> None:
    N = 8
    states = []
    for _ in range(N):
        A = rng.standard_normal((4, 4))
        states.append((rng.standard_normal(4), A @ A.T + np.eye(4)))
    v_sum = sum(s[0] for s in states)
    V_sum = sum(s[1] for s in states)
    one = ring_consensus(states, 1)
    np.testing.assert_allclose(sum(s[0] for s in one), v_sum, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(sum(s[1] for s in one), V_sum, rtol=1e-12)
    # ring of 8 with eps = 1/3: second eigenvalue 1/3 + 2/3 cos(2 pi / 8) ~ 0.80 -> 200 rounds
    done = ring_consensus(states, 200)
    for v, V in done:
        np.testing.assert_allclose(N * v, v_sum, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(N * V, V_sum, rtol=1e-9)
    # few rounds are not yet there: the test above is not trivially satisfied
    v3, V3 = ring_consensus(states, 3)[0]
    assert np.max(np.abs(N * V3 - V_sum)) > 1e-3


def test_icf_with_equal_priors_and_full_consensus_is_centralized(rng) -> None:
    """Contributions J/N + H'R^-1 H averaged to convergence, times N, are the centralized update."""
    N = 6
    model = models.ConstantVelocity(0.05)
    H = models.position_H(2)
    x0, P0 = rng.standard_normal(4), np.diag([20.0, 20.0, 4.0, 4.0])
    central = TrackFilter(model, x0, P0, 0.0)
    local = [TrackFilter(model, x0, P0, 0.0) for _ in range(N)]
    for k in range(1, 6):
        t = 0.1 * k
        central.predict_to(t)
        zs = [rng.normal(0.0, 3.0, 2) for _ in range(N)]
        Rs = [np.diag(rng.uniform(1.0, 16.0, 2)) for _ in range(N)]
        for z, R in zip(zs, Rs, strict=True):
            central.update(z, R)
        contributions = []
        for f, z, R in zip(local, zs, Rs, strict=True):
            f.predict_to(t)
            Vp = np.linalg.inv(f.P) / N
            Ri = np.linalg.inv(R)
            contributions.append((Vp @ f.x + H.T @ Ri @ z, Vp + H.T @ Ri @ H))
        done = ring_consensus(contributions, 300)
        for f, (v, V) in zip(local, done, strict=True):
            x, P = fusion.from_information(N * v, N * V)
            np.testing.assert_allclose(x, central.x, rtol=1e-8, atol=1e-8)
            np.testing.assert_allclose(P, central.P, rtol=1e-8, atol=1e-10)
            f.set_state(x, P)


def test_follower_icf_on_a_triangle_is_centralized(rng) -> None:
    """On a ring of 3 every follower hears everyone, and eps = 1/3 averages in one round."""
    scene = make_scene(3, rule="icf", iterations=1)
    x0 = scene.followers[0].filter.x.copy()
    P0 = scene.followers[0].filter.P.copy()
    central = TrackFilter(scene.followers[0].config.model, x0, P0, 0.0)
    for k in range(1, 30):
        t = 0.1 * k
        obs = {i: observe(rng, t) for i in (1, 2, 3)}
        scene.step(t, obs)
        central.predict_to(t)
        for o in obs.values():
            central.update(np.array(o.z_m), np.diag(o.var_m2))
        for final in scene.finals[-1]:
            np.testing.assert_allclose(final.x, central.x, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(final.P, central.P, rtol=1e-9, atol=1e-12)


rho_st = st.floats(-0.99, 0.99)
eig_st = st.lists(st.floats(0.05, 50.0), min_size=4, max_size=4)


@settings(max_examples=150, deadline=None, derandomize=True, database=None)
@given(rho=rho_st, e1=eig_st, e2=eig_st, a1=st.floats(0, np.pi), a2=st.floats(0, np.pi),
       dim=st.sampled_from([2, 4]))
def test_ci_is_consistent_for_any_correlation(rho, e1, e2, a1, a2, dim) -> None:
    """Errors e1, e2 with joint covariance [[P1, C], [C', P2]], C = rho P1^1/2 P2^1/2':
    the fused error K1 e1 + K2 e2 has covariance below the CI covariance."""
    P1, P2 = spd_from(e1, a1, dim), spd_from(e2, a2, dim)
    L1, L2 = np.real(sqrtm(P1)), np.real(sqrtm(P2))
    C = rho * L1 @ L2.T
    joint = np.block([[P1, C], [C.T, P2]])
    zero = np.zeros(dim)
    # the fused mean is linear in the inputs: read its gains off unit inputs
    K1 = np.column_stack([fusion.covariance_intersection([(e, P1), (zero, P2)])[0]
                          for e in np.eye(dim)])
    K2 = np.column_stack([fusion.covariance_intersection([(zero, P1), (e, P2)])[0]
                          for e in np.eye(dim)])
    _, P_ci = fusion.covariance_intersection([(zero, P1), (zero, P2)])
    np.testing.assert_allclose(K1 + K2, np.eye(dim), atol=1e-9)  # unbiased
    K = np.hstack([K1, K2])
    true_cov = K @ joint @ K.T
    gap = np.linalg.eigvalsh(P_ci - true_cov).min()
    assert gap >= -1e-9 * np.abs(P_ci).max()


def test_ci_of_identical_estimates_is_the_estimate(rng) -> None:
    A = rng.standard_normal((4, 4))
    P = A @ A.T + np.eye(4)
    x = rng.standard_normal(4)
    xf, Pf = fusion.covariance_intersection([(x, P), (x, P), (x, P)])
    np.testing.assert_allclose(xf, x, atol=1e-10)
    np.testing.assert_allclose(Pf, P, rtol=1e-10)


def test_ci_weights_favour_the_better_estimate() -> None:
    x1, x2 = np.array([0.0, 0.0]), np.array([10.0, 0.0])
    xf, Pf = fusion.covariance_intersection([(x1, np.eye(2)), (x2, 9.0 * np.eye(2))])
    # w ∝ 1/tr: w1 = 0.9, w2 = 0.1; V = 0.9 + 0.1/9; x = (0.1/9 * 10) / V
    V = 0.9 + 0.1 / 9.0
    np.testing.assert_allclose(Pf, np.eye(2) / V, rtol=1e-12)
    np.testing.assert_allclose(xf, [(0.1 / 9.0 * 10.0) / V, 0.0], rtol=1e-12)


@pytest.mark.heavy
@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(
    rule=st.sampled_from(["icf", "ci", "local"]),
    n=st.sampled_from([3, 4, 5]),
    seed=st.integers(0, 2**32 - 1),
    loss=st.floats(0.0, 0.9),
    obs_p=st.floats(0.0, 1.0),
    steps=st.integers(1, 40),
)
def test_follower_published_P_stays_symmetric_pd_under_message_loss(rule, n, seed, loss, obs_p,
                                                                     steps) -> None:
    scene = make_scene(n, rule=rule, iterations=3)
    rng = np.random.default_rng(seed)
    pairs = [(j, i) for i in range(1, n + 1) for j in ring_neighbours(i, n)]
    t = 0.0
    for _ in range(steps):
        t += float(rng.choice([0.1, 0.1, 0.2, 0.7]))
        obs = {i: observe(rng, t, sigma_m=float(rng.uniform(0.3, 10.0)))
               for i in range(1, n + 1) if rng.random() < obs_p}
        cut = [p for p in pairs if rng.random() < loss]
        scene.step(t, obs, cut)
        for final in scene.finals[-1]:
            P = final.P
            assert final.is_final and final.t_s == t
            assert np.max(np.abs(P - P.T)) <= 1e-12 * np.abs(P).max()
            assert np.linalg.eigvalsh(P).min() > 0.0


@pytest.mark.parametrize("rule", ["icf", "ci"])
def test_follower_under_loc_tracks_from_neighbours(rule, rng) -> None:
    """No own observations: the fused estimate stays near the others, far from open loop."""
    scene = make_scene(5, rule=rule)
    for k in range(1, 301):
        t = 0.1 * k
        obs = {i: observe(rng, t) for i in range(1, 6) if i != 3 or t < 5.0}
        scene.step(t, obs)
    truth = np.array([8.0 * 30.0, 6.0 * 30.0])
    err = [np.linalg.norm(f.x[:2] - truth) for f in scene.finals[-1]]
    assert err[2] < 3.0
    P3 = scene.finals[-1][2].P
    assert np.trace(P3[:2, :2]) < 4.0 * np.trace(scene.finals[-1][0].P[:2, :2])


def test_icf_rounds_travel_in_information_form_and_covariance_form_fuses_the_same() -> None:
    """Consensus messages carry (Y x, Y) with the INFORMATION_FORM flag through the codec;
    a peer sending the older covariance form (x, Y^-1) gives the same fused estimate."""
    from fleettrack.core.fusion import from_information
    from fleettrack.mavlink import codec as mc

    def run(convert):
        scene = make_scene(n=3, iterations=3)
        rng_local = np.random.default_rng(5)
        t = 0.1
        starts = [f.begin_step(t, observe(rng_local, t)) for f in scene.followers]
        messages = [s.message for s in starts]
        for _ in range(3):
            for f in scene.followers:
                for j in f.config.neighbours:
                    f.receive(convert(messages[j - 1]))
            messages = [f.advance() for f in scene.followers]
        return messages

    def wire(e):
        return mc.estimate_from_msg(mc.estimate_to_msg(e))

    def covariance_form(e):
        if not e.information:
            return e
        x, C = from_information(e.x, e.P)
        return Estimate(e.uav, e.t_s, e.stage, x, C)

    rng_local = np.random.default_rng(5)
    scene = make_scene(n=3, iterations=3)
    start = scene.followers[0].begin_step(0.1, observe(rng_local, 0.1))
    assert start.message.information and start.message.stage == 0
    m = mc.estimate_to_msg(start.message)
    assert m.flags & mc.EstimateFlags.INFORMATION_FORM
    back = mc.estimate_from_msg(m)
    assert back.information and np.array_equal(back.P, start.message.P)

    via_wire = run(wire)
    via_covariance = run(covariance_form)
    for a, b in zip(via_wire, via_covariance, strict=True):
        assert a.stage == b.stage == FINAL_STAGE and not a.information
        np.testing.assert_allclose(a.x, b.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(a.P, b.P, rtol=1e-9, atol=1e-12)


def test_inverse_is_numpys_inverse_bit_for_bit():
    """The fast path calls the kernel np.linalg.inv calls: the same bits, any float
    matrix (SPD or not, a transposed view); singular ones still raise, and a non-finite
    one gives what numpy gives."""
    rng = np.random.default_rng(7)
    for n in (2, 4, 6):
        for _ in range(50):
            A = rng.standard_normal((n, n)) * 10.0 ** rng.uniform(-3, 3)
            for M in (A, A @ A.T + 1e-3 * np.eye(n), A.T):
                assert np.array_equal(fusion.inverse(M), np.linalg.inv(M))
    for singular in (np.ones((4, 4)), np.zeros((2, 2))):
        with pytest.raises(np.linalg.LinAlgError):
            fusion.inverse(singular)
    odd = np.diag([1.0, np.inf])
    assert np.array_equal(fusion.inverse(odd), np.linalg.inv(odd))
    assert np.array_equal(fusion.inverse(np.eye(3, dtype=np.float32)), np.eye(3))
