"""Decentralized fusion of track sets: each follower's tracks, its neighbours', one picture.

Pure: data and time in, tracks out. A `TrackFusion` is one follower's side of one step:

  1. `begin(t_s, tracks)`: the follower's tracker has updated its tracks with its own
     scan (`LocalTrack`: the posterior, the prediction it came from, the detection it
     used). Each track becomes an entry of the first message (`TrackSetMessage`): its
     information contribution (the rule's), a weight 1 (this follower holds it), its
     fleet id, and the estimate the neighbours associate it by.
  2. `combine(stage, messages)`, once per round: the neighbours' entries are matched to
     the own ones by track-to-track association (`t2t`: a Mahalanobis gate and one
     optimal assignment) the first time an entry's label is seen, and by label after
     (a label names one entry across the fleet for the step). A confirmed entry that
     matches none of the own is adopted: the follower joins its consensus from zero
     information and weight 0, as a follower that does not see the target holds
     nothing of it. Then, per entry, one consensus step over the graph's weights
     (Metropolis-Hastings) on (information, weight, support), min-consensus on the id.
  3. `final()`: the step's tracks, from the consensus state by the rule.

The rules (`TRACK_RULES`), the single-target rules carried over track by track:
  - `icf`: the contribution of a track held with a prior is the posterior's information
    less (1 - 1/N) of the prior's, i.e. the prior / N plus what the own detection added
    (the information of an update: exact for a Kalman update, approximate for JPDA's
    mixture); a track born this step, its detection plus 1/N of the initiation's prior
    (its velocity's). The final
    information is N times the consensus average: the prior once (all followers predict
    the same fused track, as they feed the result back to their trackers) plus every
    follower's detection. A follower that does not hold a track adds zero, so a track
    held by h < N followers gets h / N of its prior: conservative, not overconfident.
  - `ci`: consensus on the posteriors' information, divided by the consensus weight:
    the average of the holders' information, the equal-weight covariance intersection
    as the rounds converge (Battistelli & Chisci's consensus on information); consistent
    whatever the cross-correlation, more conservative.
  The relay does not carry over track by track: its observations carry the target's
  identity. Relaying the scans themselves, each receiver associating them in its own
  tracker, is `scanrelay`, the fleet's other design (docs/multitarget.md compares the
  two). Lost messages keep the single-target meaning: the weight of a link not heard
  stays with the receiver.

Fleet ids: a track's id is the oldest id among the entries it was associated with (the
one first confirmed; at equal age the smallest), spread by min-consensus over the
rounds, so that a follower confirming a target late does not rename it, and remembered
for the follower's own track ids from step to step; with a connected graph and enough
rounds every follower reports the same id for the same target. Track ids must be unique
across the fleet when a tracker makes them (e.g. uav * 1_000_000 + a counter).

FDI (`MultiTargetFdi`): LOC (no scan for longer than a timeout) and CN (no message from a
neighbour for longer than a timeout) are the `fdi.TimeoutDetector`s of the single-target
follower; a SENSOR fault is a neighbour whose detections stop falling inside the gate of
the follower's confirmed tracks (`ClutterTest`): a sensor that reports only clutter.
A neighbour so flagged is heard no more: its entries are ignored until it clears.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from fleettrack.core import fusion
from fleettrack.core.fdi import TimeoutDetector
from fleettrack.core.multitarget import t2t
from fleettrack.core.multitarget.types import Track, TrackStatus
from fleettrack.core.types import FloatArray

Label = tuple[int, int]
"""(uav, index): the follower that first sent an entry this step, and its index there."""


@dataclass(frozen=True, slots=True, eq=False)
class LocalTrack:
    """One of a follower's tracks after its own scan, as its tracker hands it over.

    `prior` is the prediction the tracker updated (None: born this step; then
    `birth_information`, (v, V), is what the initiation assumed beyond the detection,
    e.g. its velocity prior, which the fleet counts once, not once per follower);
    `detection` the own detection it used, (z, R), None when it used none (a miss,
    or no scan)."""

    track: Track
    prior: tuple[FloatArray, FloatArray] | None = None
    detection: tuple[FloatArray, FloatArray] | None = None
    birth_information: tuple[FloatArray, FloatArray] | None = None


@dataclass(frozen=True, slots=True, eq=False)
class TrackEntry:
    """One track in a round message.

    `x`, `P`: the estimate it is associated by (its holder's posterior, the same in every
    round of the step); `values`: the packed information (`fusion.pack_information`)
    the rounds average; `weight`: 1 at a holder, 0 at a follower that adopted it,
    averaged the same way; `detection`: (z_e, z_n, R_ee, R_en, R_nn) of the sender's
    own detection on this track, in the first round only."""

    label: Label
    fleet_id: int
    confirmed: bool
    x: FloatArray
    P: FloatArray
    values: tuple[float, ...]
    weight: float
    support: float = 0.0
    """The consensus average of 1 at a follower that used a detection on it this step,
    0 elsewhere: the fraction of the fleet that sees it (p_D for a target every sensor
    covers, about 1/N at the holder of a track that only one follower's clutter made)."""
    detection: tuple[float, float, float, float, float] | None = None
    since_s: float = math.inf
    """When the fleet id was first confirmed (inf: not yet): the older id wins."""


@dataclass(frozen=True, slots=True, eq=False)
class FusedTrack:
    """A fused track; `local_id`: the own tracker's id for it (None: adopted);
    `support`: the fraction of the fleet that detected it this step (`TrackEntry`)."""

    track: Track
    local_id: int | None
    support: float
    since_s: float = math.inf
    """When its fleet id was first confirmed."""


@dataclass(frozen=True, slots=True, eq=False)
class TrackSetMessage:
    """A follower's round message: every track it fuses this step."""

    uav: int
    t_s: float
    stage: int
    entries: tuple[TrackEntry, ...]


class TrackRule(Protocol):
    name: str

    def contribution(self, post: tuple[FloatArray, FloatArray],
                     prior: tuple[FloatArray, FloatArray] | None,
                     n: int) -> tuple[FloatArray, FloatArray]:
        """(v, V): the information the follower puts into the consensus for a track,
        from its posterior (x, P) and its prior's information (v, V), None: none."""
        ...

    def final(self, v: FloatArray, V: FloatArray, weight: float,
              n: int) -> tuple[FloatArray, FloatArray] | None:
        """(x, P) from the consensus state; None when it holds no usable information."""
        ...


def _estimate(v: FloatArray, V: FloatArray) -> tuple[FloatArray, FloatArray] | None:
    if not np.all(np.isfinite(V)) or np.any(np.linalg.eigvalsh(fusion.symmetrize(V)) <= 0):
        return None
    return fusion.from_information(v, V)


class TrackICF:
    """Information-weighted consensus, track by track (see the module)."""

    name = "icf"

    def contribution(self, post: tuple[FloatArray, FloatArray],
                     prior: tuple[FloatArray, FloatArray] | None,
                     n: int) -> tuple[FloatArray, FloatArray]:
        v, V = fusion.to_information(*post)
        if prior is None:
            return v, V
        vp, Vp = prior
        keep = 1.0 - 1.0 / n
        return v - keep * vp, V - keep * Vp

    def final(self, v: FloatArray, V: FloatArray, weight: float,
              n: int) -> tuple[FloatArray, FloatArray] | None:
        return _estimate(n * v, n * V)


class TrackCI:
    """Consensus on information: the holders' average information (see the module)."""

    name = "ci"

    def contribution(self, post: tuple[FloatArray, FloatArray],
                     prior: tuple[FloatArray, FloatArray] | None,
                     n: int) -> tuple[FloatArray, FloatArray]:
        return fusion.to_information(*post)

    def final(self, v: FloatArray, V: FloatArray, weight: float,
              n: int) -> tuple[FloatArray, FloatArray] | None:
        if not weight > 0.0:
            return None
        return _estimate(v / weight, V / weight)


TRACK_RULES: dict[str, TrackRule] = {r.name: r for r in (TrackICF(), TrackCI())}
"""Every track fusion rule by name; the names are the single-target rules' (`[fusion] rule`)."""


# -- FDI ---------------------------------------------------------------------------


@functools.lru_cache(maxsize=4096)
def binomial_cdf(k: int, n: int, p: float) -> float:
    """P(Bin(n, p) <= k)."""
    return sum(math.comb(n, i) * p**i * (1.0 - p) ** (n - i) for i in range(k + 1))


@dataclass(frozen=True, slots=True)
class MultiTargetFdiConfig:
    """`loc_timeout_s`, `cn_timeout_s`: as the single-target `FdiConfig`'s. The clutter
    test (`ClutterTest`): over the last `window` steps with evidence, the confirmed
    tracks of this follower a neighbour's detections fell in the gate of (`gate_alpha`)
    against the chances it had (one per confirmed track and step); a neighbour whose
    count is one a sensor detecting at `p_detect` reaches at most with probability
    `alpha` is a SENSOR fault, until its count's probability is above `clear_alpha`
    again (hysteresis: a sensor that still misses most stays out)."""

    loc_timeout_s: float = 0.35
    cn_timeout_s: float = 0.35
    window: int = 2
    p_detect: float = 0.9
    alpha: float = 1e-4
    clear_alpha: float = 0.05
    gate_alpha: float = 1e-3

    def __post_init__(self) -> None:
        if not self.loc_timeout_s > 0 or not self.cn_timeout_s > 0:
            raise ValueError("fdi timeouts must be > 0")
        if self.window < 1:
            raise ValueError(f"the clutter test's window must be >= 1 step, got {self.window}")
        if not 0.0 < self.p_detect <= 1.0:
            raise ValueError(f"p_detect must lie in (0, 1], got {self.p_detect}")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"the clutter test's alpha must be in (0, 1), got {self.alpha}")
        if not self.alpha <= self.clear_alpha < 1.0:
            raise ValueError(f"clear_alpha must lie in [alpha, 1), got {self.clear_alpha}")


@dataclass(slots=True)
class ClutterTest:
    """One neighbour's hits on the own confirmed tracks over the last `window` steps
    with evidence, tested against Bin(chances, p_detect): faulty when P(<= hits) <=
    alpha, healthy again when it is above clear_alpha. Every track is taken to lie in
    the neighbour's view (the fleet's sensors cover one region)."""

    window: int
    p_detect: float
    alpha: float
    clear_alpha: float
    _steps: list[tuple[int, int]] = field(default_factory=list)
    active: bool = False

    def push(self, hits: int, chances: int) -> bool | None:
        """A step's evidence (chances 0: none, e.g. no confirmed track or no message);
        returns True on onset, False on clearance, None when nothing changed."""
        if chances > 0:
            self._steps.append((hits, chances))
            if len(self._steps) > self.window:
                del self._steps[0]
        faulty = False
        if len(self._steps) == self.window:
            h = sum(s[0] for s in self._steps)
            c = sum(s[1] for s in self._steps)
            tail = binomial_cdf(h, c, self.p_detect)
            faulty = tail <= (self.clear_alpha if self.active else self.alpha)
        if faulty != self.active:
            self.active = faulty
            return faulty
        return None


@dataclass(frozen=True, slots=True)
class FdiEvent:
    """A fault's onset (`active`) or clearance at `t_s`: `kind` "LOC", "CN" or "SENSOR";
    `about` the follower it concerns (the own uav for LOC)."""

    t_s: float
    kind: str
    about: int
    active: bool


class MultiTargetFdi:
    """LOC, CN and the clutter test of one follower (see the module)."""

    def __init__(self, uav: int, neighbours: tuple[int, ...], config: MultiTargetFdiConfig,
                 t0_s: float = 0.0):
        self.uav = uav
        self.config = config
        self.loc = TimeoutDetector(config.loc_timeout_s, t0_s)
        self.cn = {j: TimeoutDetector(config.cn_timeout_s, t0_s) for j in neighbours}
        self.clutter = {j: ClutterTest(config.window, config.p_detect, config.alpha,
                                        config.clear_alpha)
                        for j in neighbours}
        self.gate = t2t.gate_threshold(config.gate_alpha)
        self.events: list[FdiEvent] = []

    def isolated(self, j: int) -> bool:
        return self.clutter[j].active

    def at_begin(self, t_s: float, scanned: bool) -> None:
        if scanned:
            self.loc.heard(t_s)
        self._note(t_s, "LOC", self.uav, self.loc.check(t_s))

    def at_end(self, t_s: float) -> None:
        """After the step's rounds: CN, on what came in during them."""
        for j, det in self.cn.items():
            self._note(t_s, "CN", j, det.check(t_s))

    def heard(self, j: int, t_s: float) -> None:
        self.cn[j].heard(t_s)

    def at_first_round(self, t_s: float, own: Sequence[TrackEntry],
                       messages: Sequence[TrackSetMessage]) -> None:
        confirmed = [(e.x, e.P) for e in own if e.confirmed]
        for m in messages:
            if m.uav not in self.clutter:
                continue
            dets = [e.detection for e in m.entries if e.detection is not None]
            hits = sum(self._inside(dets, x, P) for x, P in confirmed) if dets else 0
            self._note(t_s, "SENSOR", m.uav, self.clutter[m.uav].push(hits, len(confirmed)))

    def sensor_evidence(self, t_s: float, j: int, hits: int, chances: int) -> None:
        """Neighbour j's scan of `t_s` hit `hits` of `chances` confirmed tracks (the
        clutter test's step, for a fusion that tests the scans themselves)."""
        self._note(t_s, "SENSOR", j, self.clutter[j].push(hits, chances))

    def _inside(self, dets: Sequence[tuple[float, float, float, float, float]],
                x: FloatArray, P: FloatArray) -> bool:
        """Some detection (z, R) of `dets` lies in the gate of the track (x, P)."""
        z = [(np.array(d[:2]), np.array([[d[2], d[3]], [d[3], d[4]]])) for d in dets]
        return bool(np.any(t2t.distances(z, [(x, P)])[:, 0] <= self.gate))

    def _note(self, t_s: float, kind: str, about: int, change: bool | None) -> None:
        if change is not None:
            self.events.append(FdiEvent(t_s, kind, about, change))


# -- one follower's side of a step ---------------------------------------------------


@dataclass(slots=True)
class _Slot:
    """An own entry during a step: mutable round state."""

    label: Label
    fleet_id: int
    confirmed: bool
    x: FloatArray
    P: FloatArray
    values: FloatArray
    weight: float
    local_id: int | None  # the own tracker's id; None: adopted from a neighbour
    support: float
    since_s: float


class TrackFusion:
    """One follower's fusion of track sets, step after step (see the module).

    `weights[k]` is the consensus weight of the link to `neighbours[k]`
    (`Graph.neighbour_weights`). A tentative track the fleet's support (see
    `TrackEntry.support`) reaches `confirm_support` for is confirmed: the fleet's many
    looks of one step confirm a target as one tracker's looks over M steps do.
    `gate_floor_m2` widens the track-to-track gate (`t2t.associate`)."""

    def __init__(self, uav: int, n: int, neighbours: tuple[int, ...],
                 weights: tuple[float, ...], rule: TrackRule,
                 fdi: MultiTargetFdiConfig | None = None,
                 gate_alpha: float = t2t.DEFAULT_GATE_ALPHA, t0_s: float = 0.0,
                 confirm_support: float = 0.75, gate_floor_m2: float = 0.0):
        if len(weights) != len(neighbours):
            raise ValueError("one consensus weight per neighbour")
        self.uav, self.n, self.rule = uav, n, rule
        self.confirm_support = confirm_support
        self.gate_floor_m2 = gate_floor_m2
        self.weight_of = dict(zip(neighbours, weights, strict=True))
        self.gate = t2t.gate_threshold(gate_alpha)
        self.fdi = MultiTargetFdi(uav, neighbours, fdi or MultiTargetFdiConfig(), t0_s)
        # own track id -> (since_s, fleet id) agreed for it
        self._fleet_of: dict[int, tuple[float, int]] = {}
        self._slots: list[_Slot] = []
        self._index: dict[Label, int] = {}
        self._bound: dict[int, set[int]] = {}  # neighbour -> own slots it has an entry for
        self._t_s = 0.0
        self._dim = 0

    # the step

    def begin(self, t_s: float, tracks: Sequence[LocalTrack], scanned: bool = True
              ) -> TrackSetMessage:
        """The first message, from the tracker's tracks after the own scan (`scanned`:
        the follower had a scan this step, for LOC)."""
        self._t_s = t_s
        self.fdi.at_begin(t_s, scanned)
        self._slots, self._index, self._bound = [], {}, {j: set() for j in self.weight_of}
        detections: list[tuple[float, float, float, float, float] | None] = []
        for k, lt in enumerate(tracks):
            tr = lt.track
            prior = (fusion.to_information(*lt.prior) if lt.prior is not None
                     else lt.birth_information)
            v, V = self.rule.contribution((tr.x, tr.P), prior, self.n)
            since, fid = self._fleet_of.get(tr.track_id, (math.inf, tr.track_id))
            if since == math.inf and tr.status == TrackStatus.CONFIRMED:
                since = t_s
            label = (self.uav, k)
            self._index[label] = k
            self._slots.append(_Slot(label, fid, tr.status == TrackStatus.CONFIRMED, tr.x,
                                     tr.P, np.array(fusion.pack_information(v, V)), 1.0,
                                     tr.track_id, float(lt.detection is not None), since))
            if lt.detection is None:
                detections.append(None)
            else:
                z, R = lt.detection
                detections.append((float(z[0]), float(z[1]), float(R[0, 0]),
                                   float(R[0, 1]), float(R[1, 1])))
            self._dim = tr.x.shape[0]
        return self._message(0, detections)

    def combine(self, stage: int, messages: Sequence[TrackSetMessage]) -> TrackSetMessage:
        """One round: the neighbours' messages of round `stage - 1` that arrived; returns
        the message of round `stage`."""
        heard = [m for m in messages if m.uav in self.weight_of]
        for m in heard:
            self.fdi.heard(m.uav, m.t_s)
        if stage == 1:
            self.fdi.at_first_round(self._t_s, self._own_entries(), heard)
        heard = [m for m in heard if not self.fdi.isolated(m.uav)]
        sent_confirmed = [s.confirmed for s in self._slots]
        mapped = {m.uav: self._map(m) for m in heard}
        n_slots = len(self._slots)
        size = self._packed_size()
        new_values = [s.values.copy() for s in self._slots]
        new_weight = [s.weight for s in self._slots]
        new_support = [s.support for s in self._slots]
        zero = np.zeros(size)
        held = {s.fleet_id for s in self._slots}
        for m in heard:
            w = self.weight_of[m.uav]
            by_slot = mapped[m.uav]
            for i in range(n_slots):
                s = self._slots[i]
                e = by_slot.get(i)
                if e is not None:
                    vals, wt, sup = np.array(e.values), e.weight, e.support
                    if ((e.since_s, e.fleet_id) < (s.since_s, s.fleet_id)
                            and e.fleet_id not in held):  # one id, one own track
                        held.discard(s.fleet_id)
                        s.since_s, s.fleet_id = e.since_s, e.fleet_id
                        held.add(s.fleet_id)
                    s.confirmed = s.confirmed or e.confirmed
                elif i < len(sent_confirmed) and sent_confirmed[i]:
                    vals, wt, sup = zero, 0.0, 0.0  # it holds nothing of it (it adopts it now)
                else:  # a tentative track it does not know: it did not detect it, but its
                    new_support[i] += w * (0.0 - s.support)  # information weight stays here
                    continue
                new_values[i] += w * (vals - s.values)
                new_weight[i] += w * (wt - s.weight)
                new_support[i] += w * (sup - s.support)
        for s, vals, wt, sup in zip(self._slots, new_values, new_weight, new_support,
                                    strict=True):
            s.values, s.weight, s.support = vals, wt, sup
        return self._message(stage, None)

    def final(self) -> list[Track]:
        """The step's fused tracks (the own and the adopted), under their fleet ids."""
        return [f.track for f in self.final_tracks()]

    def final_tracks(self) -> list[FusedTrack]:
        """`final`, each track with the own tracker's id for it and whether the fleet
        supports it this step (for a tracker that takes the result back)."""
        self.fdi.at_end(self._t_s)
        out: list[FusedTrack] = []
        n = self._dim
        for s in self._slots:
            v, V = fusion.unpack_information(tuple(s.values.tolist()), n)
            est = self.rule.final(v, V, s.weight, self.n)
            confirmed = s.confirmed or s.support >= self.confirm_support
            if confirmed and s.since_s == math.inf:
                s.since_s = self._t_s
            # an adopted track lives on in the tracker under its fleet id
            self._fleet_of[s.fleet_id if s.local_id is None else s.local_id] = (s.since_s,
                                                                                 s.fleet_id)
            if est is None:
                continue
            status = TrackStatus.CONFIRMED if confirmed else TrackStatus.TENTATIVE
            out.append(FusedTrack(Track(s.fleet_id, self._t_s, est[0], est[1], status),
                                  s.local_id, s.support, s.since_s))
        return out

    @property
    def events(self) -> list[FdiEvent]:
        return self.fdi.events

    # helpers

    def _packed_size(self) -> int:
        return self._dim + self._dim * (self._dim + 1) // 2

    def _own_entries(self) -> list[TrackEntry]:
        return [TrackEntry(s.label, s.fleet_id, s.confirmed, s.x, s.P, (), s.weight,
                           s.support, since_s=s.since_s) for s in self._slots]

    def _message(self, stage: int,
                 detections: Sequence[tuple[float, float, float, float, float] | None] | None
                 ) -> TrackSetMessage:
        entries = tuple(
            TrackEntry(s.label, s.fleet_id, s.confirmed, s.x, s.P, tuple(s.values.tolist()),
                       s.weight, s.support, None if detections is None else detections[k],
                       s.since_s)
            for k, s in enumerate(self._slots))
        return TrackSetMessage(self.uav, self._t_s, stage, entries)

    def _map(self, m: TrackSetMessage) -> dict[int, TrackEntry]:
        """The neighbour's entries by the own slot each is: known labels first, the rest
        by track-to-track association against the slots it has no entry for yet;
        confirmed entries that match none are adopted."""
        bound = self._bound[m.uav]
        out: dict[int, TrackEntry] = {}
        unknown: list[TrackEntry] = []
        for e in m.entries:
            i = self._index.get(e.label)
            if i is None:
                unknown.append(e)
            elif i not in out:
                out[i] = e
                bound.add(i)
        if unknown:
            free = [i for i in range(len(self._slots)) if i not in bound and i not in out]
            assoc = t2t.associate([(e.x, e.P) for e in unknown],
                                  [(self._slots[i].x, self._slots[i].P) for i in free],
                                  self.gate, floor_m2=self.gate_floor_m2)
            for a, b in assoc.pairs:
                i = free[b]
                self._index[unknown[a].label] = i
                out[i] = unknown[a]
                bound.add(i)
            for a in assoc.unmatched_a:
                e = unknown[a]
                if not e.confirmed:
                    continue  # a tentative track stays its holder's until it confirms
                self._dim = e.x.shape[0]
                i = len(self._slots)
                self._slots.append(_Slot(e.label, e.fleet_id, True, e.x, e.P,
                                         np.zeros(self._packed_size()), 0.0, None, 0.0,
                                         e.since_s))
                self._index[e.label] = i
                out[i] = e
                bound.add(i)
        return out


def fleet_step(nodes: dict[int, TrackFusion], t_s: float,
               tracks: dict[int, Sequence[LocalTrack]], rounds: int,
               scanned: dict[int, bool] | None = None,
               delivered: object = None) -> dict[int, list[Track]]:
    """Every follower's step, rounds run in lockstep (the Monte Carlo's and the tests'
    driver). `delivered(sender, receiver, stage) -> bool` says whether a message arrives
    (None: all do); `scanned[uav]` whether the follower had a scan (LOC)."""
    if rounds < 1:
        raise ValueError(f"track fusion needs >= 1 round, got {rounds}")
    ok = delivered if callable(delivered) else (lambda s, r, k: True)
    msgs = {u: node.begin(t_s, tracks.get(u, ()), True if scanned is None else scanned[u])
            for u, node in nodes.items()}
    for stage in range(1, rounds + 1):
        msgs = {u: node.combine(stage, [msgs[j] for j in node.weight_of
                                        if j in msgs and ok(j, u, stage)])
                for u, node in nodes.items()}
    return {u: node.final() for u, node in nodes.items()}

