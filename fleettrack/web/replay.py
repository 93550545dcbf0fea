"""A recorded run played into the live view (pure: no I/O, no clock reads).

`Timeline(run)` turns a `RunRecord` (read from a tlog by
`fleettrack.evaluation.runlog.load_run`) into the telemetry messages the live
fleet would have published (the v1 schema: states at `rate_hz` of simulation
time with the published estimates, vehicle positions and setpoints; truth;
FDI events and the verdicts active at each step; the labelled faults; the
presence of every process), built step by step on demand. `between(t0, t1)`
gives the messages with ``t0 < t_s <= t1`` in time order.

`ReplayClock` maps wall time to simulation time with play, pause, speed and
seek; the shell calls `advance(now)` on its own timer and feeds
``timeline.between(*interval)`` into a `FleetView`. A seek backwards asks the
shell to start a fresh view (`advance` returns ``reset=True``).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleettrack.core.types import FaultKind, VerdictState
from fleettrack.evaluation.runlog import RunRecord
from fleettrack.telemetry.topics import FAULT_KINDS, VERSION

Message = tuple[float, str, int | None, dict[str, Any]]
"""(t_s, message name, uav or None, payload object)"""

_LABEL_KINDS = {"intermittent": "loss"}
_EPS = 1e-9


def _kind_name(kind: FaultKind) -> str:
    return FaultKind(kind).name.lower()


def _finite(values: np.ndarray) -> list[float] | None:
    if values.size == 0 or not np.all(np.isfinite(values)):
        return None
    return [float(v) for v in values]


class Timeline:
    """The messages of a recorded run; see the module docstring."""

    def __init__(self, run: RunRecord, rate_hz: float = 10.0) -> None:
        if not rate_hz > 0:
            raise ValueError(f"state rate must be > 0 Hz, got {rate_hz!r}")
        self.run = run
        self.n = run.n
        dt = run.scenario.dt_s
        self.stride = max(1, round(1.0 / (rate_hz * dt)))
        self.t_s = run.t_s
        self.t_end_s = float(run.t_s[-1]) if len(run.t_s) else 0.0
        self.neighbours = {i: sorted(set(run.scenario.graph.neighbours(i)) - {i})
                           for i in range(1, self.n + 1)}
        # FDI: each reporter's events, and the verdicts it has active after each of them
        self._events: list[Message] = []
        active: dict[int, dict[tuple[str, int], dict[str, Any]]] = {}
        self._fdi_t: dict[int, list[float]] = {}
        self._fdi: dict[int, list[list[dict[str, Any]]]] = {}
        seq: dict[int, int] = {}
        for t, reporter, kind, state, subject, peer in sorted(run.verdicts, key=lambda v: v[0]):
            name = _kind_name(kind)
            mine = active.setdefault(reporter, {})
            if state is VerdictState.DETECTED:
                mine[(name, peer)] = {"kind": name, "subject": int(subject), "peer": int(peer),
                                      "since_t_s": float(t)}
                events = ["detected"] + (["isolated"] if kind in (FaultKind.SENSOR,
                                                                   FaultKind.CN) else [])
            else:
                mine.pop((name, peer), None)
                events = ["cleared"]
            for event in events:
                s = seq.get(reporter, 0)
                seq[reporter] = s + 1
                self._events.append((float(t), "event", reporter, {
                    "v": VERSION, "uav": reporter, "seq": s, "t_s": float(t), "event": event,
                    "kind": name, "subject": int(subject), "peer": int(peer),
                    "statistic": 0.0}))
            self._fdi_t.setdefault(reporter, []).append(float(t))
            self._fdi.setdefault(reporter, []).append(list(mine.values()))
        self._event_t = [m[0] for m in self._events]
        # faults: the labelled faults active, as a message each time the set changes
        changes = sorted({0.0, *(lb.onset_s for lb in run.labels),
                          *(lb.end_s for lb in run.labels if math.isfinite(lb.end_s))})
        self._faults: list[Message] = []
        last: list[dict[str, Any]] | None = None
        for t in changes:
            now = [entry for lb in run.labels if lb.onset_s <= t + _EPS < lb.end_s
                   for entry in _fault_entries(lb)]
            if now != last:
                self._faults.append((t, "faults", None, {"v": VERSION, "t_s": t, "active": now}))
                last = now
        self._faults_t = [m[0] for m in self._faults]

    def fdi_at(self, uav: int, t_s: float) -> list[dict[str, Any]]:
        """The verdicts `uav` had active at `t_s`."""
        times = self._fdi_t.get(uav)
        if not times:
            return []
        i = bisect.bisect_right(times, t_s + _EPS)
        return self._fdi[uav][i - 1] if i else []

    def _steps(self, t0: float, t1: float) -> range:
        k0 = bisect.bisect_right(self.t_s, t0 + _EPS)
        k1 = bisect.bisect_right(self.t_s, t1 + _EPS)
        return range(k0, k1)

    def between(self, t0: float, t1: float) -> list[Message]:
        """Every message with ``t0 < t_s <= t1``, in time order (statuses first at t = 0)."""
        out: list[Message] = []
        if t0 < 0.0 <= t1:
            out.append((0.0, "status", None, {"v": VERSION, "status": "online",
                                              "client": "sim", "reason": "replay"}))
            out += [(0.0, "status", i, {"v": VERSION, "status": "online",
                                        "client": f"uav-{i}", "reason": "replay"})
                    for i in range(1, self.n + 1)]
        for times, messages in ((self._faults_t, self._faults), (self._event_t, self._events)):
            lo = bisect.bisect_right(times, t0 + _EPS)
            hi = bisect.bisect_right(times, t1 + _EPS)
            out += messages[lo:hi]
        for k in self._steps(t0, t1):
            if k % self.stride != self.stride - 1:
                continue
            out += self.step(k)
        out.sort(key=lambda m: m[0])  # stable: statuses, faults and events before the step
        return out

    def step(self, k: int) -> list[Message]:
        """Truth and every follower's state of step `k`."""
        run = self.run
        t = float(run.t_s[k])
        out: list[Message] = []
        truth = run.truth[k]
        if np.all(np.isfinite(truth[:4])):
            out.append((t, "truth", None, {"v": VERSION, "t_s": t,
                                           "x_m": [float(truth[0]), float(truth[1])],
                                           "v_mps": [float(truth[2]), float(truth[3])]}))
        seq = k // self.stride
        for i in range(self.n):
            uav = i + 1
            x = _finite(run.est_x[k, i])
            if x is None:
                continue
            P = run.est_P[k, i]
            fdi = self.fdi_at(uav, t)
            cut = {v["peer"] for v in fdi if v["kind"] == "cn"}
            obj: dict[str, Any] = {
                "v": VERSION, "uav": uav, "seq": seq, "t_s": t, "x": x,
                "P": [[float(v) for v in row] for row in P],
                "fdi": fdi, "heard": [j for j in self.neighbours[uav] if j not in cut],
                "link": {str(j): {} for j in self.neighbours[uav]}, "counters": {},
            }
            pos = _finite(run.uav_pos[k, i])
            if pos is not None:
                obj["pos_m"] = pos
            slot = _finite(run.setpoints[k, i])
            if slot is not None:
                obj["slot_m"] = slot
            out.append((t, "state", uav, obj))
        return out


def _fault_entries(label: Any) -> list[dict[str, Any]]:
    kind = _LABEL_KINDS.get(label.type, label.type)
    if kind not in FAULT_KINDS:
        return []
    if kind == "cn":
        a, b = label.uavs[:2]
        entry: dict[str, Any] = {"kind": "cn", "uav": int(a), "peer": int(b)}
        if label.direction != "both":
            entry["oneway"] = True
        return [entry]
    return [{"kind": kind, "uav": int(u)} for u in label.uavs]


@dataclass
class ReplayClock:
    """Simulation time of a replay as a function of wall time (seconds, both)."""

    t_end_s: float
    t_s: float = 0.0
    speed: float = 1.0
    playing: bool = False
    _wall_s: float | None = None
    _reset: bool = False
    _played_s: float = 0.0  # simulation time played into the view so far

    def advance(self, now_s: float) -> tuple[float, float, bool]:
        """(t0, t1, reset): the interval of simulation time to play since the last call;
        reset: the view must start over (a seek backwards), then play ``(-1, t1]``."""
        t0 = self._played_s
        if self.playing and self._wall_s is not None:
            self.t_s = min(self.t_end_s, self.t_s + (now_s - self._wall_s) * self.speed)
            if self.t_s >= self.t_end_s:
                self.playing = False
        self._wall_s = now_s
        self._played_s = self.t_s
        reset, self._reset = self._reset, False
        return (-1.0 if reset else t0), self.t_s, reset

    def play(self, now_s: float) -> None:
        if self.t_s >= self.t_end_s:  # at the end: play again from the start
            self.seek(0.0)
        self.playing = True
        self._wall_s = now_s

    def pause(self) -> None:
        self.playing = False

    def set_speed(self, speed: float) -> None:
        """From the next `advance` on (the shell advances first, so time so far keeps the
        old speed)."""
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed!r}")
        self.speed = speed

    def seek(self, t_s: float) -> None:
        """Jump to `t_s`: forwards, the next interval covers the skipped part (so scores
        so far stay whole); backwards, the view starts over."""
        t = max(0.0, min(self.t_end_s, t_s))
        if t < self.t_s - _EPS:
            self._reset = True
        self.t_s = t

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t_s, "t_end": self.t_end_s, "speed": self.speed,
                "playing": self.playing}
