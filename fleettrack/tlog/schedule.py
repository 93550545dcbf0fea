"""A replay's schedule and its timing, pure: which packet of a capture goes when, and how
late the sends were.

`plan_schedule` turns a capture's records and a speed into a forward schedule
(`(offset_s, raw)`, offsets never decreasing), shortening long silences and handling
time that steps back; `LatenessSample` keeps send lateness in constant memory (a
seeded reservoir) for its statistics. No clock, no socket: `fleettrack replay`
(tools/replay.py) is the loop that waits for each deadline and sends.
"""

from __future__ import annotations

import dataclasses
import math
import random
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fleettrack.tlog.reader import TlogRecord


DEFAULT_MAX_GAP_S = 5.0
"""Silences longer than this (capture seconds) are shortened to it, with a warning: a
capture with a clock jump (or a stamp the neighbour check could not place) must not
leave a replay waiting for years. `--max-gap` changes it (`inf` keeps every silence)."""

PER_SOURCE = "per-source"
CLAMP = "clamp"
BACKWARD_POLICIES = (PER_SOURCE, CLAMP)
"""What a replay does where the capture's time steps back (interleaved vehicles, a
recorder that writes late): `per-source` sends each source's (system/component's)
records at their own times, in time order across sources (a source's own step back is
clamped); `clamp` keeps file order and sends a record stamped before the latest time
seen at once, at that latest time."""


@dataclass(frozen=True, slots=True)
class Schedule:
    """The forward schedule a replay keeps, and what it changed to make it forward."""

    entries: list[tuple[float, bytes]]  # (offset_s, raw), offsets never decrease
    order: list[int]  # index into the selected records of each entry
    backward: str
    steps_back: int  # backward steps between consecutive records, in file order
    reordered: int  # per-source: records sent before a record that precedes them in the file
    clamped: int  # records sent later than their stamp (clamped forward)
    clamped_s: float  # capture seconds they were moved, in all
    gaps_shortened: int
    gaps_removed_s: float  # capture seconds of silence cut by the max gap
    max_gap_s: float | None

    @property
    def duration_s(self) -> float:
        return self.entries[-1][0] if self.entries else 0.0

    def as_dict(self) -> dict[str, Any]:
        return {"backward": self.backward, "steps_back": self.steps_back,
                "reordered": self.reordered, "clamped": self.clamped,
                "clamped_s": round(self.clamped_s, 6), "gaps_shortened": self.gaps_shortened,
                "gaps_removed_s": round(self.gaps_removed_s, 6), "max_gap_s": self.max_gap_s,
                "duration_s": self.duration_s}


def plan_schedule(
    records: Sequence[TlogRecord], speed: float, *, max_gap_s: float | None = None,
    backward: str = CLAMP,
) -> Schedule:
    """The forward schedule for `records` at `speed` (pure): offsets in wall seconds from the
    first send, never decreasing, with silences longer than `max_gap_s` capture seconds cut
    to it and backward steps handled by `backward` (`BACKWARD_POLICIES`)."""
    if not speed > 0 or not math.isfinite(speed):
        raise ValueError(f"speed must be a positive number, got {speed!r}")
    if max_gap_s is not None and not max_gap_s >= 0:
        raise ValueError(f"max_gap_s must be >= 0, got {max_gap_s!r}")
    if backward not in BACKWARD_POLICIES:
        raise ValueError(f"backward must be one of {', '.join(BACKWARD_POLICIES)}, "
                         f"got {backward!r}")
    n = len(records)
    steps_back = sum(1 for a, b in zip(records, records[1:], strict=False) if b.t_us < a.t_us)
    clamped = 0
    clamped_us = 0
    if backward == PER_SOURCE:
        last: dict[tuple[int, int], int] = {}
        times = []
        for rec in records:
            key = (rec.sysid, rec.compid)
            t = rec.t_us
            prev = last.get(key)
            if prev is not None and t < prev:
                clamped += 1
                clamped_us += prev - t
                t = prev
            last[key] = t
            times.append(t)
        order = sorted(range(n), key=lambda i: (times[i], i))
        reordered = 0
        high = -1
        for i in range(n):  # sent ahead of an earlier record of the file
            if times[i] < high:
                reordered += 1
            high = max(high, times[i])
        sorted_t = [times[i] for i in order]
    else:
        order = list(range(n))
        reordered = 0
        sorted_t = []
        high = None
        for rec in records:
            t = rec.t_us
            if high is not None and t < high:
                clamped += 1
                clamped_us += high - t
                t = high
            high = t
            sorted_t.append(t)
    entries: list[tuple[float, bytes]] = []
    shortened = 0
    removed_s = 0.0
    capture_s = 0.0
    for k, i in enumerate(order):
        if k:
            gap_s = (sorted_t[k] - sorted_t[k - 1]) / 1e6
            if max_gap_s is not None and gap_s > max_gap_s:
                shortened += 1
                removed_s += gap_s - max_gap_s
                gap_s = max_gap_s
            capture_s += gap_s
        entries.append((capture_s / speed, records[i].raw))
    return Schedule(entries, order, backward, steps_back, reordered, clamped, clamped_us / 1e6,
                    shortened, removed_s, max_gap_s)


def build_schedule(
    records: Sequence[TlogRecord], speed: float, *, max_gap_s: float | None = None,
    backward: str = CLAMP,
) -> list[tuple[float, bytes]]:
    """(offset_s, raw) per record: `plan_schedule`'s entries. Pure."""
    return plan_schedule(records, speed, max_gap_s=max_gap_s, backward=backward).entries


def repair_times(records: Sequence[TlogRecord], plausible_t_us: Sequence[int]
                 ) -> list[TlogRecord]:
    """The records with each implausible stamp replaced by its plausible time
    (`fleettrack.tlog.times.check_times`)."""
    return [rec if rec.t_us == t else dataclasses.replace(rec, t_us=t)
            for rec, t in zip(records, plausible_t_us, strict=True)]


def loop_period_s(schedule: Sequence[tuple[float, bytes]]) -> float:
    """Length of one pass when looping: the schedule plus one mean interval, so the first
    packet of the next pass does not land on top of the last one."""
    if not schedule:
        return 0.0
    last = schedule[-1][0]
    if len(schedule) < 2 or last <= 0:
        return max(last, 0.1)
    return last + last / (len(schedule) - 1)


class LatenessSample:
    """Send lateness (send time - scheduled time) in seconds: exact count/mean/max and a
    bounded reservoir for quantiles, so `--loop` can run for days in constant memory."""

    def __init__(self, capacity: int = 200_000, seed: int = 0) -> None:
        self._capacity = capacity
        self._rng = random.Random(seed)
        self._values: list[float] = []
        self.count = 0
        self.total = 0.0
        self.max = float("-inf")

    def add(self, value: float) -> None:
        self.count += 1
        self.total += value
        self.max = max(self.max, value)
        if len(self._values) < self._capacity:
            self._values.append(value)
        else:
            j = self._rng.randrange(self.count)
            if j < self._capacity:
                self._values[j] = value

    def quantile(self, q: float) -> float | None:
        if not self._values:
            return None
        values = sorted(self._values)
        return values[min(len(values) - 1, int(q * len(values)))]

    def stats(self) -> TimingStats:
        empty = self.count == 0
        return TimingStats(
            count=self.count,
            median_ms=None if empty else _ms(self.quantile(0.5)),
            p99_ms=None if empty else _ms(self.quantile(0.99)),
            max_ms=None if empty else _ms(self.max),
            mean_ms=None if empty else _ms(self.total / self.count),
        )


def _ms(value: float | None) -> float | None:
    return None if value is None else round(value * 1e3, 4)


@dataclass(frozen=True, slots=True)
class TimingStats:
    """How late sends were against the schedule, in milliseconds."""

    count: int
    median_ms: float | None
    p99_ms: float | None
    max_ms: float | None
    mean_ms: float | None
