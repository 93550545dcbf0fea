"""The communication graph as a collaborator: kinds, weights, and the parts that act per edge."""

from __future__ import annotations

import numpy as np
import pytest

from fleettrack.core import fusion
from fleettrack.core.link import Deliver, Drop, LinkEmulator, LiveFaults
from fleettrack.core.topology import TOPOLOGIES, TopologySpec, build, ring_neighbours
from fleettrack.core.types import FINAL_STAGE
from fleettrack.sim.faultbook import FaultBook
from fleettrack.telemetry.topics import FaultCommand

GRAPHS = [TopologySpec("ring"), TopologySpec("ring-k", 1), TopologySpec("ring-k", 2),
          TopologySpec("ring-k", 3), TopologySpec("complete")]


@pytest.mark.parametrize("n", [3, 7, 8, 16])
@pytest.mark.parametrize("spec", GRAPHS, ids=lambda s: s.describe())
def test_metropolis_hastings_weights_are_doubly_stochastic(spec: TopologySpec, n: int) -> None:
    if spec.kind == "ring-k" and 2 * spec.k >= n:
        with pytest.raises(ValueError, match="more than 2k"):
            build(spec, n)
        return
    g = build(spec, n)
    W = g.weights()
    assert np.allclose(W, W.T) and np.allclose(W.sum(axis=1), 1.0)
    assert (W >= 0).all() and (np.diag(W) > 0).all()
    for i in range(1, n + 1):
        nb = g.neighbours(i)
        assert len(set(nb)) == len(nb) and i not in nb
        for j in range(1, n + 1):
            linked = (min(i, j), max(i, j)) in g.edges()
            assert (j in nb) == linked
            if linked:
                assert W[i - 1, j - 1] == 1.0 / (1.0 + max(len(nb), len(g.neighbours(j))))
            elif i != j:
                assert W[i - 1, j - 1] == 0.0
    # consensus with W converges to the plain average on these connected graphs
    a = np.arange(n, dtype=float)
    for _ in range(2000):
        a = W @ a
    assert np.allclose(a, (n - 1) / 2.0)


def test_ring_is_the_papers_and_ring_k_and_complete_grow_it() -> None:
    ring = build(TopologySpec(), 8)
    assert [ring.neighbours(i) for i in (1, 4, 8)] == [(8, 2), (3, 5), (7, 1)]
    assert all(ring.neighbours(i) == ring_neighbours(i, 8) for i in range(1, 9))
    assert ring.uniform_weight(3) == 1.0 / 3.0  # MH on the ring: the paper's fixed rate
    assert len(ring.edges()) == 8
    k2 = build(TopologySpec("ring-k", 2), 8)
    assert k2.neighbours(1) == (8, 2, 7, 3) and k2.uniform_weight(1) == 0.2
    assert len(k2.edges()) == 16 and k2.degree() == 4
    full = build(TopologySpec("complete"), 6)
    assert full.neighbours(1) == (6, 2, 5, 3, 4) and len(full.edges()) == 15
    assert full.uniform_weight(2) == 1.0 / 6.0
    assert int(ring.hops().max()) == 4 and int(k2.hops().max()) == 2
    assert int(full.hops().max()) == 1
    assert set(TOPOLOGIES) == {"ring", "ring-k", "range", "complete"}


def test_weighted_consensus_is_the_uniform_one_when_weights_agree() -> None:
    rng = np.random.default_rng(3)
    own = tuple(rng.standard_normal(14).tolist())
    nbs = [tuple(rng.standard_normal(14).tolist()) for _ in range(4)]
    a = fusion.consensus_packed(own, nbs, 0.2)
    b = fusion.consensus_weighted(own, nbs, [0.2] * 4)
    np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
    c = fusion.consensus_weighted(own, nbs[:2], [0.1, 0.3])
    expect = np.array(own) + 0.1 * (np.array(nbs[0]) - own) + 0.3 * (np.array(nbs[1]) - own)
    np.testing.assert_allclose(c, expect, rtol=1e-13, atol=1e-13)


def test_link_emulator_acts_per_edge_of_ring_k() -> None:
    rng = np.random.default_rng(8)
    n, rounds, steps = 9, 2, 20
    g = build(TopologySpec("ring-k", 2), n)
    link_ok = rng.random((steps, rounds + 1, n, g.degree())) < 0.7
    live = LiveFaults()
    link = LinkEmulator(link_ok, n, rounds, live=live, graph=g)
    for step in range(steps):
        for dst in range(1, n + 1):
            for side, src in enumerate(g.neighbours(dst)):
                for stage in (0, 1, FINAL_STAGE):
                    s = rounds if stage == FINAL_STAGE else stage
                    want = Deliver(0.0) if link_ok[step, s, dst - 1, side] else Drop("loss")
                    assert link.decide(src, dst, stage, step) == want
    assert link.decide(1, 4, 0, 0) == Drop("cn")  # three hops round: no link in ring-k 2
    live.cut.add((1, 3))  # two hops round: a link of ring-k 2, cut one way
    assert link.decide(1, 3, 0, 0) == Drop("cn")
    assert link.decide(3, 1, 0, 0) != Drop("cn")


def test_live_cn_faults_cut_edges_of_the_graph_in_force() -> None:
    g = build(TopologySpec("ring-k", 2), 8)
    book = FaultBook(8, first_index=0, graph=g)
    assert book.apply(FaultCommand("inject", "cn", uav=1, peer=3), 5.0, 5.1).ok
    assert book.live.cut == {(1, 3), (3, 1)}
    out = book.apply(FaultCommand("inject", "cn", uav=1, peer=5), 5.0, 5.1)
    assert not out.ok and "not linked in the ring-k (k = 2) topology" in out.reason
    ring_book = FaultBook(8, first_index=0)
    out = ring_book.apply(FaultCommand("inject", "cn", uav=1, peer=3), 5.0, 5.1)
    assert not out.ok and "ring topology" in out.reason
