"""The link emulator's decisions, and the sensor's: pure functions of the world and time.

The simulator shell asks `decide_link` whether a neighbour message gets
through and after what delay, and `decide_observation` what follower i
observes at step k. Scheduled faults come from the precomputed `World`
(identical to the Monte Carlo run of the same seed); live faults, injected
while the fleet flies, come from `LiveFaults`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fleettrack.core.topology import Graph, TopologySpec, build
from fleettrack.core.types import FINAL_STAGE


@dataclass(frozen=True, slots=True)
class Deliver:
    delay_s: float


@dataclass(frozen=True, slots=True)
class Drop:
    reason: str  # "cn", "loss", "loc", "late"


@dataclass
class LiveFaults:
    """Faults switched on and off while the fleet flies (fault commands)."""

    loc: set[int] = field(default_factory=set)
    cut: set[tuple[int, int]] = field(default_factory=set)  # directed (src, dst)
    bias_m: dict[int, tuple[float, float]] = field(default_factory=dict)

    def active(self) -> bool:
        return bool(self.loc or self.cut or self.bias_m)


def step_index(t_s: float, dt_s: float) -> int:
    """0-based index k of the step at t_s = (k + 1) dt."""
    return int(round(t_s / dt_s)) - 1


class LinkEmulator:
    """Decides each follower-to-follower message: through (with a delay) or dropped."""

    def __init__(self, link_ok: np.ndarray, n: int, rounds: int, latency_s: float = 0.0,
                 jitter_s: float = 0.0, seed: int = 0, live: LiveFaults | None = None,
                 graph: Graph | None = None):
        self.n = n
        self.graph = graph if graph is not None else build(TopologySpec(), n)
        self.rounds = rounds
        self.latency_s = latency_s
        self.jitter_s = jitter_s
        self.live = live if live is not None else LiveFaults()
        self._rng = np.random.default_rng(seed)
        # link_ok: (K steps, S stages, N followers, D slots) for one run, flattened; a
        # (src, dst) link of the graph -> its place in one stage's block (slot: src's place
        # among dst's neighbours)
        # (a byte per decision: a lookup per message without numpy's indexing)
        steps, stages, followers, sides = link_ok.shape
        self._stride = (stages * followers * sides, followers * sides)
        self._ok = np.ascontiguousarray(link_ok, dtype=np.bool_).tobytes()
        self._steps = steps
        self._link = {(j, i): (i - 1) * sides + side for i in range(1, n + 1)
                      for side, j in enumerate(self.graph.neighbours(i))}
        self._now = Deliver(latency_s)
        self._cn = Drop("cn")
        self._loss = Drop("loss")

    def decide(self, src: int, dst: int, stage: int, step: int) -> Deliver | Drop:
        link = self._link.get((src, dst))
        if link is None or (src, dst) in self.live.cut:
            return self._cn
        if 0 <= step < self._steps:
            s = self.rounds if stage == FINAL_STAGE else min(stage, self.rounds)
            per_step, per_stage = self._stride
            if not self._ok[step * per_step + s * per_stage + link]:
                return self._loss
        if self.jitter_s > 0:
            return Deliver(self.latency_s + float(self._rng.uniform(0.0, self.jitter_s)))
        return self._now


def decide_observation(delivered: bool, z_m: tuple[float, float], uav: int,
                       live: LiveFaults) -> tuple[float, float] | None:
    """What follower `uav` observes this step, or None when nothing reaches it."""
    if not delivered or uav in live.loc:
        return None
    bias = live.bias_m.get(uav)
    if bias is not None:
        return z_m[0] + bias[0], z_m[1] + bias[1]
    return z_m
