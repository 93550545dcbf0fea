"""What the browser view takes from a telemetry message (pure): `state_ok`, the schema's
``state`` entry written out for speed, and `out_of_range`, the physical limits on the
numbers a schema-valid message gives the view.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from typing import Any

from fleettrack.telemetry.schema import load_schema

POSITION_LIMIT_M = 1e7
"""Largest coordinate (m; m/s for velocities) the view takes from a state or the truth:
10,000 km, beyond any fleet's area. Finite is not enough: with x = 1e300 the squared
error, so the RMSE, is infinite, and no frame holding it can be sent as JSON."""
VARIANCE_LIMIT = POSITION_LIMIT_M ** 2
"""Largest covariance entry (m^2) the view takes; the diagonal must not be negative."""
TIME_LIMIT_S = 1e9
"""Largest simulation time (s, about 30 years) the view takes."""
NUMBER_LIMIT = 2.0 ** 53
"""Largest other number (wall-clock times, link health, counters) the view takes: the
largest integer a page's JavaScript holds exactly."""


# What `state_ok` checks, read from the schema's `state` entry (the one definition):
_DEFS = load_schema()["$defs"]
_STATE = _DEFS["state"]["properties"]
_STATE_KEYS = frozenset(_STATE)
_STATE_REQUIRED = tuple(_DEFS["state"]["required"])
_VERDICT_KEYS = frozenset(_DEFS["verdict"]["properties"])
_VERDICTS = frozenset(_DEFS["verdict"]["properties"]["kind"]["enum"])
_UAV = (_DEFS["uav_id"]["minimum"], _DEFS["uav_id"]["maximum"])
_PEER = (_DEFS["peer_id"]["minimum"], _DEFS["peer_id"]["maximum"])
_VECTOR = (_DEFS["vector"]["minItems"], _DEFS["vector"]["maxItems"])
_P_ROWS = (_STATE["P"]["minItems"], _STATE["P"]["maxItems"])
_POINT = (_STATE["pos_m"]["minItems"], _STATE["pos_m"]["maxItems"])
_LINK_KEY = re.compile(_STATE["link"]["propertyNames"]["pattern"])  # searched, as the schema


def _num(v: Any) -> bool:
    return (type(v) is float and math.isfinite(v)) or type(v) is int


def _int_in(v: Any, lo: int, hi: int) -> bool:
    return type(v) is int and lo <= v <= hi


def _vector(v: Any, lo: int = _VECTOR[0], hi: int = _VECTOR[1]) -> bool:
    return type(v) is list and lo <= len(v) <= hi and all(_num(e) for e in v)


def state_ok(obj: Any) -> bool:
    """Whether `obj` is a valid ``state`` message: the schema's rules written out, about
    ten times quicker than `validate("state", ...)` (pinned to it by the tests). The view
    checks every state with it: at x10 a fleet of 8 publishes 800 a second."""
    if type(obj) is not dict or not _STATE_KEYS.issuperset(obj):
        return False
    if any(k not in obj for k in _STATE_REQUIRED):
        return False
    if obj["v"] != 1 or not _int_in(obj["uav"], *_UAV):  # const as the validator reads it
        return False
    if type(obj["seq"]) is not int or obj["seq"] < 0 or not _num(obj["t_s"]):
        return False
    if "sent_unix_s" in obj and not _num(obj["sent_unix_s"]):
        return False
    P = obj["P"]
    if not _vector(obj["x"]) or type(P) is not list or not _P_ROWS[0] <= len(P) <= _P_ROWS[1] or \
            not all(_vector(row) for row in P):
        return False
    for key in ("pos_m", "slot_m"):
        if key in obj and not _vector(obj[key], *_POINT):
            return False
    fdi = obj["fdi"]
    if type(fdi) is not list:
        return False
    for v in fdi:
        if type(v) is not dict or not _VERDICT_KEYS.issuperset(v) or "kind" not in v or \
                "subject" not in v:
            return False
        if type(v["kind"]) is not str or v["kind"] not in _VERDICTS or \
                not _int_in(v["subject"], *_UAV):
            return False
        if ("peer" in v and not _int_in(v["peer"], *_PEER)) or \
                ("since_t_s" in v and not _num(v["since_t_s"])):
            return False
    heard = obj["heard"]
    if type(heard) is not list or not all(_int_in(h, *_UAV) for h in heard):
        return False
    link = obj["link"]
    if type(link) is not dict:
        return False
    for key, health in link.items():
        if not _LINK_KEY.search(key) or type(health) is not dict:
            return False
        for name, value in health.items():
            if not _num(value):
                return False
            if name == "age_s" and value < 0 or name == "loss" and not 0 <= value <= 1:
                return False
    counters = obj["counters"]
    return type(counters) is dict and all(type(c) is int and c >= 0 for c in counters.values())


def _beyond(values: Any, limit: float) -> float | None:
    """The first of `values` (numbers, already checked finite) beyond +-`limit`, else None."""
    return next((v for v in values if abs(v) > limit), None)


def out_of_range(message: str, obj: Mapping[str, Any]) -> str | None:
    """Why a schema-valid message holds a number beyond what is physical (see the limits
    above), one line; None when every number it gives the view is in range."""
    what: list[tuple[str, Any, float]] = [("t_s", (obj.get("t_s", 0.0),), TIME_LIMIT_S),
                                          ("sent_unix_s", (obj.get("sent_unix_s", 0.0),),
                                           NUMBER_LIMIT)]
    if message == "state":
        P = obj["P"]
        negative = next((i for i, row in enumerate(P) if i < len(row) and row[i] < 0), None)
        if negative is not None:
            return f"P[{negative}][{negative}] = {P[negative][negative]:g}: a negative variance"
        what += [("x", obj["x"], POSITION_LIMIT_M),
                 ("P", (v for row in P for v in row), VARIANCE_LIMIT),
                 ("pos_m", obj.get("pos_m", ()), POSITION_LIMIT_M),
                 ("slot_m", obj.get("slot_m", ()), POSITION_LIMIT_M),
                 ("fdi since_t_s", (v.get("since_t_s", 0.0) for v in obj["fdi"]), TIME_LIMIT_S),
                 ("link", (h for health in obj["link"].values() for h in health.values()),
                  NUMBER_LIMIT),
                 ("counters", obj["counters"].values(), NUMBER_LIMIT)]
    elif message == "truth":
        what += [("x_m", obj["x_m"], POSITION_LIMIT_M),
                 ("v_mps", obj.get("v_mps", ()), POSITION_LIMIT_M)]
    for name, values, limit in what:
        bad = _beyond(values, limit)
        if bad is not None:
            shown = f"{bad:g}" if isinstance(bad, float) else \
                f"an integer of {bad.bit_length()} bits"
            return f"{name} holds {shown}, beyond the physical limit {limit:g}"
    return None
