"""Per-direction run sums with a fixed-lag refilter ("lagsum"): the delayed-information
optimum on the ring and ring-k, without relaying each source's observation.

On the ring and ring-k, what follower i knows of step s is one run of followers round the
ring: itself, the `a` nearest on its right and the `b` nearest on its left (`relay`'s
batch mirror relies on the same fact). Information contributions add, so a run's
observations are one sum in information form, (sum z_e/v_e, sum z_n/v_n, sum 1/v_e,
sum 1/v_n): an `Info`. Every round, each follower sends, for every step of the window
k - D .. k, its own observation's `Info` and its longest run on each side (the run's length
and its sum). A follower extends its run on a side from a neighbour at offset `a` on that
side (a <= k) with the neighbour's run on the same side: its own observations at offsets
1 .. a - 1 (heard from those neighbours), the neighbour's own, and the neighbour's run.
It keeps every run length it has formed; the step's known sum is its own and the pair of
runs (a right, b left) with a + b <= N - 1 that covers most followers (a run of N - 1 is
everyone). Disjoint runs: nothing is counted twice.

The estimate is `relay`'s: a frozen anchor (the posterior at step k - D - 1) refiltered
through the window with each step's known sum. Runs grow by k followers a round, so with
D = ceil(diameter / r) - 1 every follower knows exactly what the delayed-information bound
allows (`evaluation.bound`), and a step it knows wholly is wholly known by the time it
leaves the window. A lost message delays a run (the next message's run is longer), it
does not lose it, within the window.

The message holds two lengths and three sums per window step (two on the ring, where the
sender's own observation is folded into its runs' sums: `LagSumMessage.folded`): (D + 1)
entries, where `relay` sends up to N (D + 1) observations. D grows with the ring's
diameter (N / 2k hops), so the message is not of a constant size: docs/lagsum.md says
why no message of a size independent of D can give the bound when the target has process
noise. `fusion.lags = L` caps the window at L steps (a message of at most L + 1 entries at
any N): a step then leaves the window known from the followers whose delay is at most L,
and the estimate is the optimum over those observations (L = 9 keeps a ring of 64 within
half a percent of the bound).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleettrack.core.kalman import step_matrices
from fleettrack.core.models import AdaptiveCV
from fleettrack.core.rules import Pairing, RuleHost
from fleettrack.core.types import FloatArray
from fleettrack.rules.relay.core import max_delay, step_index, update_with

Info = tuple[float, float, float, float]  # sum z_e/v_e, sum z_n/v_n, sum 1/v_e, sum 1/v_n
ZERO: Info = (0.0, 0.0, 0.0, 0.0)
RIGHT, LEFT = 0, 1


def add(*parts: Info) -> Info:
    return (sum(p[0] for p in parts), sum(p[1] for p in parts), sum(p[2] for p in parts),
            sum(p[3] for p in parts))


@dataclass(frozen=True, slots=True)
class LagSumMessage:
    """A round message: per window step `first + e`, the sender's own observation
    (`own[e]`, ZERO: none) and its longest run on each side (`runs[e][side]`: length,
    sum). `folded`: each run's sum holds the sender's own observation too, and `own` is
    ZERO (the ring, k = 1, where a receiver only ever adds the two: a sum fewer on the
    wire)."""

    uav: int
    t_s: float
    stage: int
    first: int
    own: tuple[Info, ...]
    runs: tuple[tuple[tuple[int, Info], tuple[int, Info]], ...]
    folded: bool = False

    @property
    def is_final(self) -> bool:
        """Never: a round message (the step's final estimate is an `Estimate`)."""
        return False

    @property
    def floats(self) -> int:
        """Numbers on the wire: the first step, and per step two lengths, the own sum
        (unless folded) and two run sums."""
        return 1 + (10 if self.folded else 14) * len(self.own)

    def numbers(self) -> list[float]:
        """Every sum's numbers (for the admission check)."""
        out: list[float] = []
        for o, (r, left) in zip(self.own, self.runs, strict=True):
            out.extend(o)
            out.extend(r[1])
            out.extend(left[1])
        return out


@dataclass(frozen=True, slots=True)
class StepKnowledge:
    """What a follower knows of one step: never changed in place (a new one per change)."""

    own: Info
    heard: tuple[dict[int, Info], dict[int, Info]]  # per side: offset -> that one's own
    runs: tuple[dict[int, Info], dict[int, Info]]  # per side: run length -> its sum


@dataclass(frozen=True, slots=True)
class LagSumState:
    """A follower's knowledge: it outlives the step (the next step's `carry`)."""

    step: int
    anchor_step: int  # the anchor is the posterior of this step (-1: the prior, t = 0)
    anchor_x: FloatArray
    anchor_P: FloatArray
    steps: dict[int, StepKnowledge]  # never changed in place: a new dict per change


@dataclass(frozen=True)
class RingLayout:
    """The ring order's view of a ring-k graph: `k` neighbours a side."""

    n: int
    k: int

    def side_of(self, uav: int, other: int) -> tuple[int, int]:
        """(side, offset) of neighbour `other` seen from `uav` (1-based ids)."""
        a = (other - uav) % self.n
        if a <= self.n - a:
            return RIGHT, a
        return LEFT, self.n - a


def ring_layout(graph: object, n: int) -> RingLayout:
    """The graph as a ring-k in the followers' order, or ValueError (a clear message)."""
    nb = getattr(graph, "neighbours", None)
    if nb is None or n < 3 or getattr(getattr(graph, "spec", None), "dynamic", False):
        raise ValueError("fusion rule 'lagsum' needs a ring or ring-k topology")
    k = 0
    for uav in range(1, n + 1):
        offsets = sorted(min((j - uav) % n, (uav - j) % n) for j in nb(uav))
        kk = max(offsets) if offsets else 0
        want = sorted(min(a, n - a) for a in range(1, n) if min(a, n - a) <= kk)
        if not offsets or offsets != want or (k and kk != k):
            raise ValueError("fusion rule 'lagsum' needs a ring or ring-k topology (each "
                             "follower linked to its k nearest on each side in id order); "
                             "use fusion.rule \"relay\" on other graphs")
        k = kk
    return RingLayout(n, k)


def best_pair(n: int, right: dict[int, Info], left: dict[int, Info]) -> tuple[int, int]:
    """The run lengths (a, b) to use: a + b <= n - 1, most followers, then the longer right."""
    best = (0, 0)
    rs = sorted(right, reverse=True)
    ls = sorted([0, *left], reverse=True)
    for a in [*rs, 0]:
        for b in ls:
            if a + b <= n - 1:
                if a + b > sum(best):
                    best = (a, b)
                break
    return best


def known_info(n: int, sk: StepKnowledge) -> Info:
    """A step's known sum: the own observation and the best disjoint pair of runs."""
    a, b = best_pair(n, sk.runs[RIGHT], sk.runs[LEFT])
    parts = [sk.own]
    if a:
        parts.append(sk.runs[RIGHT][a])
    if b:
        parts.append(sk.runs[LEFT][b])
    return add(*parts)


def update_info(x: FloatArray, P: FloatArray, info: Info) -> tuple[FloatArray, FloatArray]:
    """The Kalman update with a step's summed information (nothing: the prediction)."""
    if info[2] <= 0.0 or info[3] <= 0.0:
        return x, P
    return update_with(x, P, [(info[0] / info[2], info[1] / info[3], 1.0 / info[2],
                               1.0 / info[3])])


class LagSum:
    name = "lagsum"
    flies_live = True  # FLEET_LAGSUM carries a LagSumMessage, in parts (`rules.lagsum.wire`)
    takes_lags = True  # `fusion.lags` caps its window

    def __init__(self) -> None:
        self._layout: dict[tuple[int, int, int, int], tuple[RingLayout, int]] = {}

    def rounds(self, iterations: int) -> int:
        return iterations

    def filter_stages(self, hops: np.ndarray, rounds: int, lags: int) -> int:
        """Filter-sized stages per follower and step: relay's refilter over its window."""
        return window(hops, rounds, lags) + 2

    def check_model(self, model: Any) -> None:
        """Its run sums are weighed over fixed steps, as relay's replay is: a model that
        adapts its process noise is not one."""
        if isinstance(model, AdaptiveCV):
            raise ValueError("fusion rule 'lagsum' weighs its run sums over a fixed model: "
                             "set target.model = \"cv\" or \"lti\"")

    def check(self, iterations: int, sensor_test_needs_rounds: bool) -> None:
        if not 1 <= iterations <= 20:
            raise ValueError(f"lagsum rounds (fusion.iterations) must be 1..20, got {iterations}")
        if sensor_test_needs_rounds:
            raise ValueError("reads the first-round messages as consensus contributions, and "
                             "fusion.rule \"lagsum\" sends observations; use sensor_test = "
                             "\"prediction\"")

    def check_pairing(self, pairing: Pairing) -> None:
        """Its runs are runs of followers round a ring."""
        if pairing.topology not in ("ring", "ring-k", "complete"):
            raise ValueError(f"fusion.rule \"lagsum\" sums runs of followers round a ring: "
                             f"fleet.topology must be ring, ring-k or complete, got "
                             f"{pairing.topology!r} (use fusion.rule \"relay\")")

    def prior_weight(self, n: int) -> float:
        return 1.0

    def layout(self, host: RuleHost) -> tuple[RingLayout, int]:
        """The ring view and the window D of the host's graph and rounds."""
        cfg = host.config
        key = (id(cfg.graph), cfg.n, cfg.fusion.iterations, cfg.fusion.lags)
        if key not in self._layout:
            ring = ring_layout(cfg.graph, cfg.n)
            self._layout[key] = (ring, window(cfg.graph.hops(), cfg.fusion.iterations,
                                              cfg.fusion.lags))
        return self._layout[key]

    def begin(self, host: RuleHost, t_s: float, use: bool, z: FloatArray | None,
              R: FloatArray | None, carry: LagSumState | None
              ) -> tuple[LagSumMessage, LagSumState]:
        cfg = host.config
        k = step_index(t_s, cfg.dt_s)
        ring, D = self.layout(host)
        if carry is None:
            x0, P0 = host.initial
            carry = LagSumState(-1, -1, x0, P0, {})
        # the anchor moves up to step k - D - 1, with what is known of the steps it passes
        ax, aP, a = carry.anchor_x, carry.anchor_P, carry.anchor_step
        while a < k - D - 1:
            a += 1
            ax, aP = self._predict(host, ax, aP)
            sk = carry.steps.get(a)
            if sk is not None:
                ax, aP = update_info(ax, aP, known_info(ring.n, sk))
        steps = {s: v for s, v in carry.steps.items() if s > a}
        own = ZERO
        if use:
            assert z is not None and R is not None
            ve, vn = float(R[0, 0]), float(R[1, 1])
            own = (float(z[0]) / ve, float(z[1]) / vn, 1.0 / ve, 1.0 / vn)
        steps[k] = StepKnowledge(own, ({}, {}), ({}, {}))
        state = LagSumState(k, a, ax, aP, steps)
        return self.message(host, state, t_s, 0), state

    def combine(self, host: RuleHost, state: LagSumState, stage: int,
                neighbours: Sequence[LagSumMessage]) -> LagSumState:
        if not neighbours:
            return state
        ring, _ = self.layout(host)
        n, me = ring.n, host.config.uav
        steps = dict(state.steps)
        changed: dict[int, StepKnowledge] = {}

        def get(s: int) -> StepKnowledge:
            if s not in changed:
                old = steps[s]
                changed[s] = StepKnowledge(old.own, (dict(old.heard[0]), dict(old.heard[1])),
                                           (dict(old.runs[0]), dict(old.runs[1])))
            return changed[s]

        seen = [(m, *ring.side_of(me, m.uav)) for m in neighbours]
        for m, side, off in seen:  # first every neighbour's own observations
            for e, o in enumerate(m.own):
                s = m.first + e
                if s in steps:
                    get(s).heard[side][off] = o
        for m, side, off in seen:  # then the runs they extend
            for e, pair in enumerate(m.runs):
                s = m.first + e
                if s not in steps:
                    continue
                c, total = pair[side]
                sk = get(s)
                if c >= n - 1:  # everyone: the sender's own and run, without mine
                    length = n - 1
                    o = m.own[e]
                    value = add(total, o, tuple(-v for v in sk.own))  # type: ignore[arg-type]
                else:
                    length = off + c
                    if length > n - 1:
                        continue
                    nearer = [sk.heard[side].get(b) for b in range(1, off)]
                    if any(h is None for h in nearer):
                        continue
                    value = add(*[h for h in nearer if h is not None], m.own[e], total)
                sk.runs[side].setdefault(length, value)
        steps.update(changed)
        return LagSumState(state.step, state.anchor_step, state.anchor_x, state.anchor_P,
                           steps)

    def message(self, host: RuleHost, state: LagSumState, t_s: float, stage: int
                ) -> LagSumMessage:
        fold = self.layout(host)[0].k == 1  # a ring neighbour extends by own + run only
        first = state.anchor_step + 1
        own: list[Info] = []
        runs: list[tuple[tuple[int, Info], tuple[int, Info]]] = []
        for s in range(first, state.step + 1):
            sk = state.steps.get(s)
            if sk is None:
                own.append(ZERO)
                runs.append(((0, ZERO), (0, ZERO)))
                continue
            own.append(ZERO if fold else sk.own)
            longest = []
            for side in (RIGHT, LEFT):
                r = sk.runs[side]
                c = max(r) if r else 0
                total = r[c] if c else ZERO
                longest.append((c, add(sk.own, total) if fold else total))
            runs.append((longest[0], longest[1]))
        return LagSumMessage(host.config.uav, t_s, stage, first, tuple(own), tuple(runs),
                             fold)

    def final(self, host: RuleHost, state: LagSumState) -> tuple[FloatArray, FloatArray]:
        ring, _ = self.layout(host)
        x, P = state.anchor_x, state.anchor_P
        for s in range(state.anchor_step + 1, state.step + 1):
            x, P = self._predict(host, x, P)
            sk = state.steps.get(s)
            if sk is not None:
                x, P = update_info(x, P, known_info(ring.n, sk))
        return x, P

    @staticmethod
    def _predict(host: RuleHost, x: FloatArray, P: FloatArray) -> tuple[FloatArray, FloatArray]:
        F, Q, Bu = step_matrices(host.config.model, host.config.dt_s)
        return F @ x + Bu, F @ P @ F.T + Q


def window(hops: np.ndarray, rounds: int, lags: int = 0) -> int:
    """D, the window's steps before the current one: the graph's largest delay, or `lags`
    when that is fewer (0: no cap)."""
    D = max_delay(hops, rounds)
    return min(D, lags) if lags else D


RULE = LagSum()
"""The rule object `fleettrack.rules` registers under its name."""
