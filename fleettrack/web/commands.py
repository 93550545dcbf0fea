"""The page's requests (JSON over the WebSocket), checked and turned into commands (pure).

A fault button sends ``{"type": "inject", "action": "inject", "kind": "cn",
"uav": 3, "peer": 4}`` (or ``"clear"``, with ``"kind": "all"`` to clear every
fault; ``x``/``y`` for bias and drift, ``p``, ``factor``, ``duration_s`` as in
`FaultCommand`). `fault_command` makes the same validated `FaultCommand` that
``fleettrack inject`` publishes, so the simulator cannot tell the two apart.
A replay control sends ``{"type": "replay", "action": "play"|"pause"|"speed"|"seek",
"value": ...}``; `replay_request` checks it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from fleettrack.telemetry.topics import FaultCommand, FaultCommandError, new_command_id

_INT_FIELDS = ("uav", "peer")
_FLOAT_FIELDS = ("x", "y", "p", "factor", "duration_s")
REPLAY_ACTIONS = ("play", "pause", "speed", "seek")
MAX_SPEED = 1000.0


class RequestError(ValueError):
    """A request from the page does not make sense; the text says what to fix."""


def _int(name: str, value: Any) -> int | None:
    if value is None or value == "":
        return None
    try:
        number = int(value)
    except (TypeError, ValueError):
        raise RequestError(f"{name} must be an integer, got {value!r}") from None
    if isinstance(value, float) and value != number:
        raise RequestError(f"{name} must be an integer, got {value!r}")
    return number


def _float(name: str, value: Any) -> float | None:
    if value is None or value == "":
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise RequestError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise RequestError(f"{name} must be finite, got {value!r}")
    return number


def fault_command(request: Mapping[str, Any], command_id: str | None = None) -> FaultCommand:
    """The page's fault request as a validated `FaultCommand` (raise `RequestError`)."""
    action = request.get("action", "inject")
    kind = request.get("kind")
    ints = {k: _int(k, request.get(k)) for k in _INT_FIELDS}
    floats = {k: _float(k, request.get(k)) for k in _FLOAT_FIELDS}
    try:
        return FaultCommand(
            action=action, kind=kind if isinstance(kind, str) else repr(kind),
            uav=ints["uav"], peer=ints["peer"] if kind == "cn" else None,
            oneway=bool(request.get("oneway", False)),
            x=floats["x"] or 0.0 if kind in ("bias", "drift") else 0.0,
            y=floats["y"] or 0.0 if kind in ("bias", "drift") else 0.0,
            p=floats["p"] if kind == "loss" else None,
            factor=floats["factor"] if kind == "noise" else None,
            duration_s=floats["duration_s"] if action == "inject" else None,
            id=command_id or new_command_id(),
        )
    except FaultCommandError as exc:
        raise RequestError(str(exc)) from None


def describe(command: FaultCommand) -> str:
    """One line for the page's log: ``inject CN 3-4``, ``clear all``, ``inject BIAS 2 x=10``."""
    if command.kind == "all":
        return f"{command.action} all"
    who = f"{command.uav}" + (f"-{command.peer}" if command.peer is not None else "")
    extra = ""
    if command.kind in ("bias", "drift"):
        extra = " " + " ".join(f"{k}={v:g}" for k, v in (("x", command.x), ("y", command.y)) if v)
    elif command.p is not None:
        extra = f" p={command.p:g}"
    elif command.factor is not None:
        extra = f" factor={command.factor:g}"
    return f"{command.action} {command.kind.upper()} {who}{extra}"


@dataclass(frozen=True, slots=True)
class ReplayRequest:
    action: str
    value: float | None = None


def replay_request(request: Mapping[str, Any]) -> ReplayRequest:
    """A replay control from the page, checked (raise `RequestError`)."""
    action = request.get("action")
    if action not in REPLAY_ACTIONS:
        raise RequestError(f"replay action must be one of {'|'.join(REPLAY_ACTIONS)}, "
                           f"got {action!r}")
    value = _float("value", request.get("value"))
    if action in ("speed", "seek") and value is None:
        raise RequestError(f"replay {action} needs a value")
    if action == "speed" and value is not None and not 0 < value <= MAX_SPEED:
        raise RequestError(f"replay speed must be in (0, {MAX_SPEED:g}], got {value:g}")
    return ReplayRequest(action, value)
