"""The simulated world of a scenario: target truth, observations, link decisions.

A `World` holds, for R runs, everything that is random or scheduled:
the target's truth, every follower's observation and whether it is delivered,
and whether each neighbour message of each fusion stage gets through. The
Monte Carlo engines and the live simulator consume the same arrays, so a live
run with seed S and run index r flies exactly Monte Carlo run r of seed S.

Each run draws from its own generator (SeedSequence(seed).spawn), so run r is
the same whether generated alone or among 200.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fleettrack.core import models
from fleettrack.core.radio import gilbert_elliott
from fleettrack.core.topology import formation_layout, in_force
from fleettrack.core.types import FaultKind, FloatArray
from fleettrack.scenario.spec import FaultSpec, Scenario

BoolArray = np.ndarray

RADIO_STREAM = 0x7AD10
"""The spawn key that sets a run's radio loss apart from its other draws."""
DETECTOR_STREAM = 0xBEA21
"""The spawn key of a bearing sensor's noise draws, apart from the run's other draws."""


@dataclass(frozen=True, slots=True)
class FaultLabel:
    """A fault as the scoring sees it: who should flag what, from when to when."""

    index: int
    type: str
    kind: FaultKind
    uavs: tuple[int, ...]
    onset_s: float
    end_s: float
    direction: str = "both"

    def reporters(self, n: int) -> tuple[tuple[int, int], ...]:
        """(reporter, peer) pairs expected to flag this fault; peer 0 when none."""
        if self.kind is FaultKind.CN and self.type == "cn":
            a, b = self.uavs
            pairs = [(b, a)] if self.direction == "forward" else [(a, b), (b, a)]
            return tuple(pairs)
        return tuple((u, 0) for u in self.uavs)


@dataclass(frozen=True)
class World:
    scenario: Scenario
    t_s: FloatArray  # (K,) step times, k*dt for k = 1..K
    truth: FloatArray  # (R, K, n_state)
    z: FloatArray  # (R, K, N, 2) observations as the sensor reports them
    var_m2: FloatArray  # (N, 2) the variance each sensor reports
    delivered: BoolArray  # (R, K, N)
    link_ok: BoolArray  # (R, K, S, N, D): stage s message from neighbour slot d (on the ring
    # d = 0 left, 1 right; in general the place in `scenario.graph.neighbours(i)`)
    labels: tuple[FaultLabel, ...]
    # a range topology: the followers' positions (K, N, 2), east/north metres, every run
    # alike (the batch engine's followers hold their formation slots around the moving
    # target, a rigid shape: the distances between them, hence the graph, do not depend
    # on the run's target path), and the graph in force per step as a slot mask
    # (K, D, N) (`topology.in_force`; link_ok is already masked with it). None otherwise.
    positions: FloatArray | None = None
    in_range: BoolArray | None = None
    # a bearing sensor (`[sensor] kind = "bearing"`): the standard normal draws of each
    # detection's noise (R, K, N, 2: bearing, range). Where the vehicle is, hence what it
    # detects, depends on its own estimate: the per-follower reference closes that loop
    # (`scenario.detector`); `z` is then unused. None for a position sensor.
    detector_noise: FloatArray | None = None

    @property
    def runs(self) -> int:
        return self.truth.shape[0]

    @property
    def steps(self) -> int:
        return self.t_s.shape[0]


def fault_labels(scenario: Scenario) -> tuple[FaultLabel, ...]:
    """The scheduled faults, then the observation schedule's gaps (every follower's LOC)."""
    end = scenario.duration_s
    labels = [
        FaultLabel(i, f.type, f.kind, f.uavs, f.start_s, min(f.end_s, end + scenario.dt_s),
                   f.direction)
        for i, f in enumerate(scenario.faults)
    ]
    everyone = tuple(range(1, scenario.n_uavs + 1))
    for a, b in scenario.sensor.gaps_s:
        if a < end:
            labels.append(FaultLabel(len(labels), "gap", FaultKind.LOC, everyone, a,
                                     min(b, end + scenario.dt_s)))
    return tuple(labels)


def follower_positions(scenario: Scenario, K: int) -> FloatArray:
    """(K, N, 2) where the batch engine's followers are: their formation slots around the
    target, relative to it (the target's own motion moves them all alike and changes no
    distance between them)."""
    layout = formation_layout(scenario.n_uavs, scenario.radius_m)
    return np.broadcast_to(layout, (K, *layout.shape))


def graphs_in_force(scenario: Scenario, positions: FloatArray) -> BoolArray:
    """(K, D, N) slot mask of the graph in force at each step's positions (K, N, 2): the
    graph is recomputed from the positions wherever they changed since the step before."""
    slots = scenario.graph
    K = positions.shape[0]
    out = np.empty((K, slots.degree(), scenario.n_uavs), dtype=bool)
    for k in range(K):
        if k and np.array_equal(positions[k], positions[k - 1]):
            out[k] = out[k - 1]
        else:
            out[k] = slots.slot_mask(in_force(slots, positions[k]))
    return out


def generate(scenario: Scenario, runs: int, seed: int, first_run: int = 0,
             truth: FloatArray | None = None, positions: FloatArray | None = None) -> World:
    """Draw `runs` runs (indices first_run.. of seed `seed`). `truth` overrides the target path;
    `positions` ((K, N, 2), a range topology only) the followers' formation slots."""
    model = scenario.model()
    if isinstance(model, models.AdaptiveCV):
        model = model.truth()  # the filter's model has no one PSD: the truth's is q_a
    K, N, dt = scenario.steps, scenario.n_uavs, scenario.dt_s
    stages = scenario.fusion.rounds + 1
    t: FloatArray = dt * np.arange(1, K + 1, dtype=np.float64)
    order = model.order
    F1, Q1, u1 = model.F1(dt), model.Q1(dt), model.u1(dt)
    x0, P0 = scenario.prior()
    sigma = scenario.sensor.sigma_m
    children = np.random.SeedSequence(seed).spawn(first_run + runs)[first_run:]
    rngs = [np.random.default_rng(c) for c in children]

    n_state = 2 * order
    path = scenario.target.manoeuvre
    if truth is None and path is not None:
        truth = path.truth(scenario.target.position_m, dt, K, order)
    if truth is None:
        L0 = np.linalg.cholesky(P0)
        LQ = np.linalg.cholesky(Q1 + 1e-300 * np.eye(order)) if np.any(Q1) else np.zeros_like(Q1)
        init = np.stack([x0 + L0 @ r.standard_normal(n_state) for r in rngs])
        w = np.stack([r.standard_normal((K, 2, order)) for r in rngs]) @ LQ.T  # (R,K,2,order)
        # per-axis state (R, 2, order); full state is derivative-major
        s = init.reshape(runs, order, 2).transpose(0, 2, 1).copy()
        out = np.empty((runs, K, 2, order))
        for k in range(K):
            s = s @ F1.T + u1 + w[:, k]
            out[:, k] = s
        truth_arr = out.transpose(0, 1, 3, 2).reshape(runs, K, n_state)
    else:
        truth_arr = np.broadcast_to(truth, (runs, K, truth.shape[-1])).copy()
        for r in rngs:  # keep the draws below aligned with the model-truth case
            r.standard_normal(n_state)
            r.standard_normal((K, 2, order))

    pos = truth_arr[:, :, None, :2]  # (R,K,1,2)
    z = np.empty((runs, K, N, 2))
    for i, r in enumerate(rngs):  # each run's noise drawn straight into place
        r.standard_normal(out=z[i])
    z *= sigma
    z += pos
    delivered = np.ones((runs, K, N), dtype=bool)
    delivered &= scenario.sensor.schedule(t, dt)[None, :, None]
    D = scenario.graph.degree()
    link_ok = np.ones((runs, K, stages, N, D), dtype=bool)
    in_range = None
    if scenario.topology.dynamic:
        positions = (follower_positions(scenario, K) if positions is None
                     else np.asarray(positions, dtype=np.float64))
        if positions.shape != (K, N, 2):
            raise ValueError(f"positions must be (steps, uavs, 2) = ({K}, {N}, 2), "
                             f"got {positions.shape}")
        in_range = graphs_in_force(scenario, positions)
        link_ok &= in_range[None, :, None, :, :].transpose(0, 1, 2, 4, 3)
    elif positions is not None:
        raise ValueError(f"positions set the graph of a range topology only "
                         f"(this one is {scenario.topology.describe()})")
    if scenario.links.loss_p > 0:
        draws = np.stack([r.random((K, stages, N, D)) for r in rngs])
        link_ok &= draws >= scenario.links.loss_p

    radio = scenario.radio
    if radio is not None and radio.bursty:
        # each run's own stream, apart from its other draws (which stay as without a radio)
        for i, c in enumerate(children):
            ge = np.random.default_rng(np.random.SeedSequence(
                c.entropy, spawn_key=(*c.spawn_key, RADIO_STREAM)))
            lost = gilbert_elliott(radio, ge, K * stages, (N, D))
            link_ok[i] &= ~lost.reshape(K, stages, N, D)

    for fault in scenario.faults:
        _apply_fault(fault, scenario, t, rngs, z, delivered, link_ok, sigma)

    noise = None
    if scenario.sensor.relative:
        noise = np.stack([np.random.default_rng(np.random.SeedSequence(
            c.entropy, spawn_key=(*c.spawn_key, DETECTOR_STREAM))).standard_normal((K, N, 2))
            for c in children])
    var = np.full((N, 2), sigma**2)
    return World(scenario, t, truth_arr, z, var, delivered, link_ok, fault_labels(scenario),
                 positions, in_range, noise)


def _apply_fault(fault: FaultSpec, scenario: Scenario, t: FloatArray, rngs: list,
                 z: FloatArray, delivered: BoolArray, link_ok: BoolArray, sigma: float) -> None:
    active = (t >= fault.start_s - 1e-9) & (t < fault.end_s - 1e-9)  # (K,)
    cols = [u - 1 for u in fault.uavs]
    K = z.shape[1]
    kind = fault.type
    if kind == "loc":
        for c in cols:
            delivered[:, active, c] = False
    elif kind == "intermittent":
        if fault.burst:
            lost = np.stack([_gilbert(r, K, len(cols), fault.p_enter, fault.p_exit) for r in rngs])
        else:
            lost = np.stack([r.random((K, len(cols))) < fault.p for r in rngs])
        lost &= active[None, :, None]
        delivered[:, :, cols] &= ~lost
    elif kind == "cn":
        a, b = fault.uavs
        directed = [(a, b)] if fault.direction == "forward" else [(a, b), (b, a)]
        for src, dst in directed:
            side = scenario.graph.neighbours(dst).index(src)
            link_ok[:, active, :, dst - 1, side] = False
    elif kind == "link_loss":
        S = link_ok.shape[2]
        D = link_ok.shape[-1]
        lost = np.stack([r.random((K, S, len(cols), D)) < fault.p for r in rngs])
        lost &= active[None, :, None, None, None]
        link_ok[:, :, :, cols, :] &= ~lost
    elif kind == "bias":
        for c in cols:
            z[:, active, c, 0] += fault.x_m
            z[:, active, c, 1] += fault.y_m
    elif kind == "drift":
        grow = np.where(active, t - fault.start_s, 0.0)
        for c in cols:
            z[:, :, c, 0] += fault.x_m * grow
            z[:, :, c, 1] += fault.y_m * grow
    elif kind == "stuck":
        idx = np.flatnonzero(active)
        if idx.size:
            for c in cols:
                z[:, idx, c, :] = z[:, idx[0], c, :][:, None, :]
    elif kind == "noise":
        extra = np.stack([r.standard_normal((K, len(cols), 2)) for r in rngs])
        extra *= sigma * np.sqrt(fault.factor - 1.0) * active[None, :, None, None]
        z[:, :, cols, :] += extra
    elif kind == "spike":
        hit = np.stack([r.random((K, len(cols))) < fault.p for r in rngs]) & active[None, :, None]
        z[:, :, cols, 0] += fault.x_m * hit
        z[:, :, cols, 1] += fault.y_m * hit
    else:  # pragma: no cover - the scenario parser admits only the types above
        raise ValueError(f"unknown fault type {kind}")


def _gilbert(rng: np.random.Generator, K: int, n: int, p_enter: float, p_exit: float
             ) -> BoolArray:
    """Gilbert-Elliott bursts: a two-state chain per follower; the bad state loses everything."""
    u = rng.random((K, n))
    bad = np.zeros(n, dtype=bool)
    out = np.empty((K, n), dtype=bool)
    for k in range(K):
        bad = np.where(bad, u[k] >= p_exit, u[k] < p_enter)
        out[k] = bad
    return out
