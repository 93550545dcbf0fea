"""The browser view's state, folded from telemetry messages (pure: no I/O, no clock reads).

`FleetView.apply(topic, payload, now_unix_s)` takes one MQTT message of the
fleet (the v1 schema of `fleettrack.telemetry.topics`) and updates what the
page shows: each follower's estimate and its 95 % ellipse, its vehicle and its
slot, its error against the simulator's truth (RMSE so far, NEES), its FDI
verdicts, the links between neighbours (cut when the simulator says so,
flagged when a follower's FDI says so), the active faults, presence, and the
fault commands the page sent with their acknowledgements. What a message must
hold to be taken (the schema, and numbers in physical range) is `web.checks`.

Presence is the retained ``status`` messages, and the data itself: a follower whose
states arrive, a simulator whose truth arrives, is online whatever the last status
said, so a spoofed retained "offline" (the broker takes anyone's) does not stick.

`frame(now_unix_s)` returns what changed since the previous frame as one
JSON-ready dict (``full=True``: everything, for a page that just connected);
the web server sends it over the WebSocket. The replay feeds the same
messages as objects through `apply_message`, so live and replay pages are one.
"""

from __future__ import annotations

import collections
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from fleettrack.telemetry.topics import (
    FaultCommand,
    PayloadError,
    Topics,
    decode_message,
    parse_topic,
    validate,
)
from fleettrack.web.checks import out_of_range, state_ok

CHI2_2D_95 = 5.991464547107979
"""95 % quantile of chi-square with 2 degrees of freedom: the ellipse's scale on P."""

TRUTH_MATCH_S = 0.5
"""A truth sample further than this (simulation time) from an estimate is not used."""

TRUTH_HISTORY = 4000
"""Truth points kept for the track (at 10 Hz: 400 s)."""

RESTART_BACK_S = 1.0
"""Truth time going back by more than this means the simulator started a new run."""

MAX_NOTICES = 20
SERIES_HISTORY = 1200
"""Error samples per follower a page that connects late gets."""


def ellipse95(P: list[list[float]]) -> tuple[float, float, float]:
    """Semi-axes (m) and angle (rad, from east, counter-clockwise) of the 95 % ellipse
    of the position block of `P`."""
    a, b, c = P[0][0], 0.5 * (P[0][1] + P[1][0]), P[1][1]
    # eigenvalues of [[a, b], [b, c]] in closed form
    mid, half = 0.5 * (a + c), math.hypot(0.5 * (a - c), b)
    l1, l2 = max(0.0, mid + half), max(0.0, mid - half)
    angle = 0.5 * math.atan2(2.0 * b, a - c)
    return math.sqrt(CHI2_2D_95 * l1), math.sqrt(CHI2_2D_95 * l2), angle


def nees2(err: tuple[float, float], P: list[list[float]]) -> float | None:
    """Position NEES per dimension: e' P^-1 e / 2 (about 1 when P is honest)."""
    a, b, c = P[0][0], 0.5 * (P[0][1] + P[1][0]), P[1][1]
    det = a * c - b * b
    if not det > 0:
        return None
    ex, ey = err
    nees = (c * ex * ex - 2.0 * b * ex * ey + a * ey * ey) / det / 2.0
    return nees if math.isfinite(nees) else None  # a near-singular P: no NEES


@dataclass
class Command:
    """A fault command the page sent, and what became of it (wall-clock seconds)."""

    id: str
    text: str
    command: FaultCommand
    sent_unix_s: float
    ack_unix_s: float | None = None
    ok: bool | None = None
    error: str | None = None
    flagged_unix_s: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"id": self.id, "text": self.text, "sent": self.sent_unix_s,
                "ack": self.ack_unix_s, "ok": self.ok, "error": self.error,
                "flagged": self.flagged_unix_s}


@dataclass
class Follower:
    uav: int
    online: bool | None = None
    t_s: float | None = None
    x: list[float] = field(default_factory=list)
    P: list[list[float]] = field(default_factory=list)
    fdi: list[dict[str, Any]] = field(default_factory=list)
    heard: list[int] = field(default_factory=list)
    neighbours: list[int] = field(default_factory=list)
    pos_m: list[float] | None = None
    slot_m: list[float] | None = None
    tracks: list[dict[str, Any]] | None = None  # a multi-target scenario's fused tracks
    counters: dict[str, int] = field(default_factory=dict)
    last_unix_s: float | None = None
    sent_unix_s: float | None = None
    states: int = 0
    err_m: float | None = None
    nees: float | None = None
    n_scored: int = 0
    sum_err2: float = 0.0
    sum_nees: float = 0.0
    n_nees: int = 0
    last_event: str = ""
    series: list[tuple[float, float]] = field(default_factory=list)  # since the last frame
    history: collections.deque[tuple[float, float]] = field(
        default_factory=lambda: collections.deque(maxlen=SERIES_HISTORY))

    @property
    def rmse_m(self) -> float | None:
        return math.sqrt(self.sum_err2 / self.n_scored) if self.n_scored else None

    @property
    def mean_nees(self) -> float | None:
        return self.sum_nees / self.n_nees if self.n_nees else None

    def reset_scores(self) -> None:
        self.err_m = self.nees = None
        self.n_scored = self.n_nees = 0
        self.sum_err2 = self.sum_nees = 0.0
        self.series.clear()
        self.history.clear()

    def as_dict(self, full: bool = False) -> dict[str, Any]:
        out: dict[str, Any] = {
            "uav": self.uav, "online": self.online, "t": self.t_s,
            "x": self.x[:2], "v": self.x[2:4], "fdi": self.fdi, "heard": self.heard,
            "nbrs": self.neighbours, "pos": self.pos_m, "slot": self.slot_m,
            "last": self.last_unix_s, "sent": self.sent_unix_s, "states": self.states,
            "err": self.err_m, "rmse": self.rmse_m, "nees": self.nees,
            "nees_mean": self.mean_nees, "event": self.last_event,
            "series": list(self.history) if full else self.series, "counters": self.counters,
        }
        if self.tracks is not None:  # (fleet id, east, north, the 95 % ellipse) each
            out["tracks"] = [[t["id"], t["x"][0], t["x"][1], *ellipse95(t["P"])]
                             for t in self.tracks if len(t["x"]) >= 2 and len(t["P"]) >= 2]
        if len(self.P) >= 2:
            out["ell"] = ellipse95(self.P)
            out["sigma"] = math.sqrt(max(0.0, self.P[0][0] + self.P[1][1]))
        return out


def _pair(a: int, b: int) -> tuple[int, int]:
    return (a, b) if a < b else (b, a)


class FleetView:
    """What the page knows; see the module docstring."""

    def __init__(self, topics: Topics, truth_history: int = TRUTH_HISTORY) -> None:
        self.topics = topics
        self.followers: dict[int, Follower] = {}
        self.truth: collections.deque[tuple[float, float, float]] = collections.deque(
            maxlen=truth_history)
        self.truth_v: tuple[float, float] = (0.0, 0.0)
        self.faults: list[dict[str, Any]] = []
        self.sim_online: bool | None = None
        self.broker: bool | None = None
        self._broker_seen = False
        self.commands: dict[str, Command] = {}
        self.notices: collections.deque[tuple[float, str]] = collections.deque(
            maxlen=MAX_NOTICES)
        self.messages = 0
        self.bad_messages = 0
        self.out_of_range = 0
        """Of `bad_messages`, those schema-valid but holding a number out of range."""
        self.last_bad = ""
        self.runs = 1
        self._dirty: set[int] = set()
        self._new_truth: list[tuple[float, float, float]] = []
        self._changed = True  # faults, presence, commands, notices: sent whole
        self._reset = False

    # -- input --------------------------------------------------------------------------

    def apply(self, topic: str, payload: bytes | str, now_unix_s: float) -> bool:
        """Fold one MQTT message in; False (counted when malformed) if not for the view."""
        ref = parse_topic(self.topics, topic)
        if ref is None or ref.message == "cmd_fault":
            return False
        try:
            if ref.message == "state":  # the stream: the quick check (same rules)
                obj = json.loads(payload)
                if not state_ok(obj):
                    validate("state", obj)  # says what is wrong
                    raise PayloadError("not a valid state")  # pragma: no cover - same rules
            else:
                obj = decode_message(ref.message, payload)
        except (PayloadError, ValueError) as exc:
            self.bad_messages += 1
            self.last_bad = f"{topic}: {exc}"[:200]
            return False
        return self.apply_message(ref.message, ref.uav, obj, now_unix_s)

    def apply_message(self, message: str, uav: int | None, obj: Mapping[str, Any],
                      now_unix_s: float) -> bool:
        """Fold one schema-valid message object in (the replay calls this directly);
        False, counted, when a number in it is out of physical range (`out_of_range`)."""
        reason = out_of_range(message, obj)
        if reason is not None:
            self.bad_messages += 1
            self.out_of_range += 1
            self.last_bad = (f"{message}" + (f" of UAV {uav}" if uav is not None else "")
                             + f": {reason}")[:200]
            return False
        self.messages += 1
        if uav is not None:
            f = self._follower(uav)
            if message == "status":
                online = obj["status"] == "online"
                if online != f.online:
                    self._changed = True
                    if f.online is not None:
                        self.note(now_unix_s, f"UAV {uav} {'back online' if online else 'offline'}")
                f.online = online
                self._dirty.add(uav)
                return True
            f.last_unix_s = now_unix_s
            if f.online is False:  # its data is arriving: an "offline" (spoofed?) is past
                f.online = self._changed = True
                self.note(now_unix_s, f"UAV {uav} back online (its {message}s arrive)")
            if message == "state":
                self._state(f, obj)
                self._check_flagged(now_unix_s)
            elif message == "event":
                peer = f"-{obj['peer']}" if obj.get("peer") else ""
                f.last_event = f"{obj['event']} {obj['kind']} {obj['subject']}{peer}"
            self._dirty.add(uav)
            return True
        if message == "truth":
            if self.sim_online is False:  # as for a follower: the truth is the live sign
                self.sim_online = self._changed = True
                self.note(now_unix_s, "simulator online (its truth arrives)")
            self._truth(obj, now_unix_s)
        elif message == "faults":
            self.faults = list(obj["active"])
            self._changed = True
        elif message == "status":
            online = obj["status"] == "online"
            if online != self.sim_online:
                self.note(now_unix_s, "simulator online" if online else "simulator offline")
                self.sim_online = online
                self._changed = True
        elif message == "ack":
            cmd = self.commands.get(obj["id"])
            if cmd is not None and cmd.ack_unix_s is None:
                cmd.ack_unix_s, cmd.ok, cmd.error = now_unix_s, obj["ok"], obj.get("error")
                self._changed = True
        self._check_flagged(now_unix_s)
        return True

    def _follower(self, uav: int) -> Follower:
        f = self.followers.get(uav)
        if f is None:
            f = self.followers[uav] = Follower(uav)
            self._changed = True
        return f

    def _state(self, f: Follower, obj: Mapping[str, Any]) -> None:
        if f.t_s is not None and obj["t_s"] < f.t_s - RESTART_BACK_S:
            f.reset_scores()
        f.t_s, f.x, f.P = obj["t_s"], obj["x"], obj["P"]
        f.fdi, f.heard, f.counters = obj["fdi"], obj["heard"], obj["counters"]
        f.neighbours = sorted(int(k) for k in obj["link"])
        f.pos_m, f.slot_m = obj.get("pos_m"), obj.get("slot_m")
        f.tracks = obj.get("tracks")
        f.sent_unix_s = obj.get("sent_unix_s")
        f.states += 1
        truth = self.truth_at(obj["t_s"])
        if truth is not None and len(f.x) >= 2:
            e = (f.x[0] - truth[0], f.x[1] - truth[1])
            f.err_m = math.hypot(*e)
            f.n_scored += 1
            f.sum_err2 += f.err_m * f.err_m
            f.series.append((obj["t_s"], f.err_m))
            f.history.append((obj["t_s"], f.err_m))
            f.nees = nees2(e, f.P) if len(f.P) >= 2 else None
            if f.nees is not None:
                f.n_nees += 1
                f.sum_nees += f.nees

    def _truth(self, obj: Mapping[str, Any], now_unix_s: float) -> None:
        t = obj["t_s"]
        if self.truth and t < self.truth[-1][0] - RESTART_BACK_S:
            self.restart(now_unix_s)
        self.truth.append((t, obj["x_m"][0], obj["x_m"][1]))
        v = obj.get("v_mps") or (0.0, 0.0)
        self.truth_v = (v[0], v[1])
        self._new_truth.append(self.truth[-1])

    def restart(self, now_unix_s: float) -> None:
        """The simulator began a new run: scores, track and old commands start over."""
        self.runs += 1
        self.truth.clear()
        self._new_truth.clear()
        for f in self.followers.values():
            f.reset_scores()
            f.t_s = None
        self._reset = True
        self.note(now_unix_s, "the fleet restarted: a new run")

    def truth_at(self, t_s: float) -> tuple[float, float] | None:
        """The truth at `t_s`: the nearest sample, moved on by the latest velocity."""
        if not self.truth:
            return None
        # states come in near the newest truth: search back from it
        best = next((s for s in reversed(self.truth) if s[0] <= t_s + 1e-9), self.truth[0])
        t, e, n = best
        if abs(t - t_s) > TRUTH_MATCH_S:
            return None
        dt = t_s - t
        return e + self.truth_v[0] * dt, n + self.truth_v[1] * dt

    def set_broker(self, connected: bool, now_unix_s: float, detail: str = "") -> None:
        """The shell's MQTT connection came up or went down."""
        if connected == self.broker:
            return
        if connected:
            self.note(now_unix_s, "broker connection back" if self._broker_seen else
                      "broker connected")
            self._broker_seen = True
        elif self._broker_seen:
            self.note(now_unix_s, "broker connection lost, reconnecting"
                      + (f" ({detail})" if detail else ""))
        else:
            self.note(now_unix_s, "connecting to the broker" + (f" ({detail})" if detail else ""))
        self.broker = connected
        self._changed = True

    def note(self, now_unix_s: float, text: str) -> None:
        self.notices.append((now_unix_s, text))
        self._changed = True

    def command_sent(self, command: FaultCommand, text: str, now_unix_s: float) -> None:
        self.commands[command.id] = Command(command.id, text, command, now_unix_s)
        while len(self.commands) > 50:
            self.commands.pop(next(iter(self.commands)))
        self._changed = True

    # -- derived ------------------------------------------------------------------------

    def cut_links(self) -> set[tuple[int, int]]:
        """Links the simulator has cut now (either direction)."""
        return {_pair(f["uav"], f["peer"]) for f in self.faults
                if f.get("kind") == "cn" and "uav" in f and "peer" in f}

    def flagged_links(self) -> set[tuple[int, int]]:
        """Links an end's FDI has flagged (CN verdict)."""
        return {_pair(f.uav, v.get("peer", 0)) for f in self.followers.values()
                for v in f.fdi if v["kind"] == "cn" and v.get("peer")}

    def links(self) -> list[dict[str, Any]]:
        cut, flagged = self.cut_links(), self.flagged_links()
        pairs = {_pair(f.uav, j) for f in self.followers.values() for j in f.neighbours
                 if j != f.uav}
        return [{"a": a, "b": b, "cut": (a, b) in cut, "flagged": (a, b) in flagged}
                for a, b in sorted(pairs | cut)]

    def fault_marks(self) -> dict[int, list[str]]:
        """Per follower, what is flagged on it: FDI verdict kinds (isolated sensor included)."""
        marks: dict[int, list[str]] = {}
        for f in self.followers.values():
            for v in f.fdi:
                if v["kind"] == "sensor":
                    text = "SENSOR isolated"
                elif v["kind"] == "cn":
                    text = f"CN {f.uav}-{v.get('peer', 0)}"
                else:
                    text = v["kind"].upper()
                marks.setdefault(f.uav, []).append(text)
        return marks

    def _flags(self, cmd: FaultCommand) -> bool:
        """Whether some follower's FDI now flags what `cmd` injected."""
        if cmd.action != "inject" or cmd.uav is None:
            return False
        if cmd.kind == "cn":
            return _pair(cmd.uav, cmd.peer or 0) in self.flagged_links()
        f = self.followers.get(cmd.uav)
        if f is None:
            return False
        # a LOC shows as a LOC verdict; heavy loss as intermittent (or LOC); the rest
        # (bias, drift, stuck, noise) as the follower's own sensor isolated
        want = {"loc": ("loc",), "loss": ("intermittent", "loc")}.get(cmd.kind, ("sensor",))
        return any(v["kind"] in want for v in f.fdi)

    def _check_flagged(self, now_unix_s: float) -> None:
        for cmd in self.commands.values():
            if cmd.ok and cmd.flagged_unix_s is None and self._flags(cmd.command):
                cmd.flagged_unix_s = now_unix_s
                self._changed = True

    def expire_commands(self, now_unix_s: float, timeout_s: float) -> bool:
        """Commands unanswered for `timeout_s` fail with a reason; True if any did now."""
        expired = False
        for cmd in self.commands.values():
            if cmd.ack_unix_s is None and cmd.ok is None and \
                    now_unix_s - cmd.sent_unix_s > timeout_s:
                cmd.ok = False
                cmd.error = (f"no acknowledgement within {timeout_s:g} s "
                             "(is the simulator running?)")
                expired = self._changed = True
        return expired

    def mark_reset(self) -> None:
        """The next frame tells the pages to forget what they drew."""
        self._reset = True

    # -- output -------------------------------------------------------------------------

    @property
    def dirty(self) -> bool:
        return bool(self._dirty or self._new_truth or self._changed or self._reset)

    def frame(self, now_unix_s: float, full: bool = False) -> dict[str, Any]:
        """What changed since the last frame (or everything), JSON-ready; clears the changes."""
        out = self._build(now_unix_s, full or self._reset)
        for f in self.followers.values():
            if f.uav in self._dirty or full or self._reset:
                f.series = []
        self._dirty.clear()
        self._new_truth = []
        self._changed = False
        self._reset = False
        return out

    def snapshot(self, now_unix_s: float) -> dict[str, Any]:
        """Everything, for a page that just connected; the changes stay for the others."""
        return self._build(now_unix_s, True, reset=True)

    def _build(self, now_unix_s: float, full: bool, reset: bool | None = None) -> dict[str, Any]:
        self._check_flagged(now_unix_s)
        ids = sorted(self.followers) if full else sorted(self._dirty)
        out: dict[str, Any] = {
            "type": "frame", "now": now_unix_s, "full": full,
            "reset": self._reset if reset is None else reset,
            "uavs": [self.followers[i].as_dict(full) for i in ids],
            "truth": list(self.truth) if full else self._new_truth,
            "truth_v": self.truth_v,
            "links": self.links(), "marks": self.fault_marks(),
        }
        if full or self._changed:
            out.update({
                "n": len(self.followers), "faults": self.faults, "sim": self.sim_online,
                "broker": self.broker, "notices": list(self.notices),
                "commands": [c.as_dict() for c in self.commands.values()],
                "messages": self.messages, "bad": self.bad_messages,
            })
        return out


def merge_frames(old: dict[str, Any] | None, new: dict[str, Any],
                 keep: int = SERIES_HISTORY) -> dict[str, Any]:
    """Two frames as one, for a page that has not taken the older one yet (the server sends
    a page its next frame only once it has drawn the last): the newer state of each
    follower with both error series, both truth pieces, the newer slow parts."""
    if old is None or new.get("reset"):
        return new
    uavs = {u["uav"]: u for u in old["uavs"]}
    for u in new["uavs"]:
        prev = uavs.get(u["uav"])
        if prev is not None:
            u = {**u, "series": (prev["series"] + u["series"])[-keep:]}
        uavs[u["uav"]] = u
    out = {**old, **new}
    out["uavs"] = [uavs[k] for k in sorted(uavs)]
    out["truth"] = (old["truth"] + new["truth"])[-TRUTH_HISTORY:]
    out["full"] = bool(old.get("full") or new.get("full"))
    out["reset"] = bool(old.get("reset"))
    return out
