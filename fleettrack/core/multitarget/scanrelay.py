"""Decentralized multi-target tracking by relayed scans: every follower tracks on every
scan it knows. Pure.

Each follower floods its scan over the graph: a round's message carries the scans the
sender learned in the round before (its own at the step's start), each named by the
follower whose sensor took it (`RelayedScan.origin`) and its instant. After the step's
rounds, the follower's tracker (`tracker.Tracker`, the same multi-sensor tracker the
centralized Monte Carlo runs) steps on every scan it knows of the instant, in the order
of their origins. With at least as many rounds as the graph's diameter every follower
holds all N scans and its tracker *is* the centralized tracker, bit for bit, with the
same track ids (one numbering, from the same inputs).

Late scans, the delayed-information bound: a scan that arrives after its instant's step
(fewer rounds than the diameter: a ring with a cut link) is not lost. The follower keeps
its tracker's state before each of its last `lags` steps; at the end of a step, the
earliest of them whose known scans changed is stepped again with them, and every step
after it, so that one step after a scan reached it the follower holds what a
centralized tracker holds with that scan (the relay's delay-fusion of the one-target
rules, carried to detections without identity). A scan older than `lags` steps is
counted (`late_dropped`) and dropped.

FDI (`fleetfusion.MultiTargetFdi`, the fusion of tracks' detectors): LOC (no own scan
for longer than a timeout) and CN (no message from a neighbour for longer than a
timeout) are timeouts; a neighbour's scan that stops hitting the follower's confirmed
tracks (predicted to the scan's instant: a gate on each detection, `gate_alpha`) is a
SENSOR fault by the clutter test (`ClutterTest`). A flagged sensor's scans are left out
of the tracker, and out of the last `lags` steps, by every follower: the message carries
the sensors its sender holds faulty (its own verdicts and those it heard this step), so
the verdict of a faulty sensor's neighbours spreads with the scans.

Shared steps (`StepCache`): a tracker's state is a function of its history, the scans
it stepped on. The cache names each state by (the state before, the instant, the
origins of the scans) and computes it once; followers of one run that hold the same
scans share it. A follower's result is the same with a cache of its own as with one the
fleet shares (tests/test_scanrelay.py holds the two to each other under faults): the
cache is one run's, a scan is named by its origin and instant.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from fleettrack.core import kalman
from fleettrack.core.multitarget import t2t
from fleettrack.core.multitarget.fleetfusion import FdiEvent, MultiTargetFdi, MultiTargetFdiConfig
from fleettrack.core.multitarget.gating import gated_rows
from fleettrack.core.multitarget.tracker import Tracker, TrackerConfig
from fleettrack.core.multitarget.types import Scan, Track

DEFAULT_LAGS = 3
"""Past steps a late scan can still be fused into."""


@dataclass(frozen=True, slots=True, eq=False)
class RelayedScan:
    """A scan, named by the follower whose sensor took it."""

    origin: int
    scan: Scan

    @property
    def t_s(self) -> float:
        return self.scan.t_s


@dataclass(frozen=True, slots=True, eq=False)
class ScanMessage:
    """A follower's round message: the scans it learned in the round before, and the
    sensors it holds faulty (`isolated`)."""

    uav: int
    t_s: float
    stage: int
    scans: tuple[RelayedScan, ...]
    isolated: tuple[int, ...] = ()


class StepCache:
    """Tracker states by history (see the module); state 0 is the tracker before any
    scan."""

    ROOT = 0

    def __init__(self, config: TrackerConfig, t0_s: float = 0.0,
                 gate_alpha: float = t2t.DEFAULT_GATE_ALPHA):
        self.config = config
        self._trackers: list[Tracker] = [Tracker(config, t0_s)]
        self._tracks: list[tuple[Track, ...] | None] = [()]
        self._children: dict[tuple[int, float, tuple[int, ...]], int] = {}
        self._hits: dict[tuple[int, float, int], tuple[int, int]] = {}
        self._gate = t2t.gate_threshold(gate_alpha)
        self.steps_computed = 0

    def tracker(self, state: int) -> Tracker:
        """The tracker in `state` (not to be changed: copy it)."""
        return self._trackers[state]

    def tracks(self, state: int) -> tuple[Track, ...]:
        """The confirmed tracks of `state` (one tuple per state)."""
        out = self._tracks[state]
        if out is None:
            out = self._trackers[state].tracks()
            self._tracks[state] = out
        return out

    def step(self, state: int, t_s: float, scans: Sequence[RelayedScan]) -> int:
        """The state after `state` stepped on `scans` (one instant `t_s`, sorted by
        origin); with none, the prediction to `t_s`."""
        key = (state, t_s, tuple(r.origin for r in scans))
        child = self._children.get(key)
        if child is None:
            tr = self._trackers[state].copy()
            if scans:
                tr.step([r.scan for r in scans])
            else:
                tr.predict_to(t_s)
            self.steps_computed += 1
            child = len(self._trackers)
            self._trackers.append(tr)
            self._tracks.append(None)
            self._children[key] = child
        return child

    def hits(self, state: int, relayed: RelayedScan) -> tuple[int, int]:
        """(hits, chances) of a scan on the confirmed tracks of `state` predicted to its
        instant: how many of them have a detection of it inside their gate, of how many."""
        key = (state, relayed.t_s, relayed.origin)
        out = self._hits.get(key)
        if out is None:
            tr = self._trackers[state]
            rows = tr.confirmed.nonzero()[0]
            scan = relayed.scan
            if rows.size == 0:
                out = (0, 0)
            elif scan.z.shape[0] == 0:
                out = (0, int(rows.size))
            else:
                F, Q, Bu = kalman.step_matrices(self.config.model, scan.t_s - tr.t_s)
                x = tr.x[rows] @ F.T + Bu
                P = F @ tr.P[rows] @ F.T + Q
                out = (gated_rows(x, P, scan.z, scan.R, self._gate), int(rows.size))
            self._hits[key] = out
        return out


@dataclass(slots=True)
class _Past:
    """One of the last steps: its instant, the state before it, the origins it used."""

    t_s: float
    before: int
    used: tuple[int, ...] | None


class ScanRelayNode:
    """One follower: its relay of scans, its tracker on what it knows, its FDI."""

    def __init__(self, uav: int, neighbours: tuple[int, ...], config: TrackerConfig,
                 fdi: MultiTargetFdiConfig | None = None, lags: int = DEFAULT_LAGS,
                 t0_s: float = 0.0, cache: StepCache | None = None):
        if lags < 0:
            raise ValueError(f"lags must be >= 0, got {lags}")
        fdi = fdi or MultiTargetFdiConfig()
        self.uav, self.neighbours, self.lags = uav, tuple(neighbours), lags
        self.cache = cache or StepCache(config, t0_s, fdi.gate_alpha)
        self.fdi = MultiTargetFdi(uav, self.neighbours, fdi, t0_s)
        self.state = StepCache.ROOT
        self.late_dropped = 0
        self._t_s = t0_s
        self._past: list[_Past] = []
        self._past_t: set[float] = set()  # their instants
        self._known: dict[float, dict[int, RelayedScan]] = {}
        self._unsent: list[RelayedScan] = []
        self._heard_isolated: set[int] = set()
        self._own_isolated: frozenset[int] = frozenset()
        self._dirty = False  # a past step learned a scan, to be stepped again
        self._left_out: set[int] = set()  # the sensors the last step left out

    @property
    def tracker(self) -> Tracker:
        """The tracker after the last step (read only)."""
        return self.cache.tracker(self.state)

    @property
    def events(self) -> list[FdiEvent]:
        return self.fdi.events

    def isolated(self) -> tuple[int, ...]:
        """The sensors this follower leaves out: its own verdicts and those it heard."""
        if not self._own_isolated and not self._heard_isolated:
            return ()
        return tuple(sorted(self._own_isolated | self._heard_isolated))

    def begin(self, t_s: float, scan: Scan | None) -> ScanMessage:
        """The step's first message: the own scan (None: it had none, LOC) and the scans
        learned in the last round of the step before."""
        if scan is not None and scan.t_s != t_s:
            raise ValueError(f"the scan is of t={scan.t_s}, the step of t={t_s}")
        self._t_s = t_s
        self._heard_isolated = set()
        self.fdi.at_begin(t_s, scan is not None)
        out = self._unsent
        if scan is not None:
            own = RelayedScan(self.uav, scan)
            self._learn(own)
            out = [own, *out]
        self._unsent = []
        return ScanMessage(self.uav, t_s, 0, tuple(out), self.isolated())

    def combine(self, stage: int, messages: Sequence[ScanMessage]) -> ScanMessage:
        """One round: the neighbours' messages of round `stage - 1` that arrived; the
        message of round `stage`, the scans first learned from them."""
        fresh: list[RelayedScan] = []
        for m in messages:
            if m.uav not in self.fdi.cn:
                continue
            self.fdi.heard(m.uav, m.t_s)
            self._heard_isolated.update(m.isolated)
            for r in m.scans:
                if self._learn(r):
                    fresh.append(r)
                    if r.origin == m.uav and r.t_s == self._t_s:  # a neighbour's own scan
                        self.fdi.sensor_evidence(self._t_s, m.uav,
                                                 *self.cache.hits(self.state, r))
                        self._own_isolated = frozenset(j for j in self.neighbours
                                                       if self.fdi.isolated(j))
        self._unsent = fresh
        return ScanMessage(self.uav, self._t_s, stage, tuple(fresh), self.isolated())

    def final(self) -> tuple[Track, ...]:
        """The step's end: CN judged, the tracker stepped on what the follower knows
        (the last `lags` steps again where they learned more); its confirmed tracks."""
        t_s = self._t_s
        self.fdi.at_end(t_s)
        leave_out = set(self.isolated())
        self._past.append(_Past(t_s, self.state, None))
        self._past_t.add(t_s)
        start = len(self._past) - 1
        if self._dirty or leave_out != self._left_out:
            start = next(i for i, p in enumerate(self._past)
                         if p.used != self._usable(p.t_s, leave_out))
        self._dirty, self._left_out = False, leave_out
        state = self._past[start].before
        for p in self._past[start:]:
            p.before = state
            p.used = self._usable(p.t_s, leave_out)
            known = self._known.get(p.t_s, {})
            state = self.cache.step(state, p.t_s, [known[o] for o in p.used])
        self.state = state
        if len(self._past) > self.lags:
            for p in self._past[:len(self._past) - self.lags]:
                self._known.pop(p.t_s, None)
                self._past_t.discard(p.t_s)
            del self._past[:len(self._past) - self.lags]
        return self.cache.tracks(state)

    # helpers

    def _usable(self, t_s: float, leave_out: set[int]) -> tuple[int, ...]:
        return tuple(sorted(o for o in self._known.get(t_s, {}) if o not in leave_out))

    def _learn(self, r: RelayedScan) -> bool:
        """Keep a scan; False when known already, or too old to fuse (then counted)."""
        t_s = r.scan.t_s
        known = self._known.get(t_s)
        if known is not None and r.origin in known:
            return False
        if t_s != self._t_s and t_s not in self._past_t:
            self.late_dropped += 1
            return False
        if known is None:
            known = self._known[t_s] = {}
        known[r.origin] = r
        if t_s != self._t_s:
            self._dirty = True
        return True


class ScanRelayFleet:
    """Every follower's `ScanRelayNode` of one run, rounds in lockstep (the Monte Carlo's
    driver, as `fleetnode.FleetTracks` is for the fusion of tracks).

    `delivered(sender, receiver, t_s) -> bool` says whether a message arrives (None: all
    do); `scanned(uav, t_s) -> bool` whether the follower had a scan (None: all had)."""

    def __init__(self, nodes: Sequence[ScanRelayNode], rounds: int,
                 delivered: Callable[[int, int, float], bool] | None = None,
                 scanned: Callable[[int, float], bool] | None = None):
        if rounds < 1:
            raise ValueError(f"the relay of scans needs >= 1 round, got {rounds}")
        self.nodes = {node.uav: node for node in nodes}
        self.rounds = rounds
        self.delivered = delivered
        self.scanned = scanned

    def step(self, t_s: float, scans: Sequence[Scan] | None = None
             ) -> list[tuple[Track, ...]]:
        """Each follower's confirmed tracks after the step of `t_s`; `scans`: each
        follower's scan, in the order the nodes were given."""
        if scans is None:
            raise ValueError("the relay of scans steps on the followers' scans")
        ok = self.delivered or (lambda s, r, t: True)
        seen = self.scanned or (lambda u, t: True)
        msgs = {u: node.begin(t_s, scan if seen(u, t_s) else None)
                for (u, node), scan in zip(self.nodes.items(), scans, strict=True)}
        for stage in range(1, self.rounds + 1):
            msgs = {u: node.combine(stage, [msgs[j] for j in node.neighbours
                                            if j in msgs and ok(j, u, t_s)])
                    for u, node in self.nodes.items()}
        return [node.final() for node in self.nodes.values()]

    def events(self, uav: int) -> list[FdiEvent]:
        return self.nodes[uav].events
