"""Fault detection and isolation: small detectors, each a pure state machine.

- `TimeoutDetector`: LOC (no observation) and CN (no message from a
  neighbour) show as silence longer than a timeout, on the data's clock.
- `WindowedChiSquare`: a windowed sum of normalised squared residuals.
- The sensor test, a collaborator chosen by `FdiConfig.sensor_test` from
  `SENSOR_TESTS` (one interface, `SensorTest`, registered once):
  - `PredictionTest` ("prediction", the paper's): one window per neighbour,
    the follower's own observation against that neighbour's last estimate
    predicted to now. Its own sensor is faulty when every neighbour it can
    test against disagrees. A target manoeuvre breaks every prediction at
    once, so on a manoeuvring target it blames healthy sensors.
  - `NeighbourObservationTest` ("neighbours"): the follower's observation
    against what its neighbours observed in the same step (recovered from
    their first fusion-round messages), and the neighbours against each
    other. A manoeuvre moves every observation alike and cancels out of
    both differences; a faulty sensor is one follower against neighbours
    that agree among themselves. See the class for the isolation rules.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from fleettrack.core.chi2 import chi2

TIME_EPS_S = 1e-9
"""Timestamps are sums of float steps: compare with a tolerance far below any dt."""


@dataclass(frozen=True, slots=True)
class FdiConfig:
    loc_timeout_s: float = 0.35
    cn_timeout_s: float = 0.35
    alpha: float = 0.0001
    window: int = 10
    min_samples: int = 5
    dof_per_sample: int = 2
    sensor_test: str = "prediction"
    clear_alpha: float = 0.05
    lost_alpha: float = 1e-9
    """Lost track: the own observations' windowed innovation test against the own estimate
    at this level (the neighbour sensor test only: it knows the sensor is not at fault)."""
    """Neighbour test: the sensor is taken back once every own window is below its
    1 - clear_alpha quantile (hysteresis: a fault that stays keeps it out)."""
    neighbour_gate_alpha: float = 0.0
    """A neighbour's estimate that cannot be of the target the own estimate tracks, at
    this chi-square level, is refused and its sender flagged (`core.admission`); 0: off."""

    def __post_init__(self) -> None:
        if self.sensor_test not in SENSOR_TESTS:
            raise ValueError(f"sensor_test must be one of {', '.join(SENSOR_TESTS)}, "
                             f"got {self.sensor_test!r}")
        if not self.loc_timeout_s > 0 or not self.cn_timeout_s > 0:
            raise ValueError("timeouts must be > 0")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must be in (0, 1), got {self.alpha}")
        if self.window < 1 or not 1 <= self.min_samples <= self.window:
            raise ValueError("need window >= 1 and 1 <= min_samples <= window")
        if not 0.0 <= self.neighbour_gate_alpha < 1.0:
            raise ValueError(f"neighbour_gate_alpha must be in [0, 1), got "
                             f"{self.neighbour_gate_alpha}")

    @property
    def neighbour_gate(self) -> float | None:
        """The consistency test's threshold on the 2-dof position statistic; None: off."""
        if self.neighbour_gate_alpha == 0.0:
            return None
        return float(chi2.ppf(1.0 - self.neighbour_gate_alpha, 2))

    def thresholds(self, alpha: float | None = None) -> np.ndarray:
        """Chi-square threshold for a window holding c samples, c = 0..window."""
        c = np.arange(self.window + 1)
        th = np.full(self.window + 1, np.inf)
        a = self.alpha if alpha is None else alpha
        th[1:] = chi2.ppf(1.0 - a, self.dof_per_sample * c[1:])
        return th


@dataclass(slots=True)
class TimeoutDetector:
    """Silent for longer than `timeout_s` -> active; heard again -> cleared."""

    timeout_s: float
    last_heard_s: float
    active: bool = False

    def heard(self, t_s: float) -> None:
        self.last_heard_s = max(self.last_heard_s, t_s)

    def check(self, t_s: float) -> bool | None:
        """Returns True on onset, False on clearance, None when nothing changed."""
        silent = t_s - self.last_heard_s > self.timeout_s + TIME_EPS_S
        if silent != self.active:
            self.active = silent
            return silent
        return None


@dataclass(slots=True)
class WindowedChiSquare:
    """Sum of the last `window` steps' statistics; a step may hold no sample."""

    window: int
    thresholds: np.ndarray
    min_samples: int
    _values: list[float] = field(default_factory=list)
    _present: list[bool] = field(default_factory=list)

    def reset(self) -> None:
        self._values.clear()
        self._present.clear()

    def push(self, d2: float | None) -> None:
        self._values.append(0.0 if d2 is None else d2)
        self._present.append(d2 is not None)
        if len(self._values) > self.window:
            del self._values[0]
            del self._present[0]

    @property
    def samples(self) -> int:
        return sum(self._present)

    @property
    def statistic(self) -> float:
        # Summed oldest to newest, the order the batch engine uses too.
        total = 0.0
        for v in self._values:
            total += v
        return total

    @property
    def ready(self) -> bool:
        return self.samples >= self.min_samples

    @property
    def alarm(self) -> bool:
        return self.ready and self.statistic > self.thresholds[self.samples]


# -- the sensor test: one interface, registered once ---------------------------------

NeighbourObservation = tuple[np.ndarray, np.ndarray]
"""(z, R): a neighbour's position observation of this step and its covariance."""


class SensorTest(Protocol):
    """Decides whether a follower's own sensor is faulty. Two hooks, each a step stage:
    `at_begin` sees the own observation and the neighbours' last estimates (before the
    own observation is used), `at_round` the neighbours' observations of this step (after
    the first round's messages came in; a decision there takes effect next step). Each
    returns the new isolation state, or None when it does not change."""

    needs_predictions: bool
    """True: `at_begin` wants the neighbours' predictions; False: `at_round` runs instead."""
    tells_lost_track: bool
    """True when `own_sensor_suspect` can vouch for the sensor, so that a follower whose
    estimate no longer explains its observations knows its track, not its sensor, is bad."""

    def own_sensor_suspect(self) -> bool: ...

    def at_begin(self, isolated: bool, own: NeighbourObservation | None,
                 predicted: dict[int, NeighbourObservation | None]) -> bool | None: ...

    def at_round(self, isolated: bool, own: NeighbourObservation | None,
                 neighbours: list[NeighbourObservation | None]) -> bool | None: ...

    def statistic(self) -> float: ...


def mahalanobis2(r0: float, r1: float, S: np.ndarray) -> float:
    """r' S^-1 r for a 2-vector r and a 2x2 S, in closed form."""
    (a, b), (c, d) = S.tolist()
    return float((d * r0 * r0 - (b + c) * r0 * r1 + a * r1 * r1) / (a * d - b * c))


class PredictionTest:
    """The paper's pairwise test: own observation against each neighbour's prediction.

    `predicted[j]` is neighbour j's last estimate predicted to now as (position,
    position covariance), None when there is none fresh enough. Isolated when every
    ready test alarms; taken back when none does.
    """

    needs_predictions = True
    tells_lost_track = False  # every prediction is lost alike: it cannot vouch for the sensor

    def __init__(self, config: FdiConfig, neighbours: tuple[int, ...]):
        th = config.thresholds()
        self.pairs = {j: WindowedChiSquare(config.window, th, config.min_samples)
                      for j in neighbours}

    def at_begin(self, isolated: bool, own: NeighbourObservation | None,
                 predicted: dict[int, NeighbourObservation | None]) -> bool | None:
        for j, test in self.pairs.items():
            p = predicted.get(j)
            d2 = None
            if own is not None and p is not None:
                r = own[0] - p[0]
                d2 = mahalanobis2(float(r[0]), float(r[1]), p[1] + own[1])
            test.push(d2)
        tested = [t for t in self.pairs.values() if t.ready]
        if not isolated:
            return True if tested and all(t.alarm for t in tested) else None
        return False if not any(t.alarm for t in tested) else None

    def at_round(self, isolated: bool, own: NeighbourObservation | None,
                 neighbours: list[NeighbourObservation | None]) -> bool | None:
        return None

    def statistic(self) -> float:
        return min((t.statistic for t in self.pairs.values() if t.ready), default=0.0)

    def own_sensor_suspect(self) -> bool:
        return True


def chain_pairs(d: int) -> tuple[tuple[int, int], ...]:
    """The neighbour pairs (slots) the neighbour test compares with each other: each slot
    with the next one around the neighbour list, (0, 1), (1, 2), .., (d-1, 0); on two
    neighbours just (0, 1). Any majority of the slots holds one of these pairs whole."""
    if d < 2:
        return ()
    if d == 2:
        return ((0, 1),)
    return tuple((s, (s + 1) % d) for s in range(d))


def quorum(d: int) -> int:
    """Neighbours' observations a step needs to count for the neighbour test: a majority
    of the d neighbours (both on the ring)."""
    return d // 2 + 1


class NeighbourObservationTest:
    """Own observation against each neighbour's observation of the same step.

    With d neighbours (slots s = 0..d-1, in the graph's order) and q = d // 2 + 1 (a
    majority; on the ring d = 2, q = 2: both), windows fed only in steps where at least
    q neighbours' observations of this step are known:
      `own[s]`:     d = z_i - z_s,  S = R_i + R_s  (own vs neighbour s, both known)
      `pair[a, b]`: d = z_a - z_b,  S = R_a + R_b  (neighbours vs each other, for the
                    `chain_pairs` (a, b): on the ring the one pair left-right)
    A target manoeuvre moves all observations alike and cancels from every one.

    The rule: isolate when the follower disagrees with a majority of its neighbours and
    those agree among themselves. Precisely (so that isolation can never blind the fleet):
      - isolate only when at least q `own` windows alarm (the set A), no pair window
        with both ends in A alarms and one of them is ready, and this step counted;
        on the ring: both own windows alarm and the pair is ready and quiet (a follower
        next to a faulty one disagrees with it, but not with its other neighbour);
      - only with a majority of the neighbours' observations in hand: an isolated
        neighbour (or one without observations) fuses none, so no two ring neighbours
        are isolated together and at most a minority of any neighbourhood is;
      - take the sensor back once the evidence is healthy again (at least q `own`
        windows calm: not ready, or below their 1 - clear_alpha quantile; hysteresis
        against flapping) or suspect: neighbours disagree (any pair window alarms) or
        fewer than q own windows are ready.
    Common-mode evidence (everyone off the prediction alike) enters no window.
    """

    needs_predictions = False
    tells_lost_track = True

    def __init__(self, config: FdiConfig, neighbours: tuple[int, ...]):
        th = config.thresholds()
        d = len(neighbours)
        self.q = quorum(d)
        self.pairs = chain_pairs(d)
        self.clear_thresholds = config.thresholds(config.clear_alpha)
        self.own = [WindowedChiSquare(config.window, th, config.min_samples) for _ in range(d)]
        self.pair_tests = [WindowedChiSquare(config.window, th, config.min_samples)
                           for _ in self.pairs]

    @property
    def pair(self) -> WindowedChiSquare:
        """The ring's one pair window (left against right)."""
        return self.pair_tests[0]

    def at_begin(self, isolated: bool, own: NeighbourObservation | None,
                 predicted: dict[int, NeighbourObservation | None]) -> bool | None:
        return None

    def _calm(self, t: WindowedChiSquare) -> bool:
        return not t.ready or t.statistic <= self.clear_thresholds[t.samples]

    def at_round(self, isolated: bool, own: NeighbourObservation | None,
                 neighbours: list[NeighbourObservation | None]) -> bool | None:
        d = len(self.own)
        nb = list(neighbours) + [None] * (d - len(neighbours))
        counts = sum(o is not None for o in nb[:d]) >= self.q
        d_own: list[float | None] = [None] * d
        d_pair: list[float | None] = [None] * len(self.pairs)
        if counts:
            for p, (a, b) in enumerate(self.pairs):
                oa, ob = nb[a], nb[b]
                if oa is not None and ob is not None:
                    r = oa[0] - ob[0]
                    d_pair[p] = mahalanobis2(float(r[0]), float(r[1]), oa[1] + ob[1])
            if own is not None:
                for s, o in enumerate(nb[:d]):
                    if o is not None:
                        r = own[0] - o[0]
                        d_own[s] = mahalanobis2(float(r[0]), float(r[1]), own[1] + o[1])
        for test, d2 in zip(self.own, d_own, strict=True):
            test.push(d2)
        for test, d2 in zip(self.pair_tests, d_pair, strict=True):
            test.push(d2)
        q = self.q
        if not isolated:
            alarmed = [t.alarm for t in self.own]
            if not counts or sum(alarmed) < q:
                return None
            inside = [t for (a, b), t in zip(self.pairs, self.pair_tests, strict=True)
                      if alarmed[a] and alarmed[b]]
            if not any(t.alarm for t in inside) and any(t.ready for t in inside):
                return True
            return None
        healthy = sum(self._calm(t) for t in self.own) >= q
        if (healthy or any(t.alarm for t in self.pair_tests)
                or sum(t.ready for t in self.own) < q):
            return False
        return None

    def statistic(self) -> float:
        return min(t.statistic for t in self.own)

    def own_sensor_suspect(self) -> bool:
        """Unless a majority of the neighbours vouch for the own observations (as of the
        last round: at least q own windows ready and calm, below the clearing quantile; on
        the ring both), the sensor is suspect: a fresh bias must not read as a lost track
        before its own windows alarm."""
        vouch = sum(bool(t.ready and t.statistic <= self.clear_thresholds[t.samples])
                    for t in self.own)
        return vouch < self.q


SENSOR_TESTS: dict[str, type[PredictionTest] | type[NeighbourObservationTest]] = {
    "prediction": PredictionTest,
    "neighbours": NeighbourObservationTest,
}
"""Every sensor test by its scenario name (`[fdi] sensor_test`)."""
