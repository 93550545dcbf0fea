"""The telemetry bus: topic tree and versioned JSON payloads (pure, stdlib only).

MQTT is the ground's live view of the fleet, never the flight path. Everything
here is plain data in, plain data out: no sockets, no clock reads (times come
in as arguments), so the companion, the simulator and the tools share one
definition of the wire format and tests can check it without a broker.

Topic tree (``<fleet>`` is a single topic level, default ``"default"``)::

    fleettrack/<fleet>/uav/<id>/state    per-follower state, QoS 0, ~10 Hz
    fleettrack/<fleet>/uav/<id>/event    FDI events (detected/isolated/cleared), QoS 1
    fleettrack/<fleet>/uav/<id>/status   "online"/"offline", retained; last will "offline"
    fleettrack/<fleet>/sim/truth         target ground truth, QoS 0
    fleettrack/<fleet>/sim/faults        faults active now, retained, QoS 1
    fleettrack/<fleet>/sim/status        simulator "online"/"offline", retained; last will
    fleettrack/<fleet>/sim/ack           simulator's answer to a fault command, QoS 1
    fleettrack/<fleet>/cmd/fault         fault commands to the simulator, QoS 1

Payloads are UTF-8 JSON objects, each with ``"v": 1``. The JSON Schema is
``fleettrack/schemas/telemetry-v1.json`` (one ``$defs`` entry per message
name below); `validate(name, obj)` (`fleettrack.telemetry.schema`) checks an
object against it. Units are in field names; ``t_s`` is simulation time (the one
clock of a run), ``sent_unix_s`` is the publisher's wall clock at publish time
(used for latency figures only).

``state``
    ``{"v":1, "uav":3, "seq":120, "t_s":12.0, "sent_unix_s":1.7e9,
    "x":[e, n, ve, vn], "P":[[...], ...],       # estimate, full covariance (m, m/s)
    "fdi":[{"kind":"cn", "subject":3, "peer":4, "since_t_s":10.2}],   # active verdicts
    "heard":[2, 4],                              # neighbours heard recently
    "link":{"2":{"age_s":0.1, "loss":0.02}},     # per-neighbour link health
    "counters":{"obs_rx":120, "nbr_rx":230, "bad_rx":0, "mqtt_dropped":0},
    "pos_m":[e, n], "slot_m":[e, n]}``          # optional: vehicle position, formation slot
``event``
    ``{"v":1, "uav":3, "seq":7, "t_s":20.4, "sent_unix_s":..., "event":"detected",
    "kind":"sensor", "subject":2, "peer":0, "statistic":31.5}``
    (``event`` in detected|isolated|cleared; ``kind`` in loc|cn|sensor|intermittent|process|track)
``status`` (both uav and sim)
    ``{"v":1, "status":"online", "client":"uav-3", "reason":"connected"}``
``truth``
    ``{"v":1, "t_s":12.0, "sent_unix_s":..., "x_m":[e, n], "v_mps":[ve, vn]}``
``faults``
    ``{"v":1, "t_s":20.0, "active":[{"kind":"cn", "uav":3, "peer":4}, ...]}``
    (each entry is a fault command's parameters without ``v``/``id``/``action``)
``cmd_fault``
    ``{"v":1, "id":"5f0c...", "action":"inject", "kind":"bias", "uav":2, "x":10.0, "y":0.0}``
    see `FaultCommand` for the fields each kind needs.
``ack``
    ``{"v":1, "id":"5f0c...", "ok":true, "error":null}``
"""

from __future__ import annotations

import json
import math
import re
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from fleettrack.core import limits
from fleettrack.faults import BY_NAME, COMMAND_KINDS, REGISTRY
from fleettrack.faults import VERDICT_KINDS as VERDICT_KINDS
from fleettrack.telemetry.schema import PayloadError as PayloadError
from fleettrack.telemetry.schema import load_schema as load_schema
from fleettrack.telemetry.schema import validate as validate

ROOT = "fleettrack"
VERSION = 1

MESSAGE_NAMES = ("state", "event", "status", "truth", "faults", "cmd_fault", "ack")

FAULT_KINDS = COMMAND_KINDS
"""Kinds of fault a command can inject (`clear` also accepts ``"all"``); see `fleettrack.faults`."""

EVENT_NAMES = ("detected", "isolated", "cleared")

_LEVEL_BAD = re.compile(r"[/+#\x00]")


# --------------------------------------------------------------------------- topics


@dataclass(frozen=True, slots=True)
class Topics:
    """The topic names of one fleet."""

    fleet: str = "default"

    def __post_init__(self) -> None:
        if not self.fleet or _LEVEL_BAD.search(self.fleet):
            raise ValueError(f"fleet name must be one non-empty topic level, got {self.fleet!r}")

    @property
    def base(self) -> str:
        return f"{ROOT}/{self.fleet}"

    def uav_state(self, uav: int) -> str:
        return f"{self.base}/uav/{_uav_id(uav)}/state"

    def uav_event(self, uav: int) -> str:
        return f"{self.base}/uav/{_uav_id(uav)}/event"

    def uav_status(self, uav: int) -> str:
        return f"{self.base}/uav/{_uav_id(uav)}/status"

    @property
    def sim_truth(self) -> str:
        return f"{self.base}/sim/truth"

    @property
    def sim_faults(self) -> str:
        return f"{self.base}/sim/faults"

    @property
    def sim_status(self) -> str:
        return f"{self.base}/sim/status"

    @property
    def sim_ack(self) -> str:
        return f"{self.base}/sim/ack"

    @property
    def cmd_fault(self) -> str:
        return f"{self.base}/cmd/fault"

    @property
    def everything(self) -> str:
        """Wildcard filter for every topic of the fleet (what `watch` subscribes to)."""
        return f"{self.base}/#"


@dataclass(frozen=True, slots=True)
class TopicRef:
    """What a received topic name is about: `message` is a `MESSAGE_NAMES` entry."""

    message: str
    uav: int | None = None
    source: Literal["uav", "sim", "cmd"] = "uav"


def parse_topic(topics: Topics, topic: str) -> TopicRef | None:
    """Classify a topic of `topics`' fleet; None for anything else (not ours)."""
    prefix = topics.base + "/"
    if not topic.startswith(prefix):
        return None
    parts = topic[len(prefix) :].split("/")
    if len(parts) == 3 and parts[0] == "uav" and parts[2] in ("state", "event", "status"):
        try:
            uav = int(parts[1])
        except ValueError:
            return None
        if not 1 <= uav <= 255 or str(uav) != parts[1]:
            return None
        return TopicRef(parts[2], uav, "uav")
    if len(parts) == 2 and parts[0] == "sim":
        if parts[1] in ("truth", "faults", "status", "ack"):
            return TopicRef(parts[1], None, "sim")
        return None
    if parts == ["cmd", "fault"]:
        return TopicRef("cmd_fault", None, "cmd")
    return None


def _uav_id(uav: int) -> int:
    if isinstance(uav, bool) or not isinstance(uav, int) or not 1 <= uav <= 255:
        raise ValueError(f"uav id must be an integer 1..255, got {uav!r}")
    return uav


# --------------------------------------------------------------------------- encoding


def encode(payload: Mapping[str, Any]) -> bytes:
    """Compact UTF-8 JSON; non-finite numbers are refused (JSON has none)."""
    try:
        return json.dumps(payload, separators=(",", ":"), allow_nan=False).encode()
    except ValueError as exc:
        raise PayloadError(f"payload holds a non-finite number: {exc}") from None


PAYLOAD_MAX_BYTES = 1 << 20
"""A received payload larger than this (1 MiB; a command is a few hundred bytes) is
refused unread."""


def decode(data: bytes | bytearray | str) -> dict[str, Any]:
    """Parse a received payload into a JSON object, or raise `PayloadError` (too large,
    not JSON, nested too deep, an integer of more digits than Python converts)."""
    if len(data) > PAYLOAD_MAX_BYTES:
        raise PayloadError(f"payload of {len(data)} bytes is larger than "
                           f"{PAYLOAD_MAX_BYTES} bytes")
    try:
        obj = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PayloadError(f"not JSON: {exc}") from None
    except RecursionError:
        raise PayloadError("not JSON this program reads: nested too deep") from None
    except ValueError as exc:  # an integer beyond sys.get_int_max_str_digits()
        raise PayloadError(f"not JSON this program reads: {str(exc).split(';')[0]}") from None
    if not isinstance(obj, dict):
        raise PayloadError(f"payload must be a JSON object, got {type(obj).__name__}")
    return obj


def decode_message(name: str, data: bytes | bytearray | str) -> dict[str, Any]:
    """`decode` then `validate(name, ...)`: the one call for input from the network."""
    obj = decode(data)
    validate(name, obj)
    return obj


# --------------------------------------------------------------------------- builders


def _f(name: str, value: Any) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise PayloadError(f"{name} must be finite, got {value!r}")
    return v


def _vec(name: str, values: Iterable[Any]) -> list[float]:
    return [_f(name, v) for v in values]


def state_payload(
    *,
    uav: int,
    seq: int,
    t_s: float,
    x: Sequence[float],
    P: Sequence[Sequence[float]],
    fdi: Iterable[Mapping[str, Any]] = (),
    heard: Iterable[int] = (),
    link: Mapping[int, Mapping[str, float]] | None = None,
    counters: Mapping[str, int] | None = None,
    sent_unix_s: float | None = None,
    pos_m: Sequence[float] | None = None,
    slot_m: Sequence[float] | None = None,
    tracks: Iterable[tuple[int, Sequence[float], Sequence[Sequence[float]]]] | None = None,
) -> dict[str, Any]:
    """A follower's state message. `x`/`P` may be numpy arrays; `fdi` entries are
    ``{"kind", "subject", "peer", "since_t_s"}`` (see `verdict_entry`); `tracks`, of a
    multi-target scenario, (fleet id, x, P) each."""
    xs = _vec("x", x)
    Ps = [_vec("P", row) for row in P]
    if len(Ps) != len(xs) or any(len(row) != len(xs) for row in Ps):
        raise PayloadError(f"P must be {len(xs)}x{len(xs)} to fit x")
    payload = state_dict(
        uav=_uav_id(uav),
        seq=int(seq),
        t_s=_f("t_s", t_s),
        x=xs,
        P=Ps,
        fdi=[dict(entry) for entry in fdi],
        heard=sorted(int(n) for n in heard),
        link={
            str(int(k)): {name: _f(f"link.{k}.{name}", val) for name, val in v.items()}
            for k, v in (link or {}).items()
        },
        counters={str(k): int(v) for k, v in (counters or {}).items()},
        sent_unix_s=None if sent_unix_s is None else _f("sent_unix_s", sent_unix_s),
        pos_m=None if pos_m is None else _vec("pos_m", pos_m),
        slot_m=None if slot_m is None else _vec("slot_m", slot_m),
        tracks=None if tracks is None else [
            {"id": int(i), "x": _vec("tracks.x", tx), "P": [_vec("tracks.P", r) for r in tP]}
            for i, tx, tP in tracks],
    )
    validate("state", payload)
    return payload


def state_dict(
    *,
    uav: int,
    seq: int,
    t_s: float,
    x: list[float],
    P: list[list[float]],
    fdi: list[dict[str, Any]],
    heard: list[int],
    link: dict[str, dict[str, float]],
    counters: dict[str, int],
    sent_unix_s: float | None = None,
    pos_m: list[float] | None = None,
    slot_m: list[float] | None = None,
    tracks: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """The one place a state message's fields are named: its dict, of values already in
    their JSON form, neither converted nor checked (`state_payload` converts and checks;
    the bridge, which sends one every step of every follower, gives JSON values).
    The optional fields are left out when None, as the schema's `required` says."""
    payload: dict[str, Any] = {"v": VERSION, "uav": uav, "seq": seq, "t_s": t_s, "x": x,
                               "P": P, "fdi": fdi, "heard": heard, "link": link,
                               "counters": counters}
    if sent_unix_s is not None:
        payload["sent_unix_s"] = sent_unix_s
    if pos_m is not None:
        payload["pos_m"] = pos_m
    if slot_m is not None:
        payload["slot_m"] = slot_m
    if tracks is not None:
        payload["tracks"] = tracks
    return payload


def verdict_entry(kind: str, subject: int, peer: int = 0, since_t_s: float = 0.0) -> dict[str, Any]:
    """One active FDI verdict inside a state message."""
    return {"kind": kind, "subject": int(subject), "peer": int(peer), "since_t_s": float(since_t_s)}


def event_payload(
    *,
    uav: int,
    seq: int,
    t_s: float,
    event: str,
    kind: str,
    subject: int,
    peer: int = 0,
    statistic: float = 0.0,
    sent_unix_s: float | None = None,
) -> dict[str, Any]:
    """An FDI event: `event` in detected|isolated|cleared, `kind` in `VERDICT_KINDS`."""
    payload: dict[str, Any] = {
        "v": VERSION,
        "uav": _uav_id(uav),
        "seq": int(seq),
        "t_s": _f("t_s", t_s),
        "event": event,
        "kind": kind,
        "subject": int(subject),
        "peer": int(peer),
        "statistic": _f("statistic", statistic),
    }
    if sent_unix_s is not None:
        payload["sent_unix_s"] = _f("sent_unix_s", sent_unix_s)
    validate("event", payload)
    return payload


def status_payload(online: bool, client: str = "", reason: str = "") -> dict[str, Any]:
    """Retained presence of a uav or the simulator (also used as the last will)."""
    payload = {
        "v": VERSION,
        "status": "online" if online else "offline",
        "client": client,
        "reason": reason or ("connected" if online else "shutdown"),
    }
    validate("status", payload)
    return payload


def truth_payload(
    *,
    t_s: float,
    x_m: Sequence[float],
    v_mps: Sequence[float] = (0.0, 0.0),
    sent_unix_s: float | None = None,
) -> dict[str, Any]:
    payload: dict[str, Any] = {
        "v": VERSION,
        "t_s": _f("t_s", t_s),
        "x_m": _vec("x_m", x_m),
        "v_mps": _vec("v_mps", v_mps),
    }
    if sent_unix_s is not None:
        payload["sent_unix_s"] = _f("sent_unix_s", sent_unix_s)
    validate("truth", payload)
    return payload


def faults_payload(*, t_s: float, active: Iterable[FaultCommand]) -> dict[str, Any]:
    """The simulator's retained list of faults active now."""
    payload = {
        "v": VERSION,
        "t_s": _f("t_s", t_s),
        "active": [c.params() for c in active],
    }
    validate("faults", payload)
    return payload


def ack_payload(command_id: str, ok: bool, error: str | None = None) -> dict[str, Any]:
    """The simulator's answer to the fault command with id `command_id`."""
    payload = {"v": VERSION, "id": command_id, "ok": bool(ok), "error": error}
    validate("ack", payload)
    return payload


# --------------------------------------------------------------------------- commands


class FaultCommandError(PayloadError):
    """A fault command is malformed; `field` names the culprit."""

    def __init__(self, field: str, message: str) -> None:
        # a field name from the network may hold anything: quoted unless a plain name
        shown = field if field.isidentifier() else repr(field[:64])
        super().__init__(f"{shown}: {message}")
        self.field = field


_NEEDS_PEER = frozenset(f.name for f in REGISTRY if f.needs_peer)
_VECTOR = frozenset(f.name for f in REGISTRY if f.vector)
_CMD_FIELDS = (
    "v", "id", "action", "kind", "uav", "peer", "oneway", "x", "y", "p", "factor", "duration_s",
)


@dataclass(frozen=True, slots=True)
class FaultCommand:
    """A live fault command for the simulator, validated at construction.

    kind    needs                         meaning
    loc     uav                           uav stops receiving target observations
    cn      uav, peer [, oneway]          link uav<->peer cut (oneway: peer->uav only)
    bias    uav, x and/or y (m)           constant offset on uav's observations
    drift   uav, x and/or y (m/s)         offset growing at that rate
    stuck   uav                           observations frozen at the last value
    noise   uav, factor (>1)              observation variance times factor
    loss    uav, p (0<p<=1)               each observation lost with probability p
    all     (clear only)                  clear every active fault

    `duration_s` (inject only, optional) ends the fault by itself after that long
    in simulation time. `clear` takes the same kind/uav/peer as the inject it undoes.
    """

    action: Literal["inject", "clear"]
    kind: str
    uav: int | None = None
    peer: int | None = None
    oneway: bool = False
    x: float = 0.0
    y: float = 0.0
    p: float | None = None
    factor: float | None = None
    duration_s: float | None = None
    id: str = ""

    def __post_init__(self) -> None:
        if self.action not in ("inject", "clear"):
            raise FaultCommandError("action", f"must be 'inject' or 'clear', got {self.action!r}")
        kinds = FAULT_KINDS + (("all",) if self.action == "clear" else ())
        if self.kind not in kinds:
            raise FaultCommandError("kind", f"must be one of {'|'.join(kinds)}, got {self.kind!r}")
        if not isinstance(self.id, str) or len(self.id) > 64:
            raise FaultCommandError("id", f"must be a string of <= 64 characters, got {self.id!r}")
        if self.kind == "all":
            if self.uav is not None or self.peer is not None:
                raise FaultCommandError("uav", "'clear all' takes no uav or peer")
            return
        _check_uav("uav", self.uav)
        if self.kind in _NEEDS_PEER:
            _check_uav("peer", self.peer)
            if self.peer == self.uav:
                raise FaultCommandError("peer", f"must differ from uav, both are {self.uav}")
        elif self.peer is not None:
            raise FaultCommandError("peer", f"only a cn fault has a peer, not {self.kind}")
        for name in ("x", "y", "p", "factor", "duration_s"):
            value = getattr(self, name)
            if value is not None and not limits.finite_number(value):
                raise FaultCommandError(name, f"must be a finite number, "
                                              f"got {limits.shown(value)}")
        if not isinstance(self.oneway, bool):
            raise FaultCommandError("oneway", f"must be true or false, got {self.oneway!r}")
        if self.action == "clear":
            return
        self._check_limits()
        if self.kind in _VECTOR and self.x == 0 and self.y == 0:
            raise FaultCommandError("x", f"a {self.kind} fault needs a non-zero x or y")
        if self.kind == "noise" and (self.factor is None or self.factor <= 1):
            raise FaultCommandError("factor", f"noise needs factor > 1, got {self.factor!r}")
        if self.kind == "loss" and (self.p is None or not 0 < self.p <= 1):
            raise FaultCommandError("p", f"loss needs 0 < p <= 1, got {self.p!r}")
        if self.duration_s is not None and self.duration_s <= 0:
            raise FaultCommandError("duration_s", f"must be positive, got {self.duration_s!r}")

    def _check_limits(self) -> None:
        """Physical ranges (`core.limits`): finite is not enough, 1e39 kills a float32."""
        row = BY_NAME[self.kind].magnitude
        vector = row if self.kind in _VECTOR else "bias_m"  # (a kind without x, y: ignored)
        checks: list[tuple[str, float | None, str]] = [
            ("x", self.x, vector), ("y", self.y, vector), ("p", self.p, "probability"),
            ("factor", self.factor, "noise_factor"),
            ("duration_s", self.duration_s, "fault_duration_s")]
        for name, value, kind in checks:
            if value is not None:
                try:
                    limits.check(name, value, kind)
                except ValueError as exc:
                    raise FaultCommandError(name, str(exc).removeprefix(f"{name}: ")) from None

    def params(self) -> dict[str, Any]:
        """The fault's parameters (no v/id/action), as listed in sim/faults."""
        out: dict[str, Any] = {"kind": self.kind}
        if self.uav is not None:
            out["uav"] = self.uav
        if self.peer is not None:
            out["peer"] = self.peer
        if self.oneway:
            out["oneway"] = True
        if self.kind in _VECTOR:
            out["x"] = float(self.x)
            out["y"] = float(self.y)
        for name in ("p", "factor", "duration_s"):
            value = getattr(self, name)
            if value is not None:
                out[name] = float(value)
        return out

    def to_payload(self) -> dict[str, Any]:
        payload = {"v": VERSION, "id": self.id, "action": self.action, **self.params()}
        validate("cmd_fault", payload)
        return payload

    def matches(self, other: FaultCommand) -> bool:
        """Whether `other` is about the same fault (kind, uav, peer): what a clear undoes."""
        return (self.kind, self.uav, self.peer) == (other.kind, other.uav, other.peer)


def new_command_id() -> str:
    return uuid.uuid4().hex[:16]


def _check_uav(field: str, value: Any) -> None:
    if value is None:
        raise FaultCommandError(field, "is required")
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 255:
        raise FaultCommandError(field, f"must be an integer 1..255, got {limits.shown(value)}")


def parse_fault_command(payload: bytes | bytearray | str | Mapping[str, Any]) -> FaultCommand:
    """Parse a ``cmd/fault`` payload (raw bytes or a decoded object) into a `FaultCommand`.

    Raises `FaultCommandError` naming the offending field; the simulator answers
    with ``ack_payload(id, False, str(exc))``.
    """
    obj = dict(payload) if isinstance(payload, Mapping) else decode(payload)
    if obj.get("v") != VERSION:
        raise FaultCommandError("v", f"must be {VERSION}, got {obj.get('v')!r}")
    unknown = sorted(set(obj) - set(_CMD_FIELDS))
    if unknown:
        raise FaultCommandError(unknown[0], "unknown field")
    for name in ("action", "kind"):
        if name not in obj:
            raise FaultCommandError(name, "is required")
    return FaultCommand(
        action=obj["action"],
        kind=obj["kind"],
        uav=obj.get("uav"),
        peer=obj.get("peer"),
        oneway=obj.get("oneway", False),
        x=obj.get("x", 0.0),
        y=obj.get("y", 0.0),
        p=obj.get("p"),
        factor=obj.get("factor"),
        duration_s=obj.get("duration_s"),
        id=obj.get("id", ""),
    )
