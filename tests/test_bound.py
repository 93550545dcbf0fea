"""The delayed-information bound (fleettrack.evaluation.bound) against a direct computation.

The oracle conditions the joint Gaussian of every state and every observation a
follower holds, with no recursion at all; the bound's lag-augmented filter must
give the same variance at every horizon, and its steady state is where that
converges. Then the issue's table, and the cases with a closed answer.
"""

from __future__ import annotations

import numpy as np
import pytest

from fleettrack.core.models import ConstantVelocity
from fleettrack.evaluation.bound import (
    adjacency,
    complete,
    delayed_information_bound,
    delays,
    finite_horizon_variance,
    hop_distances,
    ring,
    ring_k,
    scenario_bound,
)
from tests.conftest import inner_loop

MODEL = ConstantVelocity(0.01)
DT = 0.1
VAR = 9.0  # sigma 3 m


def path(n: int) -> np.ndarray:
    """A line of n followers: every follower has its own delays."""
    A = np.zeros((n, n))
    for i in range(n - 1):
        A[i, i + 1] = A[i + 1, i] = 1.0
    return A


def direct_variance(graph: np.ndarray, rounds: int, P0: np.ndarray, steps: int,
                    uav: int, q_a: float = 0.01, var: float = VAR) -> float:
    """Per-axis position variance of E[x(T) | I_uav(T)], T = steps - 1, by conditioning the
    joint Gaussian of x(T) and every observation z_j(s), s <= T - delay_uav,j."""
    m = ConstantVelocity(q_a)
    F, Q = m.F1(DT), m.Q1(DT)
    T = steps - 1
    # Sigma[k] = Cov x(k); cross Cov(x(s), x(s')) = F^(s-s') Sigma[s'] for s >= s'
    Sigma = [P0]
    for _ in range(T):
        Sigma.append(F @ Sigma[-1] @ F.T + Q)
    Fp = [np.eye(2)]
    for _ in range(T):
        Fp.append(F @ Fp[-1])

    def cov(s: int, u: int) -> np.ndarray:  # Cov(x(s), x(u))
        return Fp[s - u] @ Sigma[u] if s >= u else (Fp[u - s] @ Sigma[s]).T

    hops = np.full(len(graph), -1)
    # hops from every follower to `uav`, breadth first, written out again here
    hops[uav - 1] = 0
    frontier, d = [uav - 1], 0
    while frontier:
        d += 1
        nxt = [j for i in frontier for j in np.flatnonzero(graph[i]) if hops[j] < 0]
        for j in nxt:
            hops[j] = d
        frontier = list(dict.fromkeys(nxt))
    obs = []  # (follower, step)
    for j, h in enumerate(hops):
        if h < 0:
            continue
        lag = 0 if h == 0 else int(np.ceil(h / rounds)) - 1
        obs += [(j, s) for s in range(0, T - lag + 1)]
    M = np.array([[cov(s, u)[0, 0] + (var if (j, s) == (l, u) else 0.0) for (l, u) in obs]
                  for (j, s) in obs])
    c = np.array([cov(T, s)[0, 0] for (_, s) in obs])
    return float(Sigma[T][0, 0] - c @ np.linalg.solve(M, c))


GRAPHS = {
    "ring-6": ring(6),
    "ring-7-k2": ring_k(7, 2),
    "path-5": path(5),
}


@pytest.mark.heavy
@pytest.mark.parametrize("name", inner_loop(GRAPHS, {"path-5"}))
@pytest.mark.parametrize("rounds", [1, 2])
def test_the_lag_augmented_filter_is_the_direct_conditional_variance(name: str,
                                                                     rounds: int) -> None:
    graph = GRAPHS[name]
    P0 = np.diag([25.0, 4.0])
    for uav in range(1, len(graph) + 1):
        for steps in (1, 4, 12, 40):
            got = finite_horizon_variance(graph, rounds, MODEL, DT, VAR, P0, steps, uav)
            want = direct_variance(graph, rounds, P0, steps, uav)
            assert got == pytest.approx(want, rel=1e-9), (name, rounds, uav, steps)


@pytest.mark.heavy
def test_the_steady_state_is_where_the_horizon_converges() -> None:
    graph = path(5)
    b = delayed_information_bound(graph, 1, MODEL, DT, VAR)
    P0 = np.diag([25.0, 4.0])
    for uav in (1, 3, 5):
        long = finite_horizon_variance(graph, 1, MODEL, DT, VAR, P0, 3000, uav)
        assert np.sqrt(2 * long) == pytest.approx(b.rmse_m[uav - 1], rel=1e-8)
    # the ends of a line hear the far end later than its middle does
    assert b.rmse_m[0] > b.rmse_m[2] and b.rmse_m[0] == pytest.approx(b.rmse_m[4])


def test_a_seeded_monte_carlo_of_the_delayed_filter_scores_the_bound() -> None:
    """Truth and observations drawn from the model; each follower's conditional mean given
    its delayed information (the direct formula's estimator) has the bound's error."""
    rng = np.random.default_rng(20240611)
    graph, rounds, T, runs = path(4), 1, 30, 4000
    F, Q = MODEL.F1(DT), MODEL.Q1(DT)
    P0 = np.diag([25.0, 4.0])
    lag = delays(hop_distances(graph), rounds)
    n = len(graph)
    # x(k) for every run (per axis), observations z_j(k)
    x = np.empty((runs, T, 2))
    x[:, 0] = rng.multivariate_normal(np.zeros(2), P0, size=runs)
    L = np.linalg.cholesky(Q)
    for k in range(1, T):
        x[:, k] = x[:, k - 1] @ F.T + rng.standard_normal((runs, 2)) @ L.T
    z = x[:, :, 0][:, :, None] + 3.0 * rng.standard_normal((runs, T, n))
    uav = 1
    obs = [(j, s) for j in range(n) for s in range(T - lag[uav - 1, j])]
    pos = x[:, :, 0]
    Cz = np.cov(np.column_stack([z[:, s, j] for j, s in obs] + [pos[:, T - 1]]).T)
    # the conditional mean with the model's exact covariances, as the direct oracle has them
    want = direct_variance(graph, rounds, P0, T, uav)
    weights = np.linalg.solve(Cz[:-1, :-1], Cz[:-1, -1])  # sample regression: close to exact
    est = np.column_stack([z[:, s, j] for j, s in obs]) @ weights
    mse = float(np.mean((est - pos[:, T - 1]) ** 2))
    assert mse == pytest.approx(want, rel=0.08)
    assert finite_horizon_variance(graph, rounds, MODEL, DT, VAR, P0, T, uav) == pytest.approx(
        want, rel=1e-9)


def test_the_issues_table() -> None:
    ring_3 = [delayed_information_bound(ring(n), 3, MODEL, DT, VAR).mean_ratio
              for n in (8, 16, 32, 64)]
    k2_3 = [delayed_information_bound(ring_k(n, 2), 3, MODEL, DT, VAR).mean_ratio
            for n in (8, 16, 32, 64)]
    assert np.round(ring_3, 2).tolist() == [1.00, 1.03, 1.11, 1.29]
    assert np.round(k2_3, 2).tolist() == [1.00, 1.01, 1.04, 1.13]
    # "the bound allows 1.72 x" lower mean RMSE at N = 64 than at N = 8 on the ring
    b8, b64 = (delayed_information_bound(ring(n), 3, MODEL, DT, VAR) for n in (8, 64))
    assert b8.mean_m / b64.mean_m == pytest.approx(1.72, abs=0.005)


def test_closed_cases() -> None:
    for n in (5, 12):
        c = delayed_information_bound(complete(n), 1, MODEL, DT, VAR)
        np.testing.assert_allclose(c.ratio, 1.0, rtol=1e-12)  # everyone hears everyone now
        far = delayed_information_bound(ring(n), n, MODEL, DT, VAR)  # rounds >= diameter
        np.testing.assert_allclose(far.ratio, 1.0, rtol=1e-12)
    # the centralized filter of n sensors is one sensor of variance VAR / n
    three = delayed_information_bound(complete(3), 1, MODEL, DT, VAR)
    alone = delayed_information_bound(np.zeros((3, 3)), 1, MODEL, DT, VAR / 3)  # no links
    assert three.centralized_m == pytest.approx(alone.rmse_m[0], rel=1e-12)
    # more rounds, or more links, never hurt
    r = [delayed_information_bound(ring(24), k, MODEL, DT, VAR).mean_m for k in (1, 2, 3, 6)]
    assert r == sorted(r, reverse=True)
    assert (delayed_information_bound(ring_k(24, 2), 3, MODEL, DT, VAR).mean_m
            < delayed_information_bound(ring(24), 3, MODEL, DT, VAR).mean_m)


def test_graph_forms_and_delays() -> None:
    A = ring(8)

    class Graph:
        n = 8

        def neighbours(self, uav: int) -> tuple[int, ...]:
            return ((uav - 2) % 8 + 1, uav % 8 + 1)

    np.testing.assert_array_equal(adjacency(Graph()), A)
    np.testing.assert_array_equal(adjacency((8, Graph().neighbours)), A)
    hops = hop_distances(A)
    assert hops[0].tolist() == [0, 1, 2, 3, 4, 3, 2, 1]
    assert delays(hops, 3)[0].tolist() == [0, 0, 0, 0, 1, 0, 0, 0]
    assert delays(np.array([[0, 1, 3, 4, 6, 7, -1]]), 3).tolist() == [[0, 0, 0, 1, 1, 2, -1]]
    split = np.zeros((4, 4))
    split[0, 1] = split[1, 0] = split[2, 3] = split[3, 2] = 1.0
    b = delayed_information_bound(split, 1, MODEL, DT, VAR)  # two halves: each hears two
    pair = delayed_information_bound(np.ones((2, 2)), 1, MODEL, DT, VAR)
    np.testing.assert_allclose(b.rmse_m, pair.rmse_m[0], rtol=1e-12)


def test_scenario_bound_reads_the_model_noise_and_rounds() -> None:
    from fleettrack.scenario import load_scenario
    from tests.conftest import SCENARIO_DIR

    sc = load_scenario(SCENARIO_DIR / "nominal-16.toml")
    b = scenario_bound(sc)
    assert b.rmse_m.shape == (16,) and b.rounds == 3
    assert b.mean_ratio == pytest.approx(
        delayed_information_bound(ring(16), 3, MODEL, DT, VAR).mean_ratio, rel=1e-12)
