"""The delayed-information bound: the best any decentralized rule can do on a graph. Pure numpy.

With one hop per message round and `rounds` rounds per step, follower i can
have follower j's observation of step t no sooner than at step

    t + delay_ij,   delay_ij = max(0, ceil(d_ij / rounds) - 1)

(d_ij: hops from j to i; an observation travels `rounds` hops within its own
step, then `rounds` more each step after). Whatever a rule sends, follower i's
estimate of x(t) is a function of the information set

    I_i(t) = { z_j(s) : s <= t - delay_ij }

and the best such function, in mean square, is the conditional mean given
I_i(t). For a linear Gaussian model its error covariance comes from a Kalman
filter over the lag-augmented state X(t) = [x(t), x(t-1), ..., x(t-D)]
(D = the largest delay): at step t the new members of I_i(t) are z_j(t - delay_ij),
one observation of block delay_ij of X(t) per follower j. The observations of
one delay are of the same state, so they combine into one with information
sum_j R_j^-1. The steady state of that filter's Riccati recursion is the bound;
its position RMSE is sqrt(trace) of the position block of x(t).

The centralized filter is the same with every delay 0. The bound's ratio to
it is what a rule's decentralized/centralized ratio is judged by.

The motion model enters per axis (`MotionModel.F1`, `Q1`): the axes are
independent in every model of `fleettrack.core.models`, so each is a filter of
`order * (D + 1)` states. The graph is an (n, n) adjacency, a neighbour
function of 1-based ids, or any object with `n` and `neighbours(uav)` (such as
`fleettrack.core.topology`'s graphs); `ring` and `ring_k` build the paper's
graph and its k-neighbour variant here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from fleettrack.core.models import MotionModel
from fleettrack.core.types import FloatArray

GraphLike = Any
"""An (n, n) adjacency (nonzero: linked), an object with `n` and `neighbours(uav)`, or
a pair (n, neighbours) with neighbours(uav) -> iterable of 1-based ids."""

MAX_ITERATIONS = 200_000
TOLERANCE = 1e-12
"""The Riccati iteration stops when the posterior of x(t) moves less than this, relative."""


# -- graphs ------------------------------------------------------------------------------


def ring(n: int) -> FloatArray:
    """The paper's ring: (n, n) adjacency, each follower linked to its left and right."""
    return ring_k(n, 1)


def ring_k(n: int, k: int) -> FloatArray:
    """Each follower linked to its k nearest on each side (k = 1: the ring)."""
    if n < 3 or k < 1:
        raise ValueError(f"ring-k needs n >= 3 and k >= 1, got n={n}, k={k}")
    i = np.arange(n)
    gap = np.abs(i[:, None] - i[None, :])
    ring_gap = np.minimum(gap, n - gap)
    return ((ring_gap >= 1) & (ring_gap <= k)).astype(float)


def complete(n: int) -> FloatArray:
    return 1.0 - np.eye(n)


def adjacency(graph: GraphLike) -> FloatArray:
    """The (n, n) 0/1 adjacency of any accepted graph form (symmetrised: links are two-way)."""
    if isinstance(graph, tuple) and len(graph) == 2 and callable(graph[1]):
        n, nb = int(graph[0]), graph[1]
        A = np.zeros((n, n))
        for i in range(1, n + 1):
            for j in nb(i):
                A[i - 1, int(j) - 1] = 1.0
    elif hasattr(graph, "neighbours") and hasattr(graph, "n"):
        return adjacency((graph.n, graph.neighbours))
    else:
        A = (np.asarray(graph, dtype=float) != 0).astype(float)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"adjacency must be square, got shape {A.shape}")
    np.fill_diagonal(A, 0.0)
    return np.maximum(A, A.T)


def hop_distances(graph: GraphLike) -> np.ndarray:
    """(n, n) shortest-path hops between followers (breadth first); -1 where unreachable."""
    A = adjacency(graph) != 0
    n = A.shape[0]
    out = np.full((n, n), -1, dtype=np.int64)
    for s in range(n):
        out[s, s] = 0
        frontier = np.zeros(n, dtype=bool)
        frontier[s] = True
        d = 0
        while frontier.any():
            d += 1
            reach = A[frontier].any(axis=0) & (out[s] < 0)
            out[s, reach] = d
            frontier = reach
    return out


def delays(hops: np.ndarray, rounds: int) -> np.ndarray:
    """Steps by which follower i (row) hears follower j's (column) observation: ceil(d/r) - 1,
    0 for itself; -1 where j cannot reach i."""
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    h = np.asarray(hops)
    out = np.maximum(0, -(-h // rounds) - 1)
    return np.where(h < 0, -1, out)


# -- the lag-augmented filter ------------------------------------------------------------


def _augmented(F1: FloatArray, Q1: FloatArray, lags: int) -> tuple[FloatArray, FloatArray]:
    """Per-axis shift system of X(t) = [x(t), ..., x(t - lags)]: X(t+1) = A X(t) + w."""
    m = F1.shape[0]
    size = m * (lags + 1)
    A = np.zeros((size, size))
    A[:m, :m] = F1
    for b in range(1, lags + 1):
        A[b * m:(b + 1) * m, (b - 1) * m:b * m] = np.eye(m)
    Qa = np.zeros((size, size))
    Qa[:m, :m] = Q1
    return A, Qa


def _steady_state(F1: FloatArray, Q1: FloatArray, info: FloatArray,
                  P0: FloatArray | None = None, steps: int | None = None) -> FloatArray:
    """Posterior covariance of x(t) (per axis, `order` x `order`) of the filter that, each
    step, observes the position of x(t - l) with information `info[l]` (1/m^2; 0: none).

    `steps` None: iterate the Riccati recursion to its fixed point. Else run exactly
    `steps` steps from prior `P0` on x(0) (the first observation at step 0; lags before
    0 unobserved), for the finite-horizon check against a direct computation."""
    info = np.asarray(info, dtype=float)
    lags = int(np.flatnonzero(info > 0).max()) if (info > 0).any() else 0
    info = info[:lags + 1]
    m = F1.shape[0]
    A, Qa = _augmented(F1, Q1, lags)
    size = A.shape[0]
    rows = [l for l in range(lags + 1) if info[l] > 0]
    H = np.zeros((len(rows), size))
    for r, l in enumerate(rows):
        H[r, l * m] = 1.0  # the position of block l
    Rinv = np.diag(info[rows])
    if steps is None:
        P = np.eye(size) * 1e4
        limit = MAX_ITERATIONS
    else:
        # x(0) ~ P0; x(-1), x(-2), ... follow the model backwards (never observed: their
        # distribution only matters through what is observed, which is from step 0 on)
        assert P0 is not None
        P = _prior_augmented(F1, Q1, P0, lags)
        limit = steps
    last = None
    for k in range(limit):
        if k > 0 or steps is None:
            P = A @ P @ A.T + Qa  # predict
        # update, information form on the observed rows: P = P - P H' (H P H' + R)^-1 H P
        if steps is not None:  # finite horizon: lags before step 0 are not observed yet
            active = [r for r, l in enumerate(rows) if k - l >= 0]
            Hk, Rk = H[active], np.diag(info[[rows[r] for r in active]])
        else:
            Hk, Rk = H, Rinv
        if len(Hk):
            S = Hk @ P @ Hk.T + np.linalg.inv(Rk)
            K = np.linalg.solve(S, Hk @ P).T
            P = P - K @ Hk @ P
            P = 0.5 * (P + P.T)
        if steps is None:
            head = P[:m, :m]
            if last is not None and np.max(np.abs(head - last)) <= TOLERANCE * np.max(
                    np.abs(head)):
                break
            last = head.copy()
    return P[:m, :m].copy()


def _prior_augmented(F1: FloatArray, Q1: FloatArray, P0: FloatArray, lags: int) -> FloatArray:
    """Covariance of [x(0), x(-1), ..., x(-lags)] to start the finite-horizon run: x(0) ~ P0;
    the earlier blocks are placeholders (independent, P0), never observed (an observation
    of block l at step k is z(k - l), which exists from k = l on), which the shift only
    moves further back: they never reach x(k)."""
    m = F1.shape[0]
    size = m * (lags + 1)
    P = np.zeros((size, size))
    P[:m, :m] = P0
    for b in range(1, lags + 1):
        P[b * m:(b + 1) * m, b * m:(b + 1) * m] = P0
    return P


# -- the bound ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Bound:
    """Steady-state position RMSE of the best fusion each follower can have, and of the
    centralized filter, for one graph, rounds per step, model and sensor noise."""

    rmse_m: FloatArray
    """(n,) per follower."""
    centralized_m: float
    rounds: int
    delays: np.ndarray
    """(n, n) steps by which follower i hears follower j (-1: never)."""

    @property
    def ratio(self) -> FloatArray:
        """(n,) each follower's bound / centralized."""
        return self.rmse_m / self.centralized_m

    @property
    def mean_m(self) -> float:
        return float(np.mean(self.rmse_m))

    @property
    def mean_ratio(self) -> float:
        """The fleet's mean RMSE over the centralized one (what montecarlo's ratio is)."""
        return self.mean_m / self.centralized_m


def delayed_information_bound(graph: GraphLike, rounds: int, model: MotionModel, dt_s: float,
                              var_m2: float | FloatArray) -> Bound:
    """Item 5's bound. `var_m2`: each observation's variance per axis (m^2): a number, (n,)
    per follower or (n, 2) per follower and axis (east, north)."""
    hops = hop_distances(graph)
    n = hops.shape[0]
    v = np.asarray(var_m2, dtype=float)
    var = np.broadcast_to(v[:, None] if v.ndim == 1 else v, (n, 2))  # (n, axes)
    if not np.all(var > 0):
        raise ValueError("observation variances must be > 0")
    lag = delays(hops, rounds)
    F1, Q1 = model.F1(dt_s), model.Q1(dt_s)
    cache: dict[tuple[float, ...], float] = {}

    def position_variance(info_by_lag: FloatArray) -> float:
        key = tuple(np.round(info_by_lag, 12))
        if key not in cache:
            cache[key] = float(_steady_state(F1, Q1, info_by_lag)[0, 0])
        return cache[key]

    def rmse(lags: np.ndarray) -> float:
        total = 0.0
        for axis in range(2):
            heard = lags >= 0
            info = np.bincount(lags[heard], weights=1.0 / var[heard, axis]).astype(float)
            total += position_variance(info)
        return float(np.sqrt(total))

    per = np.array([rmse(lag[i]) for i in range(n)])
    central = rmse(np.zeros(n, dtype=np.int64))
    return Bound(rmse_m=per, centralized_m=central, rounds=rounds, delays=lag)


def finite_horizon_variance(graph: GraphLike, rounds: int, model: MotionModel, dt_s: float,
                            var_m2: float, P0: FloatArray, steps: int, uav: int) -> float:
    """Per-axis position variance of follower `uav`'s (1-based) best estimate of x(steps-1),
    started from x(0) ~ P0 (per axis) with the first observations at step 0. The same
    recursion as the bound, run `steps` steps: what the tests compare with a direct
    computation."""
    lag = delays(hop_distances(graph), rounds)[uav - 1]
    heard = lag >= 0
    info = np.bincount(lag[heard], weights=np.full(int(heard.sum()), 1.0 / var_m2)).astype(
        float)
    return float(_steady_state(model.F1(dt_s), model.Q1(dt_s), info, P0, steps)[0, 0])


def scenario_bound(scenario: Any, graph: GraphLike | None = None,
                   rounds: int | None = None) -> Bound:
    """The bound for a scenario's model and sensor noise: on `graph` (default: the
    scenario's topology when it has one, else the ring) with `rounds` rounds per step
    (default: the fusion's rounds, its ICF iterations)."""
    n = scenario.n_uavs
    if graph is None:
        graph = _scenario_graph(scenario)
    if rounds is None:
        rounds = int(scenario.fusion.rounds)
    if rounds == 0:  # local fusion: nothing is exchanged, each follower has its own only
        graph, rounds = np.zeros((n, n)), 1
    sigma = scenario.sensor.sigma_m
    return delayed_information_bound(graph, rounds, scenario.model(), scenario.dt_s,
                                     np.full(n, sigma**2))


def _scenario_graph(scenario: Any) -> GraphLike:
    import importlib

    try:  # the topology collaborator, where the core has one
        topo = importlib.import_module("fleettrack.core.topology")
    except ImportError:
        return ring(scenario.n_uavs)
    return topo.topology_of(scenario)

