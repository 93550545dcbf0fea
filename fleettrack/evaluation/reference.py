"""The per-follower core run over a World: N `Follower` objects, messages by hand.

This is the oracle the vectorized engine is checked against, and the
plainest statement of how a step runs: every follower begins the step, then
each fusion round delivers the stage's messages the link decisions let
through, then the final estimates go to the neighbours. With a radio (`[radio]`), a
message goes out only if its sender's queue passes it in time, its size the codec's
frames. On a range topology each
follower is told the step's graph, computed here from the positions
(`topology.in_force`), independently of the World's slot mask.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from fleettrack.core.encoding import through
from fleettrack.core.follower import Follower
from fleettrack.core.radio import OK, RadioQueues
from fleettrack.core.topology import formation_layout, in_force
from fleettrack.core.types import (
    Contribution,
    Detection,
    Estimate,
    FloatArray,
    Observation,
    Verdict,
)
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import encoding as packed_estimate
from fleettrack.mavlink import ids
from fleettrack.scenario import Scenario
from fleettrack.scenario.detector import detect, heading_to
from fleettrack.scenario.world import World


@dataclass(frozen=True)
class RunResult:
    x: FloatArray  # (K, N, n_state) published estimates
    P: FloatArray  # (K, N, n_state, n_state)
    verdicts: tuple[Verdict, ...]
    used: np.ndarray  # (K, N) observation fused


def final_flags(f: Follower) -> int:
    """A final's FLEET_ESTIMATE flags as a companion sets them (its fault flags)."""
    flags = mc.EstimateFlags.NONE
    if f.isolated:
        flags |= mc.EstimateFlags.OBSERVATION_ISOLATED
    if f.loc.active:
        flags |= mc.EstimateFlags.LOC_ACTIVE
    if any(det.active for det in f.cn.values()):
        flags |= mc.EstimateFlags.CN_ACTIVE
    return int(flags)


class _Radio:
    """The scenario's radio (`core.radio`), offered each stage's messages as the codec
    puts them on the wire (their frames' bytes)."""

    def __init__(self, sc: Scenario):
        assert sc.radio is not None
        g = sc.graph
        degrees = np.array([len(g.neighbours(i)) for i in range(1, sc.n_uavs + 1)])
        self.queues = RadioQueues(sc.radio, degrees, sc.dt_s, sc.fusion.rounds)
        self.codecs = [mc.Codec(i, ids.COMPANION_COMPONENT) for i in range(1, sc.n_uavs + 1)]
        self.dt_s = sc.dt_s
        self.encoding = sc.fusion.encoding

    def _bytes(self, c: mc.Codec, m: Any, f: Follower) -> int:
        return sum(map(len, packed_estimate.encode_round(
            c, m, final_flags(f) if m.is_final else 0, self.dt_s, self.encoding)))

    def offer(self, k: int, stage: int, messages: list, followers: list[Follower]
              ) -> list[bool]:
        """Whether each follower's message of this stage leaves its queue in time (a
        final with the follower's fault flags, as a companion sends it)."""
        sizes = np.array([[self._bytes(c, m, f)
                           for c, m, f in zip(self.codecs, messages, followers, strict=True)]])
        decided, _ = self.queues.offer(k, stage, sizes)
        return [bool(v) for v in decided[0] == OK]


class _Detector:
    """A bearing sensor's detections (`scenario.detector`), with the loop closed: each
    follower holds its formation slot around its own last estimate, its detector
    pointed at that estimate, and detects the true target from there."""

    def __init__(self, world: World, run: int, x0: FloatArray):
        sc = world.scenario
        self.world, self.run = world, run
        self.layout = formation_layout(sc.n_uavs, sc.radius_m)
        self.aim = np.broadcast_to(x0[:2], self.layout.shape).copy()

    def fly(self, estimates: FloatArray) -> None:
        """The step's final estimates (N, n): where each follower aims next."""
        self.aim = estimates[:, :2].copy()

    def detection(self, k: int, i: int) -> Detection | None:
        w = self.world
        aim = (float(self.aim[i, 0]), float(self.aim[i, 1]))
        at = (aim[0] + float(self.layout[i, 0]), aim[1] + float(self.layout[i, 1]))
        truth = w.truth[self.run, k]
        assert w.detector_noise is not None
        e, b = w.detector_noise[self.run, k, i].tolist()
        return detect(w.scenario.sensor, float(w.t_s[k]), (*at, 0.0), heading_to(at, aim),
                      (float(truth[0]), float(truth[1]), 0.0), (e, b))


def run_reference(world: World, run: int) -> RunResult:
    sc = world.scenario
    N, K = sc.n_uavs, world.steps
    x0, P0 = sc.prior()
    followers = [Follower(sc.follower_config(i + 1), x0, P0, 0.0) for i in range(N)]
    n = x0.shape[0]
    xs = np.empty((K, N, n))
    Ps = np.empty((K, N, n, n))
    used = np.zeros((K, N), dtype=bool)
    verdicts: list[Verdict] = []
    rounds = sc.fusion.rounds
    encoding = sc.fusion.encoding
    sides = [sc.graph.neighbours(i + 1) for i in range(N)]

    radio = _Radio(sc) if sc.radio is not None else None

    def deliver(k: int, stage: int, messages: list) -> None:
        aired = radio.offer(k, stage, messages, followers) if radio is not None else None
        heard = [through(m, encoding) if isinstance(m, Estimate | Contribution) else m
                 for m in messages]  # as the receivers read them off the wire
        for i, f in enumerate(followers):
            for side, j in enumerate(sides[i]):
                if world.link_ok[run, k, stage, i, side] and (aired is None or aired[j - 1]):
                    f.receive(heard[j - 1])

    detector = _Detector(world, run, x0) if world.detector_noise is not None else None
    slots = sc.graph
    dynamic = world.positions is not None
    for k in range(K):
        t = float(world.t_s[k])
        if dynamic:  # a range topology: the step's graph, from the followers' positions
            assert world.positions is not None
            now = in_force(slots, world.positions[k])
            for f in followers:
                f.set_links(t, now)
        messages = []
        for i, f in enumerate(followers):
            obs: Observation | Detection | None = None
            if detector is not None:
                obs = detector.detection(k, i) if world.delivered[run, k, i] else None
            elif world.delivered[run, k, i]:
                z = world.z[run, k, i]
                obs = Observation(t, (float(z[0]), float(z[1])), tuple(world.var_m2[i]))
            before = f.counters.observations_used
            start = f.begin_step(t, obs)
            used[k, i] = f.counters.observations_used > before
            verdicts.extend(start.verdicts)
            messages.append(start.message)
        for stage in range(rounds):
            deliver(k, stage, messages)
            messages = [f.advance() for f in followers]
        deliver(k, rounds, messages)
        for i, m in enumerate(messages):
            assert isinstance(m, Estimate)  # the step's final
            xs[k, i] = m.x
            Ps[k, i] = m.P
        if detector is not None:
            detector.fly(xs[k])
    return RunResult(xs, Ps, tuple(verdicts), used)
