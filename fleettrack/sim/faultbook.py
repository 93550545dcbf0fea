"""The live fault book: fault commands in, `LiveFaults` changes and records out. Pure.

Which command kinds act live, and how, is the table `LIVE_EFFECTS` (kind ->
`LiveEffect`); the kinds themselves come from the one registry
(`fleettrack.faults`). A new live fault is one registry entry plus one effect
here. The book answers (ok, reason) and lists what the simulator records:
the command (`CommandRecord`, at the command's time) and the label
(`LabelRecord` START/END, at the next step's time, the first one it changes).
Live fault indexes follow the scheduled ones.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from fleettrack.core.link import LiveFaults
from fleettrack.core.topology import Graph, TopologySpec, build
from fleettrack.core.types import FaultKind
from fleettrack.faults import BY_NAME

Key = tuple[Any, ...]


@dataclass(frozen=True, slots=True)
class CommandRecord:
    t_s: float
    inject: bool
    kind: FaultKind
    uav: int
    peer: int
    x: float
    y: float


@dataclass(frozen=True, slots=True)
class LabelRecord:
    t_s: float
    index: int
    kind: FaultKind
    start: bool
    uav: int
    peer: int
    magnitude: float
    detail: str


@dataclass(frozen=True, slots=True)
class LiveEffect:
    """How one command kind changes `LiveFaults` (`edges`: the cut links of a cn)."""

    apply: Callable[[LiveFaults, Any, frozenset[tuple[int, int]]], object]
    remove: Callable[[LiveFaults, Any, frozenset[tuple[int, int]]], object]


def _cut(live: LiveFaults, cmd: Any, edges: frozenset[tuple[int, int]]) -> None:
    live.cut |= edges


def _uncut(live: LiveFaults, cmd: Any, edges: frozenset[tuple[int, int]]) -> None:
    live.cut -= edges


LIVE_EFFECTS: dict[str, LiveEffect] = {
    "loc": LiveEffect(lambda live, cmd, e: live.loc.add(int(cmd.uav)),
                      lambda live, cmd, e: live.loc.discard(int(cmd.uav))),
    "cn": LiveEffect(_cut, _uncut),
    "bias": LiveEffect(lambda live, cmd, e: live.bias_m.__setitem__(
        int(cmd.uav), (float(cmd.x), float(cmd.y))),
        lambda live, cmd, e: live.bias_m.pop(int(cmd.uav), None)),
}
"""Command kinds the simulator applies live; the others are scheduled only."""


@dataclass
class Outcome:
    ok: bool
    reason: str = ""
    records: list[CommandRecord | LabelRecord] = field(default_factory=list)


class FaultBook:
    def __init__(self, n: int, first_index: int, live: LiveFaults | None = None,
                 graph: Graph | None = None):
        self.n = n
        self.graph = graph if graph is not None else build(TopologySpec(), n)
        self.live = live if live is not None else LiveFaults()
        self.active: dict[Key, tuple[int, Any, float]] = {}
        """Live faults now applied: key -> (fault index, command, onset s)."""
        self._next_index = first_index

    def apply(self, cmd: Any, now_s: float, onset_s: float) -> Outcome:
        """Apply a fault command (inject or clear) now; labels fall at `onset_s`."""
        if cmd.kind == "all":
            out = Outcome(True)
            keys = list(self.active)
            for k in keys:
                out.records += self._end(k, now_s, onset_s)
            out.reason = f"cleared {len(keys)} live fault(s)"
            return out
        effect = LIVE_EFFECTS.get(cmd.kind)
        if effect is None:
            return Outcome(False, f"kind: a {cmd.kind} fault cannot be applied live (only "
                                  f"{', '.join(LIVE_EFFECTS)}); schedule it in the scenario")
        a = int(cmd.uav or 0)
        if not 1 <= a <= self.n:
            return Outcome(False, f"uav: UAV {a} is not in this fleet of {self.n}")
        edges: frozenset[tuple[int, int]] = frozenset()
        cn = BY_NAME[cmd.kind].needs_peer
        if cn:
            b = int(cmd.peer or 0)
            if not 1 <= b <= self.n:
                return Outcome(False, f"peer: UAV {b} is not in this fleet of {self.n}")
            if b not in self.graph.neighbours(a):
                return Outcome(False, f"peer: UAV {a} and UAV {b} are not linked in the "
                                      f"{self.graph.spec.describe()} topology: no link to cut")
            edges = frozenset({(b, a)}) if cmd.oneway else frozenset({(a, b), (b, a)})
        if cmd.action == "clear":
            if cn:
                b = int(cmd.peer or 0)
                pair = {(a, b), (b, a)}
                keys = [k for k in self.active if k[0] == cmd.kind
                        and (k[1] == edges if cmd.oneway else k[1] <= pair)]
            else:
                keys = [k for k in self.active if k == (cmd.kind, a)]
            if not keys:
                return Outcome(False, f"no live {cmd.kind} fault on UAV {a} to clear "
                                      f"(scheduled faults cannot be cleared live)")
            out = Outcome(True)
            for k in keys:
                out.records += self._end(k, now_s, onset_s)
            return out
        key: Key = (cmd.kind, edges) if cn else (cmd.kind, a)
        if any(k == key or (cn and k[0] == cmd.kind and k[1] & edges) for k in self.active):
            return Outcome(False,
                           f"a live {cmd.kind} fault on UAV {a} is already active; clear it first")
        effect.apply(self.live, cmd, edges)
        index = self._next_index
        self._next_index += 1
        self.active[key] = (index, cmd, onset_s)
        return Outcome(True, "", [self._command(cmd, now_s, True),
                                  self._label(onset_s, index, cmd, True)])

    def _end(self, key: Key, now_s: float, onset_s: float) -> list[CommandRecord | LabelRecord]:
        index, cmd, _ = self.active.pop(key)
        LIVE_EFFECTS[cmd.kind].remove(self.live, cmd, key[1] if isinstance(key[1], frozenset)
                                      else frozenset())
        return [self._command(cmd, now_s, False), self._label(onset_s, index, cmd, False)]

    @staticmethod
    def _command(cmd: Any, t_s: float, inject: bool) -> CommandRecord:
        return CommandRecord(t_s, inject, BY_NAME[cmd.kind].kind, int(cmd.uav or 0),
                             int(cmd.peer or 0), float(cmd.x), float(cmd.y))

    @staticmethod
    def _label(t_s: float, index: int, cmd: Any, start: bool) -> LabelRecord:
        uav, peer, detail = int(cmd.uav or 0), int(cmd.peer or 0), cmd.kind
        if BY_NAME[cmd.kind].needs_peer:
            # "cn:forward" cuts uav -> peer (the scenario's direction), "cn:both" both ways
            detail = f"{cmd.kind}:forward" if cmd.oneway else f"{cmd.kind}:both"
            if cmd.oneway:  # the command's oneway cuts peer -> uav
                uav, peer = peer, uav
        magnitude = math.hypot(cmd.x, cmd.y) if BY_NAME[cmd.kind].vector else 0.0
        return LabelRecord(t_s, index, BY_NAME[cmd.kind].kind, start, uav, peer, magnitude,
                           detail)


class ScheduledLabels:
    """When a scenario's scheduled faults start and end, step by step (each once)."""

    def __init__(self, faults: tuple[Any, ...]):
        self.faults = faults
        self._on = [False] * len(faults)
        self._off = [False] * len(faults)

    def due(self, t_s: float) -> list[tuple[int, Any, bool]]:
        """(index, fault, start?) of the labels that fall at step time t_s."""
        out = []
        for idx, f in enumerate(self.faults):
            if not self._on[idx] and t_s >= f.start_s - 1e-9:
                self._on[idx] = True
                out.append((idx, f, True))
            if self._on[idx] and not self._off[idx] and t_s >= f.end_s - 1e-9:
                self._off[idx] = True
                out.append((idx, f, False))
        return out
