"""The hub's routing and the lockstep barrier, as one pure object: estimates in, actions out.

Every follower-to-follower FLEET_ESTIMATE passes the hub, where the link
emulator decides whether and when it reaches each neighbour (of the graph in force) (a `match` on
`Deliver` / `Drop`). In lockstep the clock waits, each step, for every
member's final estimate (`complete`); a round's inputs to one follower are
held until all of them are decided and leave together; a follower that can
wait for a dropped or absent neighbour's message gets a FLEET_SYNC once the
whole stage is routed. A member that misses `MISSES_TO_DROP` barriers in a
row is no longer waited for.

On a range topology (`spec.dynamic`) the shell gives `begin_step` the
autopilots' positions and the hub decides the step's graph in force from them
(`topology.split_in_range`): the slot graph's links between followers within
range. A message on a slot link out of range carries nothing: it is counted
(`drops["range"]`, apart from loss and CN), not recorded (the step's FLEET_LINKS
say it), and not waited for. A pair within range that the slot graph does not
link (autopilots taking off from elsewhere, a follower astray) is ignored and
counted (`extra_pairs`, pair-steps): the slot graph bounds the links, as it
bounds the link arrays of the Monte Carlo engine. `links(uav)` is what follower
`uav` is told before its tick (FLEET_LINKS): its neighbours in force and their
degrees.

A relay round message comes in parts (FLEET_RELAY): `route_part` holds them until the
message is whole and routes it as one. The shell feeds `begin_step`, `route` (or
`route_part`) and `end_step`, and carries out the
actions (with a scenario's `[radio]`, `core.radio` decides each sender's message once, in
model time: a message its queue drops or that would arrive after its round is a `Drop`,
"queue" or "late"): `Forward` (now, or after `delay_s`), `Dropped` (record it), `Sync`
(send FLEET_SYNC to `dsts`); finals of this step ride with the next tick
(`take_held`).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleettrack.core.link import Deliver, Drop, LinkEmulator, LiveFaults, step_index
from fleettrack.core.radio import RadioLink
from fleettrack.core.topology import split_in_range
from fleettrack.core.types import FINAL_STAGE
from fleettrack.mavlink.codec import RelayAssembler
from fleettrack.mavlink.framing import MSG_FLEET_ESTIMATE, MSG_FLEET_RELAY

MISSES_TO_DROP = 3
"""A follower that misses this many step barriers in a row is no longer waited for."""


LOCKSTEP_TOLD_EVERY = 10
"""A lockstep hub says so to each follower on its first tick and every this many steps."""


@dataclass(frozen=True, slots=True)
class Forward:
    dst: int
    raw: bytes
    delay_s: float = 0.0


@dataclass(frozen=True, slots=True)
class Dropped:
    t_s: float
    src: int
    dst: int
    stage: int
    reason: str
    msgid: int = MSG_FLEET_ESTIMATE  # the dropped message's (FLEET_RELAY: a whole one)


@dataclass(frozen=True, slots=True)
class Sync:
    stage: int
    dsts: tuple[int, ...]
    delay_s: float


Action = Forward | Dropped | Sync

_RELEASED: list[bytes | None] = []
"""Marks a follower's round inputs as sent: later ones go straight through."""


class Hub:
    def __init__(self, n: int, link: LinkEmulator, dt_s: float, lockstep: bool = True,
                 radio: RadioLink | None = None):
        self.n = n
        self.link = link
        self.radio = radio  # a scenario's [radio]: capacity, queue, lateness (core.radio)
        self.dt_s = dt_s
        self.lockstep = lockstep
        self.slots = link.graph
        self.ring = {i: link.graph.neighbours(i) for i in range(1, n + 1)}  # the graph's
        # the links in force this step (a range topology: from the positions; else the graph)
        self.in_force = {i: frozenset(nb) for i, nb in self.ring.items()}
        self._degree = {i: len(nb) for i, nb in self.ring.items()}
        self._edges = link.graph.edges()
        self.links_changed = 0  # slot links that went out of range or came back, summed
        self.graph_changes = 0  # steps whose graph in force differs from the step before
        self.extra_pairs = 0  # pair-steps within range without a slot link (ignored)
        self.joined: dict[int, float] = {}
        self._told: set[int] = set()  # followers told the hub is lockstep
        self.missed: Counter[int] = Counter()
        self.drops: Counter[str] = Counter()
        self.forwarded = 0
        self.step = -1
        self.members: set[int] = set()
        self.finals: set[int] = set()
        self._held: dict[int, list[bytes]] = {}
        self._stage_seen: dict[int, set[int]] = {}
        self._stage_synced: set[int] = set()
        self._stage_dropped: dict[int, set[int]] = {}
        self._expected: dict[int, int] = {}
        self._inputs: dict[tuple[int, int], list[bytes | None]] = {}
        self.parts = RelayAssembler()  # FLEET_RELAY parts, until a message is whole

    @classmethod
    def for_run(cls, scenario: Any, link_ok: Any, seed: int, live: LiveFaults,
                lockstep: bool = True) -> Hub:
        """The hub of one run of `scenario` (`link_ok`: the run's precomputed link decisions)."""
        link = LinkEmulator(link_ok, scenario.n_uavs, scenario.fusion.rounds,
                            scenario.links.latency_ms / 1e3, scenario.links.jitter_ms / 1e3,
                            seed=seed, live=live, graph=scenario.graph)
        radio = None
        if scenario.radio is not None:
            g = scenario.graph
            degrees = np.array([len(g.neighbours(i)) for i in range(1, scenario.n_uavs + 1)])
            radio = RadioLink(scenario.radio, degrees, scenario.dt_s, scenario.fusion.rounds)
        return cls(scenario.n_uavs, link, scenario.dt_s, lockstep, radio)

    def join(self, uav: int, t_s: float) -> bool:
        """A follower's first heartbeat; True if it is new."""
        if not 1 <= uav <= self.n or uav in self.joined:
            return False
        self.joined[uav] = t_s
        return True

    @property
    def dynamic(self) -> bool:
        return self.slots.spec.dynamic

    def _set_positions(self, positions: Any) -> None:
        """A range topology: the graph in force from the autopilots' positions."""
        graph, extra = split_in_range(self.slots, np.asarray(positions, dtype=np.float64))
        self.extra_pairs += len(extra)
        edges = graph.edges()
        changed = len(edges ^ self._edges)
        if changed:
            self.links_changed += changed
            self.graph_changes += 1
            self._edges = edges
            self.in_force = {i: frozenset(graph.neighbours(i)) for i in self.ring}
            self._degree = {i: len(graph.neighbours(i)) for i in self.ring}

    def tells_lockstep(self, uav: int) -> bool:
        """Whether follower `uav`'s tick of this step is to carry the lockstep announcement
        (a FLEET_SYNC of the last step's finals, all routed when a tick goes out): on its
        first tick and every `LOCKSTEP_TOLD_EVERY` steps after, so a companion that
        started or restarted keeps the round timer off (it only guards against a dead hub)
        from then on, before a round of its can time out where nothing was dropped."""
        if not self.lockstep:
            return False
        first = uav not in self._told
        self._told.add(uav)
        return first or self.step % LOCKSTEP_TOLD_EVERY == 0

    def links(self, uav: int) -> dict[int, int] | None:
        """Follower `uav`'s neighbours in force, in slot order, each with its degree (what
        it is told before its tick); None on a fixed graph (nothing to tell)."""
        if not self.dynamic:
            return None
        nb = self.in_force[uav]
        return {j: self._degree[j] for j in self.ring[uav] if j in nb}

    def begin_step(self, k: int, positions: Any = None) -> None:
        """Step k begins; `positions` ((n, 2) east/north metres, follower 1 first): where
        the autopilots are, which a range topology's links follow (else unused)."""
        if positions is not None and self.dynamic:
            self._set_positions(positions)
        self.step = k
        self.finals = set()
        self._stage_seen = {}
        self._stage_synced = set()
        self._stage_dropped = {}
        self.members = {i for i in self.joined if self.missed[i] < MISSES_TO_DROP}
        self._expected = {i: sum(j in self.members for j in self.in_force[i])
                          for i in range(1, self.n + 1)}
        self._inputs = {}

    @property
    def complete(self) -> bool:
        """Every member's final estimate of this step is in."""
        return self.members <= self.finals

    def end_step(self) -> list[int]:
        """Count the members that missed this step; the ones that just dropped out."""
        dropped = []
        for i in self.members:
            if i in self.finals:
                self.missed[i] = 0
            else:
                self.missed[i] += 1
                if self.missed[i] == MISSES_TO_DROP:
                    dropped.append(i)
        return dropped

    def take_held(self, dst: int) -> list[bytes]:
        return self._held.pop(dst, [])

    def route(self, src: int, uav_id: int, stage: int, time_usec: int, raw: bytes,
              t_s: float, msgid: int = MSG_FLEET_ESTIMATE) -> list[Action] | None:
        """Route one estimate from system `src`; None if it is foreign (dropped, counted)."""
        if uav_id != src or src not in self.ring:
            self.drops["foreign"] += 1
            return None
        out: list[Action] = []
        step = step_index(time_usec / 1e6, self.dt_s)
        if stage == FINAL_STAGE and step == self.step:
            self.finals.add(src)
            self.missed[src] = 0
        this_step = self.lockstep and step == self.step
        this_round = this_step and stage != FINAL_STAGE
        reach = self.in_force[src]
        radio = self.radio
        # the radio: the sender's queue decides the message once, for every link it goes on
        aired = None if radio is None else radio.offer(src, step, stage, len(raw))
        for dst in self.ring[src]:
            if dst not in reach:  # out of range: nothing reaches it, nobody waits for it
                self.drops["range"] += 1
                continue
            decision = self.link.decide(src, dst, stage, step)
            if aired == "queue":  # never on the air: not lost on it either
                decision = Drop(aired)
            elif radio is not None:
                radio.carried(src, dst, len(raw))
                if aired is not None and isinstance(decision, Deliver):
                    decision = Drop(aired)  # late (one the link lost is lost)
            match decision:
                case Deliver(delay_s=delay):
                    self.forwarded += 1
                    if delay > 0:
                        out.append(Forward(dst, raw, delay))
                    elif this_step and stage == FINAL_STAGE:
                        # needed only when the next step begins: it rides with the next tick
                        self._held.setdefault(dst, []).append(raw)
                    elif this_round:
                        self._input(stage, dst, raw, out)
                    else:
                        out.append(Forward(dst, raw))
                case Drop(reason=reason):
                    if this_round:
                        self._stage_dropped.setdefault(stage, set()).add(dst)
                        self._input(stage, dst, None, out)
                    self.drops[reason] += 1
                    out.append(Dropped(time_usec / 1e6, src, dst, stage, reason, msgid))
        if this_round:
            # after this message's forwards: tell everyone once the whole stage is routed
            self._stage_routed(step, stage, src, t_s, out)
        return out

    def route_part(self, src: int, part: Any, raw: bytes, t_s: float) -> list[Action] | None:
        """One FLEET_RELAY part from system `src`: held until its message is whole, which is
        then routed as one message (`route`: one link decision per neighbour, so a message
        is delivered or lost whole, as in the core); its parts travel back to back."""
        if part.uav_id != src or src not in self.ring:
            self.drops["foreign"] += 1
            return None
        whole = self.parts.add(src, part.time_usec, part.stage, part.part, part.parts, raw)
        if whole is None:
            return []
        return self.route(src, src, part.stage, part.time_usec, b"".join(whole), t_s,
                          MSG_FLEET_RELAY)

    def _input(self, stage: int, dst: int, raw: bytes | None, out: list[Action]) -> None:
        """One of `dst`'s inputs of this round is decided (`raw` None: dropped).

        A follower fuses a round once it has all its neighbours' messages, so they
        wait here and leave together as soon as the last one is decided.
        """
        key = (stage, dst)
        held = self._inputs.get(key)
        if held is None:
            held = self._inputs[key] = []
        elif held is _RELEASED:
            if raw is not None:
                out.append(Forward(dst, raw))
            return
        held.append(raw)
        if len(held) >= self._expected[dst]:
            self._release(key, out)

    def _release(self, key: tuple[int, int], out: list[Action]) -> None:
        held = self._inputs.get(key)
        if held is None or held is _RELEASED:
            return
        self._inputs[key] = _RELEASED
        for raw in held:
            if raw is not None:
                out.append(Forward(key[1], raw))

    def _stage_routed(self, step: int, stage: int, src: int, t_s: float,
                      out: list[Action]) -> None:
        if step != self.step:
            return
        seen = self._stage_seen.setdefault(stage, set())
        seen.add(src)
        members = self.members
        if stage in self._stage_synced or not members <= seen:
            return
        self._stage_synced.add(stage)
        for key in [k for k in self._inputs if k[0] == stage]:
            self._release(key, out)
        # only followers that may be waiting: one of their messages was dropped, or a
        # neighbour is not (or no longer) among the followers the clock waits for
        waiting = set(self._stage_dropped.get(stage, ()))
        waiting |= {i for i in self.joined if any(j not in members for j in self.in_force[i])}
        waiting &= set(self.joined)
        if waiting:
            out.append(Sync(stage, tuple(sorted(waiting)),
                            self.link.latency_s + self.link.jitter_s))


class DirectHub(Hub):
    """The hub of a fleet on direct links (`--links direct`): the companions reach each
    other themselves, so it forwards nothing (`forwarded` stays 0) and tells no links in
    force and no lockstep (no FLEET_LINKS, no FLEET_SYNC). What reaches it is each
    follower's final estimate, a copy for the record, which keeps the lockstep barrier:
    the clock waits, each step, for every member's final as before. A round message
    that reaches it anyway is counted (`drops["not_forwarded"]`) and goes nowhere."""

    def begin_step(self, k: int, positions: Any = None) -> None:
        super().begin_step(k)  # no positions: the links in force are the companions' own

    def links(self, uav: int) -> dict[int, int] | None:
        return None

    def tells_lockstep(self, uav: int) -> bool:
        return False

    def route(self, src: int, uav_id: int, stage: int, time_usec: int, raw: bytes,
              t_s: float, msgid: int = MSG_FLEET_ESTIMATE) -> list[Action] | None:
        if uav_id != src or src not in self.ring:
            self.drops["foreign"] += 1
            return None
        if stage != FINAL_STAGE:
            self.drops["not_forwarded"] += 1
        elif step_index(time_usec / 1e6, self.dt_s) == self.step:
            self.finals.add(src)
            self.missed[src] = 0
        return []

    def route_part(self, src: int, part: Any, raw: bytes, t_s: float) -> list[Action] | None:
        self.drops["not_forwarded"] += 1
        return []


HUBS: dict[str, type[Hub]] = {"hub": Hub, "direct": DirectHub}
"""The simulator's hub for each kind of neighbour links (`--links`)."""
