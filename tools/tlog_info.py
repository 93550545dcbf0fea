"""`fleettrack tlog info FILE`: what is in a capture, before anyone relies on it.

Systems and components, message types with counts and rates, the duration, which
streams carry positions (and how many of those are lat = lon = 0 "no GPS"
placeholders), what the reader had to skip, and whether the timestamps are to be
believed: a record stamped far from its neighbours (a flipped bit in the timestamp,
which no CRC covers) is counted and shown, and left out of every duration and rate,
which come from the plausible spans of the capture. A file that is not a tlog at all
is called one (exit 2). `summarize` is pure (records in, a `TlogInfo` out); rendering
is in one place (`render`, rich) and `--json` gives the same facts to machines.

`fleettrack tlog split FILE` writes each fleettrack run of a concatenated run tlog to
a file of its own. `add_dialect_argument` / `dialect_of` are the one `--dialect`
option of the tools that read captures (this one and `replay`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from types import ModuleType

    from fleettrack.tlog.reader import TlogCounters, TlogRecord


@dataclass(slots=True)
class _Span:
    count: int = 0
    first_us: int = 0
    last_us: int = 0

    def add(self, t_us: int) -> None:
        if self.count == 0:
            self.first_us = self.last_us = t_us
        self.count += 1
        self.first_us = min(self.first_us, t_us)
        self.last_us = max(self.last_us, t_us)

    @property
    def rate_hz(self) -> float | None:
        """(count - 1) / span: the stream's own rate, not diluted by the rest of the capture."""
        span_s = (self.last_us - self.first_us) / 1e6
        if self.count < 2 or span_s <= 0:
            return None
        return (self.count - 1) / span_s


@dataclass(frozen=True, slots=True)
class ComponentInfo:
    sysid: int
    compid: int
    records: int
    first_s: float
    last_s: float
    message_types: int


@dataclass(frozen=True, slots=True)
class MessageTypeInfo:
    name: str
    msgid: int
    count: int
    rate_hz: float | None
    sources: list[str]


@dataclass(frozen=True, slots=True)
class PositionStreamInfo:
    name: str
    sysid: int
    compid: int
    count: int
    rate_hz: float | None
    zero_fixes: int | None  # None for local-frame messages (no notion of a zero fix)
    frame: str  # "global" or "local"


@dataclass(frozen=True, slots=True)
class FixGapsInfo:
    """The fix gaps of one GLOBAL_POSITION_INT stream: stretches longer than `max_gap_s`
    without a valid fix, in seconds from the stream's first fix (the clock a capture flown
    as the target runs on: `fleettrack.targets.capture_truth` finds the same gaps)."""

    sysid: int
    compid: int
    fixes: int  # valid fixes (zero fixes, repeats and jumps skipped)
    span_s: float  # first fix to last
    max_gap_s: float
    count: int
    total_s: float
    longest_s: float
    longest: tuple[float, float] | None
    gaps: list[tuple[float, float]]
    target: bool  # the stream `--target-from` flies when no --target-sysid is given


@dataclass(frozen=True, slots=True)
class TlogInfo:
    """Everything `tlog info` reports about one capture."""

    file: str
    size_bytes: int
    start_us: int | None
    end_us: int | None
    duration_s: float
    counters: dict[str, Any]
    time: dict[str, Any] = field(default_factory=dict)
    not_a_tlog: str | None = None
    components: list[ComponentInfo] = field(default_factory=list)
    message_types: list[MessageTypeInfo] = field(default_factory=list)
    position_streams: list[PositionStreamInfo] = field(default_factory=list)
    bad_by_msgid: dict[str, int] = field(default_factory=dict)
    fix_gaps: list[FixGapsInfo] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def summarize(
    records: Sequence[TlogRecord], counters: TlogCounters, *, file: str = "", size_bytes: int = 0,
    dialect: str | None = None, max_gap_s: float | None = None,
) -> TlogInfo:
    """Fold a capture's records into a `TlogInfo` (pure; `counters` must be complete).
    Times are the plausible ones (`check_times`): an implausible stamp is replaced by its
    neighbours' for the spans, rates and first/last times. Fix gaps are those longer than
    `max_gap_s` (default `fleettrack.targets.DEFAULT_MAX_GAP_S`)."""
    from fleettrack.tlog.reader import GLOBAL_POSITION_FIELDS, POSITION_TYPES, is_zero_fix
    from fleettrack.tlog.runs import tlog_verdict
    from fleettrack.tlog.times import check_times

    times = check_times(records)
    per_comp: dict[tuple[int, int], _Span] = {}
    comp_types: dict[tuple[int, int], set[str]] = {}
    per_type: dict[str, _Span] = {}
    type_ids: dict[str, int] = {}
    type_sources: dict[str, set[tuple[int, int]]] = {}
    per_pos: dict[tuple[str, int, int], _Span] = {}
    zero: dict[tuple[str, int, int], int] = {}
    bad: dict[str, int] = {}
    for rec, t in zip(records, times.plausible_t_us, strict=True):
        if not rec.ok:
            key = f"{rec.msgid} from {rec.sysid}/{rec.compid} ({rec.error})"
            bad[key] = bad.get(key, 0) + 1
            continue
        src = (rec.sysid, rec.compid)
        name = rec.msg_type or "?"
        per_comp.setdefault(src, _Span()).add(t)
        comp_types.setdefault(src, set()).add(name)
        per_type.setdefault(name, _Span()).add(t)
        type_ids[name] = rec.msgid
        type_sources.setdefault(name, set()).add(src)
        if name in POSITION_TYPES:
            pkey = (name, rec.sysid, rec.compid)
            per_pos.setdefault(pkey, _Span()).add(t)
            if is_zero_fix(rec.msg):
                zero[pkey] = zero.get(pkey, 0) + 1
    start_us, end_us = times.start_us, times.end_us
    duration_s = times.duration_s
    components = [
        ComponentInfo(
            sysid=s, compid=c, records=span.count, first_s=span.first_us / 1e6,
            last_s=span.last_us / 1e6, message_types=len(comp_types[(s, c)]),
        )
        for (s, c), span in sorted(per_comp.items())
    ]
    message_types = [
        MessageTypeInfo(
            name=name, msgid=type_ids[name], count=span.count, rate_hz=span.rate_hz,
            sources=[f"{s}/{c}" for s, c in sorted(type_sources[name])],
        )
        for name, span in sorted(per_type.items(), key=lambda kv: (-kv[1].count, kv[0]))
    ]
    position_streams = [
        PositionStreamInfo(
            name=name, sysid=s, compid=c, count=span.count, rate_hz=span.rate_hz,
            zero_fixes=zero.get((name, s, c), 0) if name in GLOBAL_POSITION_FIELDS else None,
            frame="global" if name in GLOBAL_POSITION_FIELDS else "local",
        )
        for (name, s, c), span in sorted(per_pos.items())
    ]
    return TlogInfo(
        file=file, size_bytes=size_bytes, start_us=start_us, end_us=end_us,
        duration_s=duration_s, counters=counters.as_dict(), time=times.as_dict(),
        not_a_tlog=tlog_verdict(counters, size_bytes, dialect=dialect) if file else None,
        components=components,
        message_types=message_types, position_streams=position_streams,
        bad_by_msgid=dict(sorted(bad.items(), key=lambda kv: -kv[1])),
        fix_gaps=fix_gaps_of(records, [t / 1e6 for t in times.plausible_t_us], max_gap_s),
    )


def summarize_stream(
    records: Iterable[TlogRecord], counters: TlogCounters, *, file: str = "",
    size_bytes: int = 0, dialect: str | None = None, max_gap_s: float | None = None,
) -> TlogInfo:
    """`summarize` of a stream of records that keeps none of them: one pass folds each record
    into compact columns (`_Columns`: its stamp, source, kind and time fields, some 40 bytes,
    where a decoded record costs over a kilobyte), the rest is done from those. `counters`
    must be the stream's, complete once it is exhausted. Held equal to `summarize` by a test."""
    from fleettrack.tlog.reader import GLOBAL_POSITION_FIELDS
    from fleettrack.tlog.runs import tlog_verdict
    from fleettrack.tlog.times import check_time_columns

    cols = _Columns()
    for rec in records:
        cols.add(rec)
    times = check_time_columns(cols.times)
    plausible = times.plausible_t_us
    per_comp: dict[tuple[int, int], _Span] = {}
    comp_types: dict[tuple[int, int], set[str]] = {}
    per_type: dict[str, _Span] = {}
    type_ids: dict[str, int] = {}
    type_sources: dict[str, set[tuple[int, int]]] = {}
    per_pos: dict[tuple[str, int, int], _Span] = {}
    zero: dict[tuple[str, int, int], int] = {}
    bad: dict[str, int] = {}
    kinds, sources = cols.kinds, cols.sources
    for i, t in enumerate(plausible):
        kind = kinds[cols.kind[i]]
        if isinstance(kind, str):
            bad[kind] = bad.get(kind, 0) + 1
            continue
        name, msgid, position = kind
        src = sources[cols.source[i]]
        per_comp.setdefault(src, _Span()).add(t)
        comp_types.setdefault(src, set()).add(name)
        per_type.setdefault(name, _Span()).add(t)
        type_ids[name] = msgid
        type_sources.setdefault(name, set()).add(src)
        if position:
            pkey = (name, *src)
            per_pos.setdefault(pkey, _Span()).add(t)
            if cols.zero[i]:
                zero[pkey] = zero.get(pkey, 0) + 1
    streams: dict[tuple[int, int], list[tuple[float, float, int, int, int]]] = {}
    zeros: dict[tuple[int, int], int] = {}
    for j, i in enumerate(cols.fix_at):
        src = sources[cols.source[i]]
        if cols.zero[i]:
            zeros[src] = zeros.get(src, 0) + 1
            continue
        streams.setdefault(src, []).append((plausible[i] / 1e6, cols.fix_boot_ms[j] / 1000.0,
                                            cols.fix_lat[j], cols.fix_lon[j], cols.fix_alt[j]))
    return TlogInfo(
        file=file, size_bytes=size_bytes, start_us=times.start_us, end_us=times.end_us,
        duration_s=times.duration_s, counters=counters.as_dict(), time=times.as_dict(),
        not_a_tlog=tlog_verdict(counters, size_bytes, dialect=dialect) if file else None,
        components=_components(per_comp, comp_types),
        message_types=_message_types(per_type, type_ids, type_sources),
        position_streams=[
            PositionStreamInfo(
                name=name, sysid=s, compid=c, count=span.count, rate_hz=span.rate_hz,
                zero_fixes=zero.get((name, s, c), 0) if name in GLOBAL_POSITION_FIELDS
                else None, frame="global" if name in GLOBAL_POSITION_FIELDS else "local",
            )
            for (name, s, c), span in sorted(per_pos.items())
        ],
        bad_by_msgid=dict(sorted(bad.items(), key=lambda kv: -kv[1])),
        fix_gaps=_fix_gaps(streams, zeros, max_gap_s),
    )


class _Columns:
    """Per record, what `summarize_stream` needs, in arrays: the time columns, an index into
    `kinds` ((name, msgid, is a position) for a record that decoded, the "msgid from
    sys/comp (why)" key for one that did not), a zero-fix flag, and for each
    GLOBAL_POSITION_INT its record index and fields (`fix_*`)."""

    def __init__(self) -> None:
        import array

        from fleettrack.tlog.times import TimeColumns

        self.times = TimeColumns()
        self.kind = array.array("I")
        self.zero = array.array("B")
        self.source = self.times.source
        self.sources = self.times.sources
        self.kinds: list[tuple[str, int, bool] | str] = []
        self._kind_index: dict[Any, int] = {}
        self.fix_at = array.array("q")
        self.fix_boot_ms = array.array("q")
        self.fix_lat = array.array("q")
        self.fix_lon = array.array("q")
        self.fix_alt = array.array("q")

    def add(self, rec: TlogRecord) -> None:
        from fleettrack.mavlink import framing
        from fleettrack.tlog.reader import POSITION_TYPES, is_zero_fix

        index = len(self.times)
        self.times.add(rec)
        if rec.ok:
            name = rec.msg_type or "?"
            key: Any = (name, rec.msgid, name in POSITION_TYPES)
        else:  # a source index is kept for decoded records only: the key names it
            key = f"{rec.msgid} from {rec.sysid}/{rec.compid} ({rec.error})"
        k = self._kind_index.get(key)
        if k is None:
            k = self._kind_index[key] = len(self.kinds)
            self.kinds.append(key)
        self.kind.append(k)
        zero = rec.ok and key[2] and is_zero_fix(rec.msg)
        self.zero.append(bool(zero))
        if rec.ok and rec.msgid == framing.MSG_GLOBAL_POSITION_INT:
            m: Any = rec.msg
            self.fix_at.append(index)
            self.fix_boot_ms.append(int(m.time_boot_ms))
            self.fix_lat.append(int(m.lat))
            self.fix_lon.append(int(m.lon))
            self.fix_alt.append(int(m.alt))


def _components(per_comp: dict[tuple[int, int], _Span],
                comp_types: dict[tuple[int, int], set[str]]) -> list[ComponentInfo]:
    return [
        ComponentInfo(
            sysid=s, compid=c, records=span.count, first_s=span.first_us / 1e6,
            last_s=span.last_us / 1e6, message_types=len(comp_types[(s, c)]),
        )
        for (s, c), span in sorted(per_comp.items())
    ]


def _message_types(per_type: dict[str, _Span], type_ids: dict[str, int],
                   type_sources: dict[str, set[tuple[int, int]]]) -> list[MessageTypeInfo]:
    return [
        MessageTypeInfo(
            name=name, msgid=type_ids[name], count=span.count, rate_hz=span.rate_hz,
            sources=[f"{s}/{c}" for s, c in sorted(type_sources[name])],
        )
        for name, span in sorted(per_type.items(), key=lambda kv: (-kv[1].count, kv[0]))
    ]


def fix_gaps_of(records: Sequence[TlogRecord], times_s: Sequence[float],
                max_gap_s: float | None = None) -> list[FixGapsInfo]:
    """The fix gaps of every GLOBAL_POSITION_INT stream with two valid fixes or more, read and
    cleaned as a capture flown as the target is (`fleettrack.targets`). Pure."""
    from fleettrack import targets

    streams, zeros = targets.position_streams(records, times_s=times_s)
    return _fix_gaps(streams, zeros, max_gap_s)


def _fix_gaps(streams: dict[tuple[int, int], list[tuple[float, float, int, int, int]]],
              zeros: Mapping[tuple[int, int], int], max_gap_s: float | None
              ) -> list[FixGapsInfo]:
    from fleettrack import targets

    gap = targets.DEFAULT_MAX_GAP_S if max_gap_s is None else max_gap_s
    if not streams:
        return []
    target = targets.busiest(streams)
    out = []
    for key in sorted(streams):
        fx = targets.clean_fixes(key, streams[key], zeros.get(key, 0))
        if fx.t_s.size < 2:
            continue
        gaps = list(targets.fix_gaps(fx, gap))
        lengths = [b - a for a, b in gaps]
        i = max(range(len(gaps)), key=lengths.__getitem__) if gaps else None
        gaps = [(round(a, 3), round(b, 3)) for a, b in gaps]
        out.append(FixGapsInfo(
            sysid=key[0], compid=key[1], fixes=int(fx.t_s.size),
            span_s=round(float(fx.t_s[-1]), 3), max_gap_s=gap, count=len(gaps),
            total_s=round(float(sum(lengths)), 3),
            longest_s=round(lengths[i], 3) if i is not None else 0.0,
            longest=gaps[i] if i is not None else None, gaps=gaps, target=key == target))
    return out


def _fmt_rate(rate: float | None) -> str:
    return "-" if rate is None else f"{rate:.2f}"


def render(info: TlogInfo, console: Any) -> None:
    """The human view: rich tables on `console` (the one place this tool prints)."""
    from datetime import UTC, datetime

    from rich.table import Table

    def when(t_us: int | None) -> str:
        if t_us is None:
            return "-"
        try:
            return datetime.fromtimestamp(t_us / 1e6, UTC).isoformat(timespec="milliseconds")
        except (ValueError, OverflowError, OSError):  # not a date: say the number
            return f"{t_us:,} us"

    c = info.counters
    overview = Table(title=f"tlog {info.file}", show_header=False)
    overview.add_column("what", style="bold")
    overview.add_column("value")
    overview.add_row("size", f"{info.size_bytes:,} bytes")
    overview.add_row("start / end (UTC)", f"{when(info.start_us)} / {when(info.end_us)}")
    tm = info.time
    spans = len(tm.get("spans", ())) if tm else 0
    overview.add_row("duration", f"{info.duration_s:.1f} s"
                     + (f" (in {spans} spans, split at jumps)" if spans > 1 else ""))
    if tm:
        style = "yellow" if tm["implausible"] else None
        overview.add_row("implausible timestamps",
                         f"{tm['implausible']:,} (> {tm['max_skew_s']:g} s from their "
                         "neighbours; left out of durations and rates)"
                         + (f": records {', '.join(map(str, tm['implausible_records'][:8]))}"
                            + (" ..." if tm["implausible"] > 8 else "")
                            if tm["implausible"] else ""), style=style)
        jumps = ", ".join(f"{j['step_s']:+.3f} s at record {j['record']}"
                          for j in tm["jumps"][:4]) + (" ..." if len(tm["jumps"]) > 4 else "")
        overview.add_row("time jumps", f"{tm['jumps_forward']:,} forward, "
                         f"{tm['jumps_back']:,} back" + (f": {jumps}" if jumps else ""),
                         style="yellow" if tm["jumps"] else None)
        overview.add_row("steps back", f"{tm['steps_back']:,} ({tm['steps_back_s']:.3f} s "
                         "in all)")
        overview.add_row("message time fields", f"{tm['field_checked']:,} checked, "
                         f"{tm['field_disagreements']:,} disagree with their record's stamp")
    overview.add_row("records", f"{c['records']:,} (MAVLink 2: {c['mavlink2']:,}, "
                                 f"MAVLink 1: {c['mavlink1']:,}, signed: {c['signed']:,})")
    overview.add_row("decoded", f"{c['decoded']:,}")
    overview.add_row("bad CRC", f"{c['bad_crc']:,}")
    overview.add_row("unknown msgid", f"{c['unknown_msgid']:,}")
    overview.add_row("undecodable", f"{c['undecodable']:,}")
    overview.add_row("skipped bytes", f"{c['skipped_bytes']:,} in {c['resyncs']:,} runs")
    overview.add_row("truncated tail", f"yes ({c['tail_bytes']} bytes)" if c["truncated_tail"]
                     else "no")
    console.print(overview)

    comps = Table(title="systems / components")
    for col in ("sysid", "compid", "records", "types", "first (s)", "last (s)"):
        comps.add_column(col, justify="right")
    t0 = (info.start_us or 0) / 1e6
    for comp in info.components:
        comps.add_row(str(comp.sysid), str(comp.compid), f"{comp.records:,}",
                      str(comp.message_types), f"{comp.first_s - t0:.1f}",
                      f"{comp.last_s - t0:.1f}")
    console.print(comps)

    types = Table(title="message types")
    types.add_column("type")
    types.add_column("id", justify="right")
    types.add_column("count", justify="right")
    types.add_column("rate (Hz)", justify="right")
    types.add_column("from (sys/comp)")
    for mt in info.message_types:
        types.add_row(mt.name, str(mt.msgid), f"{mt.count:,}", _fmt_rate(mt.rate_hz),
                      " ".join(mt.sources))
    console.print(types)

    pos = Table(title="position streams")
    for col in ("type", "frame", "sys/comp", "count", "rate (Hz)", "zero fixes"):
        pos.add_column(col, justify="left" if col in ("type", "frame") else "right")
    for ps in info.position_streams:
        zero = "-" if ps.zero_fixes is None else f"{ps.zero_fixes:,}"
        style = "yellow" if ps.zero_fixes and ps.zero_fixes == ps.count else None
        pos.add_row(ps.name, ps.frame, f"{ps.sysid}/{ps.compid}", f"{ps.count:,}",
                    _fmt_rate(ps.rate_hz), zero, style=style)
    if not info.position_streams:
        pos.add_row("(none)", "", "", "", "", "")
    console.print(pos)

    render_fix_gaps(info.fix_gaps, console)

    if info.bad_by_msgid:
        bad = Table(title="records that did not decode")
        bad.add_column("msgid from sys/comp (why)")
        bad.add_column("count", justify="right")
        for key, n in info.bad_by_msgid.items():
            bad.add_row(key, f"{n:,}")
        console.print(bad)


def render_fix_gaps(streams: Sequence[FixGapsInfo], console: Any) -> None:
    """Per position stream: its fix gaps, yellow where it has any (the path flown there as a
    target is interpolated, and left out of the score)."""
    from rich.table import Table

    if not streams:
        return
    limit = streams[0].max_gap_s
    table = Table(title=f"fix gaps (no position fix for > {limit:g} s)",
                  caption="times: seconds from the stream's first fix, the clock a capture "
                  "flown as the target runs on")
    for col in ("sys/comp", "target", "fixes", "gaps", "total (s)", "longest (s)", "when"):
        table.add_column(col, justify="left" if col in ("target", "when") else "right")
    for fg in streams:
        when = ", ".join(f"{a:.1f}-{b:.1f}" for a, b in fg.gaps[:6])
        if len(fg.gaps) > 6:
            when += f" ... ({len(fg.gaps) - 6} more)"
        table.add_row(f"{fg.sysid}/{fg.compid}", "yes" if fg.target else "", f"{fg.fixes:,}",
                      str(fg.count), f"{fg.total_s:.1f}", f"{fg.longest_s:.1f}",
                      when or "none", style="yellow" if fg.count else None)
    console.print(table)


def add_dialect_argument(parser: argparse.ArgumentParser) -> None:
    """The one `--dialect` option of the tools that read captures."""
    from fleettrack.tlog.reader import DEFAULT_DIALECT

    parser.add_argument("--dialect", default=None, metavar="MODULE",
                        help="pymavlink dialect module to decode with (default "
                             f"{DEFAULT_DIALECT}; a fleettrack run: "
                             "fleettrack.mavlink.generated.fleettrack)")


def capture_file_error(path: Path) -> str | None:
    """Why `path` cannot be read as a capture (one line, what to pass), or None."""
    if not path.is_file():
        return f"{path} is not a file; pass the path of a .tlog capture"
    return None


def dialect_of(args: argparse.Namespace) -> ModuleType:
    """The dialect module `--dialect` names; ValueError (one line, what to pass) if unusable."""
    from fleettrack.tlog.reader import load_dialect

    try:
        return load_dialect(args.dialect)
    except (ImportError, TypeError) as exc:
        raise ValueError(f"--dialect {args.dialect!r} is not usable ({exc}); pass a pymavlink "
                         "dialect module, e.g. pymavlink.dialects.v20.common") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="tlog_command", metavar="ACTION", required=True)
    info = sub.add_parser("info", help="summarize a capture: sources, types, rates, positions",
                          description="Summarize a .tlog capture.")
    info.add_argument("file", metavar="FILE", type=Path, help="the .tlog capture")
    info.add_argument("--json", action="store_true", help="print machine-readable JSON instead")
    info.add_argument("--max-gap", type=float, default=None, metavar="S",
                      help="report stretches longer than S seconds without a position fix "
                      "as fix gaps (default 5, as a scenario's target.max_gap_s)")
    add_dialect_argument(info)
    split = sub.add_parser("split", help="write each fleettrack run of a tlog to its own file",
                           description="Split a tlog holding several fleettrack runs "
                           "(concatenated captures) into one file per run.")
    split.add_argument("file", metavar="FILE", type=Path, help="the .tlog capture")
    split.add_argument("--out", type=Path, default=None, metavar="DIR",
                       help="where the parts go (default: beside FILE)")


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from fleettrack.tlog.reader import TlogCounters, iter_tlog

    err = Console(stderr=True, soft_wrap=True)
    path: Path = args.file
    if (problem := capture_file_error(path)) is not None:
        err.print(f"[red]error:[/] {problem}", highlight=False)
        return 2
    if args.tlog_command == "split":
        return _split(path, args.out or path.parent, err)
    if args.max_gap is not None and not (math.isfinite(args.max_gap) and args.max_gap > 0):
        err.print(f"[red]error:[/] --max-gap must be a finite number of seconds > 0, got "
                  f"{args.max_gap:g}", highlight=False)
        return 2
    try:
        dialect = dialect_of(args)
    except ValueError as exc:
        err.print(f"[red]error:[/] {exc}", highlight=False)
        return 2
    counters = TlogCounters()
    info = summarize_stream(iter_tlog(path, dialect=dialect, counters=counters), counters,
                            file=str(path), size_bytes=path.stat().st_size,
                            dialect=dialect.__name__, max_gap_s=args.max_gap)
    if args.json:
        sys.stdout.write(json.dumps(info.as_dict(), indent=2) + "\n")
    else:
        render(info, Console())
    if info.not_a_tlog is not None:
        err.print(f"[red]error:[/] {path}: {info.not_a_tlog}", highlight=False)
        return 2
    return 0


def _split(path: Path, out: Path, err: Any) -> int:
    from fleettrack.tlog.runs import split_runs

    try:
        files = split_runs(path, out)
    except OSError as exc:
        err.print(f"[red]error:[/] cannot write the parts to {out}: {exc.strerror}",
                  highlight=False)
        return 2
    for f in files:
        err.print(f"wrote {f}", highlight=False)
    if len(files) < 2:
        err.print(f"{path} holds one run (or no run header): nothing to split", highlight=False)
    return 0
