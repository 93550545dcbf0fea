"""Are a capture's timestamps plausible: each record's stamp against its neighbours' and
against the time fields inside its message (pure; numpy for the neighbourhood median).

No CRC covers a tlog record's 8-byte timestamp, so a flipped bit there goes unseen by
the reader (`reader`); `check_times` finds such stamps, the steps back of interleaved
sources and the jumps that split a capture into spans.
"""

from __future__ import annotations

import array
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from fleettrack.tlog.reader import TlogRecord

DEFAULT_MAX_SKEW_S = 5.0
"""A record whose timestamp is further than this from its neighbours' (the median of the
`TIME_WINDOW` records around it) is implausible: a flipped bit in the 8-byte timestamp,
which no CRC covers. The same bound splits a capture into spans at jumps."""

TIME_WINDOW = 9
"""Records in the neighbourhood median (odd): up to 4 neighbouring bad stamps are found."""

_BOOT_FIELD = "time_boot_ms"
_UNIX_FIELD = "time_unix_usec"
_UNIX_2001_US = 978_307_200_000_000


@dataclass(frozen=True, slots=True)
class TimeJump:
    """A step between consecutive (plausible) record times larger than the skew bound."""

    index: int  # the record after the step, in file order
    step_s: float


@dataclass(frozen=True, slots=True)
class TimeCheck:
    """What the record timestamps of a capture say, and what to believe.

    `implausible` lists the records whose stamp disagrees with its neighbours';
    `plausible_t_us` is every record's time with those replaced by the neighbours'
    median. `steps_back` counts every backward step between consecutive plausible times
    (interleaved sources do that), `jumps_forward`/`jumps_back` the steps beyond the skew
    bound, which split the capture into `spans_us`; `duration_s` is the spans' total.
    `field_checked` records carry a time of their own (time_boot_ms per source, or
    time_unix_usec); `field_disagreements` of them disagree with their stamp by more than
    the bound."""

    max_skew_s: float
    records: int
    implausible: tuple[int, ...]
    plausible_t_us: tuple[int, ...]
    steps_back: int
    steps_back_s: float
    jumps_forward: tuple[TimeJump, ...]
    jumps_back: tuple[TimeJump, ...]
    spans_us: tuple[tuple[int, int], ...]
    duration_s: float
    field_checked: int
    field_disagreements: int

    @property
    def start_us(self) -> int | None:
        return min((a for a, _ in self.spans_us), default=None)

    @property
    def end_us(self) -> int | None:
        return max((b for _, b in self.spans_us), default=None)

    def as_dict(self, *, limit: int = 50) -> dict[str, Any]:
        """JSON-ready figures (record lists cut to `limit` entries; counts stay whole)."""
        return {
            "max_skew_s": self.max_skew_s,
            "implausible": len(self.implausible),
            "implausible_records": list(self.implausible[:limit]),
            "steps_back": self.steps_back,
            "steps_back_s": round(self.steps_back_s, 6),
            "jumps_forward": len(self.jumps_forward),
            "jumps_back": len(self.jumps_back),
            "jumps": [{"record": j.index, "step_s": j.step_s}
                      for j in sorted(self.jumps_forward + self.jumps_back,
                                      key=lambda j: j.index)[:limit]],
            "spans": [{"start_us": a, "end_us": b, "duration_s": (b - a) / 1e6}
                      for a, b in self.spans_us[:limit]],
            "duration_s": self.duration_s,
            "field_checked": self.field_checked,
            "field_disagreements": self.field_disagreements,
        }


def check_times(records: Sequence[TlogRecord], *, max_skew_s: float = DEFAULT_MAX_SKEW_S
                ) -> TimeCheck:
    """Check every record's timestamp against its neighbours' and against the time fields
    inside its message; pure (see `TimeCheck`). `check_time_columns` does it from compact
    columns, for a capture read as a stream."""
    cols = TimeColumns()
    for rec in records:
        cols.add(rec)
    return check_time_columns(cols, max_skew_s=max_skew_s)


class TimeColumns:
    """What `check_times` needs of each record, in compact arrays (about 26 bytes a record
    instead of the record): its stamp, its message's time fields (-1: none) and its
    source's index in `sources`."""

    __slots__ = ("t_us", "unix_us", "boot_ms", "source", "sources", "_index")

    def __init__(self) -> None:
        self.t_us: array.array[int] | list[int] = array.array("q")
        self.unix_us = array.array("q")
        self.boot_ms = array.array("q")
        self.source = array.array("H")
        self.sources: list[tuple[int, int]] = []
        self._index: dict[tuple[int, int], int] = {}

    def __len__(self) -> int:
        return len(self.t_us)

    def add(self, rec: TlogRecord) -> None:
        try:
            self.t_us.append(rec.t_us)
        except OverflowError:  # a stamp past 2**63 (garbage, mostly): plain ints from here
            self.t_us = [*self.t_us, rec.t_us]
        msg = rec.msg
        unix = boot = -1
        src = 0
        if msg is not None:
            value = getattr(msg, _UNIX_FIELD, None)
            if isinstance(value, int) and value > _UNIX_2001_US:
                unix = value
            value = getattr(msg, _BOOT_FIELD, None)
            if isinstance(value, int) and value >= 0:
                boot = value
            key = (rec.sysid, rec.compid)
            src = self._index.get(key, -1)
            if src < 0:
                src = self._index[key] = len(self.sources)
                self.sources.append(key)
        self.unix_us.append(unix)
        self.boot_ms.append(boot)
        self.source.append(src)


def check_time_columns(cols: TimeColumns, *, max_skew_s: float = DEFAULT_MAX_SKEW_S
                       ) -> TimeCheck:
    """`check_times` of the records `cols` holds."""
    import numpy as np

    if not max_skew_s > 0 or not math.isfinite(max_skew_s):
        raise ValueError(f"max_skew_s must be a positive number, got {max_skew_s!r}")
    n = len(cols)
    skew_us = max_skew_s * 1e6
    t = (np.frombuffer(cols.t_us, dtype=np.int64).astype(np.float64)
         if isinstance(cols.t_us, array.array) and n else np.array(cols.t_us, dtype=np.float64))
    bad = np.zeros(n, dtype=bool)
    ref = t
    if n >= 3:
        half = TIME_WINDOW // 2
        padded = np.concatenate([np.full(half, np.nan), t, np.full(half, np.nan)])
        windows = np.lib.stride_tricks.sliding_window_view(padded, TIME_WINDOW)
        ref = np.nanmedian(windows, axis=1)
        bad = np.abs(t - ref) > skew_us
    plausible_list = list(cols.t_us)
    where = np.flatnonzero(bad)
    for j in where:
        plausible_list[int(j)] = int(ref[j])
    # time fields inside the messages: the source's boot clock, or a Unix time
    checked = disagree = 0
    last_boot: dict[int, tuple[int, int]] = {}
    unix_like = n > 0 and float(np.median(np.array(plausible_list, dtype=np.float64))
                                ) > _UNIX_2001_US
    t_list = cols.t_us
    unix_col, boot_col, src_col = cols.unix_us, cols.boot_ms, cols.source
    for i in range(n):
        unix = unix_col[i]
        if unix_like and unix >= 0:
            checked += 1
            if abs(t_list[i] - unix) > skew_us:
                disagree += 1
            continue
        boot = boot_col[i]
        if boot < 0:
            continue
        key = src_col[i]
        prev = last_boot.get(key)
        last_boot[key] = (plausible_list[i], boot)
        if prev is None or boot < prev[1]:
            continue  # first of its source, or the autopilot rebooted
        checked += 1
        expected = prev[0] + (boot - prev[1]) * 1000
        if abs(t_list[i] - expected) > skew_us:
            disagree += 1
    steps_back = 0
    back_s = 0.0
    fwd: list[TimeJump] = []
    back: list[TimeJump] = []
    spans: list[tuple[int, int]] = []
    lo = hi = plausible_list[0] if n else 0
    for i in range(1, n):
        step = plausible_list[i] - plausible_list[i - 1]
        if step < 0:
            steps_back += 1
            back_s -= step / 1e6
        if abs(step) > skew_us:
            (fwd if step > 0 else back).append(TimeJump(i, step / 1e6))
            spans.append((lo, hi))
            lo = hi = plausible_list[i]
        else:
            lo = min(lo, plausible_list[i])
            hi = max(hi, plausible_list[i])
    if n:
        spans.append((lo, hi))
    return TimeCheck(
        max_skew_s=max_skew_s, records=n, implausible=tuple(int(i) for i in where),
        plausible_t_us=tuple(plausible_list), steps_back=steps_back, steps_back_s=back_s,
        jumps_forward=tuple(fwd), jumps_back=tuple(back), spans_us=tuple(spans),
        duration_s=sum(b - a for a, b in spans) / 1e6, field_checked=checked,
        field_disagreements=disagree,
    )


__all__ = [
    "DEFAULT_MAX_SKEW_S",
    "TIME_WINDOW",
    "TimeCheck",
    "TimeColumns",
    "TimeJump",
    "check_time_columns",
    "check_times",
]
