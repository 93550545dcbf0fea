"""The wire forms of the fusion rules' own round messages: one registry every consumer reads.

A rule whose round messages are Estimates or Contributions flies as FLEET_ESTIMATEs (the
codec's `encode_estimate`) and has no entry here. A rule with a message of its own
declares its wire form in its folder, `fleettrack/rules/NAME/wire.py`, as `WIRE`, a
`RoundWire`: the dialect's message its parts travel in, the core's message it carries,
and the hooks that cut a message into parts, read a part without pymavlink, put the
parts together again and count their bytes. The codec (its light decoders and
`encode_round`), the companion, the recorders (`tools/rerun.py`, `evaluation.runlog`),
the reference's radio and the radio budget look a form up here (`by_id`, `of_message`,
`of_rule`), never by a rule's module. Every rule of `fleettrack.rules.RULES` with a
`wire` module is in the registry; tests/test_rules.py holds each form to its dialect.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleettrack.mavlink import framing


@dataclass(frozen=True, slots=True)
class RoundWire:
    """One rule's wire form: its parts' MAVLink message and the hooks the consumers call."""

    rule: str
    """Its rule's name (`fleettrack.rules.RULES`): a receiver's counters begin with it
    (`<rule>_malformed`, `<rule>_incomplete`, ...)."""
    msgid: int
    """The dialect's id of the message one part is (`fleettrack.xml`)."""
    message: type
    """The core's round message it carries: `encode_round` picks the form by its type."""
    payloads: Callable[[Any, float], list[bytes]]
    """(message, dt_s) -> its parts' payloads, in order; ValueError for what does not fit."""
    from_parts: Callable[[Sequence[Any], int, float], Any]
    """(a message's whole set of parts, fleet size, dt_s) -> the message (each part a light
    frame or pymavlink's message); ValueError if they cannot be one in that fleet."""
    light: Callable[[bytes, bool], Any]
    """(one whole frame, signed) -> the part as a `frames.LightFrame`; FrameError if bad."""
    part_bytes: Callable[[Any], int]
    """A received part's unsigned frame length, from its fields (as a recorder counts)."""
    largest_round_bytes: Callable[[int, np.ndarray, int, int], int]
    """(n, hops, rounds, lags) -> the bytes of the largest round message (`fusion.budget`)."""

    @property
    def name(self) -> str:
        """The part's MAVLink message name ("FLEET_RELAY")."""
        name: str = framing.LAYOUTS[self.msgid].cls.msgname
        return name

    @property
    def layout(self) -> framing.Layout:
        """The part's wire layout (`framing.LAYOUTS`), which the codec frames payloads in."""
        return framing.LAYOUTS[self.msgid]


@functools.cache
def _registry() -> tuple[RoundWire, ...]:
    """Each rule's `wire.WIRE`, for the rules of `fleettrack.rules.RULES` with a wire module."""
    from importlib import import_module, util

    from fleettrack.rules import RULES

    out = []
    for name in RULES:
        if util.find_spec(f"fleettrack.rules.{name}.wire") is None:
            continue
        wire = getattr(import_module(f"fleettrack.rules.{name}.wire"), "WIRE", None)
        if not isinstance(wire, RoundWire) or wire.rule != name:
            raise ValueError(f"fleettrack/rules/{name}/wire.py: WIRE must be a RoundWire "
                             f"of rule {name!r}, got {wire!r}")
        if wire.msgid not in framing.LAYOUTS:
            raise ValueError(f"fleettrack/rules/{name}/wire.py: message id {wire.msgid} is "
                             f"not in the dialect (fleettrack.xml)")
        out.append(wire)
    return tuple(out)


def forms() -> tuple[RoundWire, ...]:
    """Every rule's wire form, in `fleettrack.rules.RULES` order."""
    return _registry()


def by_id() -> dict[int, RoundWire]:
    """Every wire form by its part's message id."""
    return {w.msgid: w for w in _registry()}


def of_message(msg: object) -> RoundWire | None:
    """The wire form that carries round message `msg` (None: a FLEET_ESTIMATE's)."""
    for w in _registry():
        if isinstance(msg, w.message):
            return w
    return None


def of_rule(rule: str) -> RoundWire | None:
    """Rule `rule`'s wire form (None: its round messages are FLEET_ESTIMATEs)."""
    for w in _registry():
        if w.rule == rule:
            return w
    return None
