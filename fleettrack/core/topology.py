"""Who talks to whom: the communication graph, a collaborator of the core. Pure.

A `Topology` answers three questions for a fleet of n followers (ids 1..n):
`neighbours(uav)` (in a fixed order: a neighbour's place in it is its *slot*,
the index the link arrays of the World and the batch engine use), `edges()`
(the undirected links) and `weights()` (the consensus weights). The kind is
chosen in the scenario, `[fleet] topology = "ring" | "ring-k" | "range" |
"complete"` (with `k` for ring-k, `range_m` for range), from the one registry
`TOPOLOGIES`; `topology_of` builds it from a scenario or a follower config.

Kinds:
  - `ring`: the paper's and the default; neighbours (left, right).
  - `ring-k`: each follower linked to its k nearest on each side; neighbours
    ordered by ring distance, left before right (k = 1 is the ring).
  - `range`: followers within `range_m` metres of each other, from their positions
    (`links_in_range`). The graph a scenario names (its *slot graph*: the slots of
    the link arrays, the edges a CN fault may cut) is the range graph of the
    formation the followers fly, slot i of n on the circle of `radius_m` (a rigid
    shape that moves with the target, so this is also the graph of every step while
    they hold it). As they move, `in_force(slots, positions)` gives the step's graph:
    the slot graph's links still within range. Neighbours are ordered as ring-k's
    (ring distance, left before right). A pair that comes within range without a
    slot link is refused (`OutOfSlots`): the slot graph must hold every link a run
    can have; the live simulator's hub ignores such pairs and counts them
    (`split_in_range`), as its autopilots take off and fly from elsewhere.
  - `complete`: everyone linked to everyone, ordered the same way.

Consensus weights are Metropolis-Hastings: w_ij = 1 / (1 + max(d_i, d_j)) on an
edge, w_ii = 1 - sum_j w_ij. Why this rule: the weight matrix is symmetric and
doubly stochastic for any undirected graph, with w_ii >= 1 / (1 + d_i) > 0
(each of the d_i off-diagonal weights is at most 1 / (1 + d_i)), so average
consensus keeps the fleet's sum and converges to the plain average on every
connected graph. Each edge's weight needs only the degrees of its two ends,
which the followers know; no global bound on the degree is needed, unlike a
fixed epsilon (1 / (max degree + 1) would slow every sparse part of the graph). On a ring
every degree is 2 and every w_ij = 1/3, the paper's fixed rate, so the paper's
figures do not move. A missing message (a lost link) leaves its weight with
the receiver (a += w_ij (a_j - a) over the neighbours heard). On a graph that
changes (range), the weights are those of the step's graph, from its degrees.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Protocol

import numpy as np

from fleettrack.core.formation import Formation
from fleettrack.core.types import FloatArray


@dataclass(frozen=True, slots=True)
class TopologySpec:
    """The graph as a scenario names it: `kind` from `TOPOLOGIES`, `k` for ring-k,
    `range_m` (metres) for range."""

    kind: str = "ring"
    k: int = 1
    range_m: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in TOPOLOGIES:
            raise ValueError(f"topology must be one of {', '.join(TOPOLOGIES)}, "
                             f"got {self.kind!r}")
        if self.k < 1:
            raise ValueError(f"topology k must be >= 1, got {self.k}")
        if self.kind == "range" and not self.range_m > 0:
            raise ValueError(f"topology range needs range_m > 0 (metres), got {self.range_m}")

    @property
    def dynamic(self) -> bool:
        """The graph in force follows the followers' positions (`in_force`)."""
        return self.kind == "range"

    def describe(self) -> str:
        if self.kind == "ring-k":
            return f"ring-k (k = {self.k})"
        if self.kind == "range":
            return f"range ({self.range_m:g} m)"
        return self.kind


class Topology(Protocol):
    """The communication graph of n followers (ids 1..n)."""

    n: int
    spec: TopologySpec

    def neighbours(self, uav: int) -> tuple[int, ...]:
        """The followers `uav` exchanges messages with, in slot order."""
        ...

    def edges(self) -> frozenset[tuple[int, int]]:
        """Undirected links as (a, b) with a < b."""
        ...

    def weights(self) -> FloatArray:
        """(n, n) consensus weights (row i, column j: w_ij for ids i+1, j+1)."""
        ...

    def degree(self) -> int:
        """The largest number of neighbours of any follower (the slots per follower)."""
        ...


def mh_weight(d_i: int, d_j: int) -> float:
    """The Metropolis-Hastings weight of a link between followers of degrees d_i, d_j."""
    return 1.0 / (1.0 + max(d_i, d_j))


class Graph:
    """A fixed graph from its neighbour lists; the kinds below only build the lists."""

    def __init__(self, spec: TopologySpec, lists: tuple[tuple[int, ...], ...]):
        self.spec = spec
        self.n = len(lists)
        self._lists = lists
        self._edges = frozenset((min(i, j), max(i, j))
                                for i, nb in enumerate(lists, start=1) for j in nb)
        for a, b in self._edges:
            if a not in lists[b - 1] or b not in lists[a - 1]:
                raise ValueError(f"{spec.describe()}: link {a}-{b} is one-sided")
        deg = [len(nb) for nb in lists]
        W = np.zeros((self.n, self.n))
        for a, b in self._edges:
            W[a - 1, b - 1] = W[b - 1, a - 1] = mh_weight(deg[a - 1], deg[b - 1])
        W[np.diag_indices(self.n)] = 1.0 - W.sum(axis=1)
        W.setflags(write=False)
        self._W = W

    def neighbours(self, uav: int) -> tuple[int, ...]:
        if not 1 <= uav <= self.n:
            raise ValueError(f"uav must be 1..{self.n}, got {uav}")
        return self._lists[uav - 1]

    def edges(self) -> frozenset[tuple[int, int]]:
        return self._edges

    def weights(self) -> FloatArray:
        return self._W

    def degree(self) -> int:
        return max(len(nb) for nb in self._lists)

    def neighbour_weights(self, uav: int) -> tuple[float, ...]:
        """w_uav,j for j in `neighbours(uav)`, slot order."""
        return tuple(float(self._W[uav - 1, j - 1]) for j in self._lists[uav - 1])

    def uniform_weight(self, uav: int) -> float | None:
        """The one weight all of `uav`'s links carry, or None when they differ."""
        w = set(self.neighbour_weights(uav))
        return w.pop() if len(w) == 1 else None

    def hops(self) -> np.ndarray:
        """(n, n) shortest-path hop counts (breadth first; -1 where unreachable)."""
        out = np.full((self.n, self.n), -1, dtype=np.int64)
        for s in range(1, self.n + 1):
            out[s - 1, s - 1] = 0
            frontier = [s]
            d = 0
            while frontier:
                d += 1
                nxt = []
                for u in frontier:
                    for v in self._lists[u - 1]:
                        if out[s - 1, v - 1] < 0:
                            out[s - 1, v - 1] = d
                            nxt.append(v)
                frontier = nxt
        return out

    def adjacency(self) -> np.ndarray:
        """(n, n) bool: linked."""
        adj = np.zeros((self.n, self.n), dtype=bool)
        for a, b in self._edges:
            adj[a - 1, b - 1] = adj[b - 1, a - 1] = True
        return adj

    def slot_mask(self, sub: Graph) -> np.ndarray:
        """(degree, n) bool: slot s of follower i (this graph's) is a link of `sub`."""
        D = self.degree()
        out = np.zeros((D, self.n), dtype=bool)
        for i, nb in enumerate(self._lists, start=1):
            keep = sub.neighbours(i)
            for s, j in enumerate(nb):
                out[s, i - 1] = j in keep
        return out

    def __repr__(self) -> str:
        return f"Graph({self.spec.describe()}, n={self.n})"


def _by_ring_distance(uav: int, n: int, reach: int) -> tuple[int, ...]:
    """Followers within `reach` steps of `uav` around the ring: nearest first, left before
    right, each once (left and right meet on small rings)."""
    out: list[int] = []
    for h in range(1, reach + 1):
        for j in ((uav - 1 - h) % n + 1, (uav - 1 + h) % n + 1):
            if j != uav and j not in out:
                out.append(j)
    return tuple(out)


def ring(spec: TopologySpec, n: int) -> Graph:
    if n < 3:
        raise ValueError(f"a ring needs n >= 3 followers, got {n}")
    return Graph(spec, tuple(ring_neighbours(i, n) for i in range(1, n + 1)))


def ring_k(spec: TopologySpec, n: int) -> Graph:
    if n < 3:
        raise ValueError(f"a ring needs n >= 3 followers, got {n}")
    if 2 * spec.k >= n:
        raise ValueError(f"ring-k with k = {spec.k} needs more than 2k = {2 * spec.k} "
                         f"followers (got {n}): lower k, or use topology \"complete\"")
    return Graph(spec, tuple(_by_ring_distance(i, n, spec.k) for i in range(1, n + 1)))


def complete(spec: TopologySpec, n: int) -> Graph:
    if n < 2:
        raise ValueError(f"a complete graph needs n >= 2 followers, got {n}")
    return Graph(spec, tuple(_by_ring_distance(i, n, n // 2) for i in range(1, n + 1)))


def links_in_range(positions: FloatArray, range_m: float) -> np.ndarray:
    """(..., n, n) bool: followers i != j within `range_m` metres, from positions
    (..., n, 2) (east, north, metres)."""
    p = np.asarray(positions, dtype=np.float64)
    d = p[..., :, None, :] - p[..., None, :, :]
    near: np.ndarray = np.einsum("...ijk,...ijk->...ij", d, d) <= range_m * range_m
    n = p.shape[-2]
    near[..., np.arange(n), np.arange(n)] = False
    return near


def _lists_of(adj: np.ndarray) -> tuple[tuple[int, ...], ...]:
    """Neighbour lists of an adjacency, each in ring-k's order (ring distance, left
    before right)."""
    n = adj.shape[0]
    return tuple(tuple(j for j in _by_ring_distance(i, n, n // 2) if adj[i - 1, j - 1])
                 for i in range(1, n + 1))


def formation_layout(n: int, radius_m: float) -> FloatArray:
    """(n, 2) the followers' formation slots around the target (the target at 0, 0)."""
    f = Formation(n, radius_m)
    return np.array([f.slot_offset(i) for i in range(1, n + 1)])


def range_graph(spec: TopologySpec, n: int, positions: FloatArray | None = None) -> Graph:
    """Links within `spec.range_m` at `positions` ((n, 2); required)."""
    if positions is None:
        raise ValueError("topology range needs the followers' positions")
    p = np.asarray(positions, dtype=np.float64)
    if p.shape != (n, 2):
        raise ValueError(f"topology range: positions must be ({n}, 2), got {p.shape}")
    return Graph(spec, _lists_of(links_in_range(p, spec.range_m)))


class OutOfSlots(ValueError):
    """Two followers came within range without a link in the slot graph."""


def split_in_range(slots: Graph, positions: FloatArray
                   ) -> tuple[Graph, tuple[tuple[int, int], ...]]:
    """The graph in force at `positions` ((n, 2)): the links of `slots` (a range graph)
    between followers still within range; and the pairs (a, b), a < b, within range
    that `slots` does not link (what `in_force` refuses, and the live hub ignores)."""
    near = links_in_range(positions, slots.spec.range_m)
    adj = slots.adjacency()
    extra = np.argwhere(np.triu(near & ~adj))
    pairs = tuple((int(a) + 1, int(b) + 1) for a, b in extra)
    return Graph(slots.spec, _lists_of(near & adj)), pairs


def in_force(slots: Graph, positions: FloatArray) -> Graph:
    """The graph in force at `positions` ((n, 2)): the links of `slots` (a range graph)
    between followers still within range. Raises OutOfSlots when a pair within range
    has no slot link (the slot graph must hold every link a run can have)."""
    graph, extra = split_in_range(slots, positions)
    if extra:
        a, b = extra[0]
        raise OutOfSlots(f"followers {a} and {b} come within {slots.spec.range_m:g} m but are "
                         f"not linked on the formation ({slots.spec.describe()}): the slot "
                         f"graph must hold every link a run can have")
    return graph


def _fixed(make: Callable[[TopologySpec, int], Graph]
           ) -> Callable[[TopologySpec, int, FloatArray | None], Graph]:
    def build_fixed(spec: TopologySpec, n: int, positions: FloatArray | None = None) -> Graph:
        return make(spec, n)
    return build_fixed


TOPOLOGIES: dict[str, Callable[[TopologySpec, int, FloatArray | None], Graph]] = {
    "ring": _fixed(ring),
    "ring-k": _fixed(ring_k),
    "range": range_graph,
    "complete": _fixed(complete),
}
"""Every graph kind by its scenario name (`[fleet] topology`): spec, n, positions (n, 2)
or None -> the graph (only range reads the positions)."""


def ring_neighbours(uav: int, n: int) -> tuple[int, int]:
    """Left and right neighbours of `uav` (1-based) on a ring of n."""
    return (uav - 2) % n + 1, uav % n + 1


@lru_cache(maxsize=64)
def build(spec: TopologySpec, n: int, radius_m: float = 0.0) -> Graph:
    """The graph of `spec` over n followers (cached: graphs are immutable); a range graph
    is that of the formation on the circle of `radius_m`."""
    layout = formation_layout(n, radius_m) if spec.dynamic else None
    return TOPOLOGIES[spec.kind](spec, n, layout)


def topology_of(holder: Any) -> Graph:
    """The graph for a Scenario (`topology`, `n_uavs`, `radius_m`) or a FollowerConfig
    (`topology`, `n`, `radius_m`): on a range topology, the slot graph."""
    spec = getattr(holder, "topology", None) or TopologySpec()
    n = getattr(holder, "n_uavs", None)
    if n is None:
        n = holder.n
    radius = float(getattr(holder, "radius_m", 0.0)) if spec.dynamic else 0.0
    return build(spec, int(n), radius)
