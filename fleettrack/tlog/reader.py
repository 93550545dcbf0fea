"""Read `.tlog` captures: frame records ourselves, decode with pymavlink's generated codec.

A tlog record is an 8-byte big-endian microsecond UNIX timestamp followed by one
raw MAVLink packet (v1 magic 0xFE or v2 magic 0xFD; a v2 packet with
`incompat_flags & 0x01` carries a 13-byte signature). There is no record length
in the file, so the packet header is the only framing there is.

Why frame here rather than hand the file to `mavutil.mavlogfile`: mavutil keeps
module state, polls the wall clock and turns corrupt data into `BAD_DATA`
messages with no record boundaries. Real captures contain packets whose CRC
fails although the framing is intact, garbage between records and a cut last
record; the reader has to report each of those exactly and never invent a
message. It therefore

- frames each record from the header length (+13 when signed);
- trusts a frame whose CRC checks; a frame whose CRC fails (or whose message
  id the dialect does not know) is trusted only when it sits where a record
  would sit: its timestamp is near the previous record's and the next record
  starts right after it. Otherwise the bytes are garbage;
- on garbage, scans forward for the next plausible record and counts the
  skipped bytes;
- reports a cut last record (`truncated_tail`) instead of decoding it.

Two ways in, one walker: `iter_tlog` / `read_tlog` walk a whole file in
memory (mmap for paths), and `TlogParser` is the sans-IO incremental form
(`feed(bytes)` -> records, `close()` at EOF), for following a file that is still
being written; both are `TlogParser.walk`. A capture whose framing is clean is
also hopped through by `framing.iter_tlog_frames` (`check_one_run` here, and
`evaluation.runlog.load_run`), which gives the walker's records or refuses: the
tests hold it to the walker, on the real captures and on synthetic ones.

Nothing here reads the clock or touches a socket; zero fixes (lat = lon = 0)
are records like any other at this layer: see `is_zero_fix`.
"""

from __future__ import annotations

import array
import importlib
import logging
import math
import mmap
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

from fleettrack.mavlink.framing import (
    MARKERS,
    MIN_PROBE,
    MSG_STATUSTEXT,
    FrameError,
    crc_ok,
    is_signed,
    iter_tlog_frames,
    next_magic,
    packet_ids,
    packet_length,
    wire_version,
)

logger = logging.getLogger(__name__)

DEFAULT_DIALECT = "pymavlink.dialects.v20.ardupilotmega"
"""Dialect used when the caller passes none; the project dialect can be passed instead."""

TIMESTAMP_LEN = 8
# timestamp + the bytes needed to know a packet's length
_MIN_PROBE = TIMESTAMP_LEN + MIN_PROBE

BAD_CRC = "bad_crc"
"""`TlogRecord.error`: the packet frames but its CRC (with the dialect's CRC_EXTRA) fails."""
UNKNOWN_MSGID = "unknown_msgid"
"""`TlogRecord.error`: the dialect has no such message id, so it can be neither checked nor
decoded; pass the dialect that defines it."""
UNDECODABLE = "undecodable"
"""`TlogRecord.error`: the CRC checks but pymavlink could not build the message."""

DEFAULT_MAX_TIME_JUMP_S = 24 * 3600.0
"""How far a record's timestamp may be from the previous one before an unverifiable frame
(bad CRC / unknown id) at that place is taken for garbage. mavutil uses 3 days."""


@dataclass(frozen=True, slots=True)
class TlogRecord:
    """One record of a capture: its timestamp, the raw packet bytes exactly as stored, and
    the decoded message, or `msg=None` with `error` saying why (one of `BAD_CRC`,
    `UNKNOWN_MSGID`, `UNDECODABLE`). `signed` is the packet's signature flag; the
    signature itself is not verified here (no key at this layer)."""

    t_us: int
    raw: bytes
    msg: Any | None
    error: str | None
    signed: bool

    @property
    def ok(self) -> bool:
        """True when the packet checked and decoded: the only records fit to replay."""
        return self.error is None

    @property
    def t_s(self) -> float:
        return self.t_us / 1e6

    @property
    def mavlink_version(self) -> int:
        return wire_version(self.raw)

    @property
    def sysid(self) -> int:
        return packet_ids(self.raw)[1]

    @property
    def compid(self) -> int:
        return packet_ids(self.raw)[2]

    @property
    def seq(self) -> int:
        return packet_ids(self.raw)[0]

    @property
    def msgid(self) -> int:
        """Message id from the header, available even when the packet did not decode."""
        return packet_ids(self.raw)[3]

    @property
    def msg_type(self) -> str | None:
        """Message name (e.g. "HEARTBEAT"), or None when the packet did not decode."""
        return None if self.msg is None else self.msg.get_type()


@dataclass(slots=True)
class TlogCounters:
    """What a read found, counted as it goes (live: updated while records are yielded).

    `records` counts every framed record, decoded or not:
    records == decoded + bad_crc + unknown_msgid + undecodable. Bytes that were no
    record are `skipped_bytes` (in `resyncs` separate runs); a cut last record is
    `truncated_tail` with its `tail_bytes`, and is neither a record nor skipped."""

    records: int = 0
    decoded: int = 0
    bad_crc: int = 0
    unknown_msgid: int = 0
    undecodable: int = 0
    signed: int = 0
    mavlink1: int = 0
    mavlink2: int = 0
    skipped_bytes: int = 0
    resyncs: int = 0
    truncated_tail: bool = False
    tail_bytes: int = 0
    decoded_bytes: int = 0  # file bytes (timestamps included) in records that decoded
    unknown_bytes: int = 0  # ... in well-placed records of ids the dialect does not know

    def as_dict(self) -> dict[str, int | bool]:
        return asdict(self)


@dataclass(frozen=True, slots=True)
class TlogCapture:
    """A whole capture in memory: its records in file order and the counters of the read."""

    records: list[TlogRecord]
    counters: TlogCounters


# message type -> (latitude field, longitude field), degE7 on the wire
GLOBAL_POSITION_FIELDS: dict[str, tuple[str, str]] = {
    "GLOBAL_POSITION_INT": ("lat", "lon"),
    "GLOBAL_POSITION_INT_COV": ("lat", "lon"),
    "GPS_RAW_INT": ("lat", "lon"),
    "GPS2_RAW": ("lat", "lon"),
    "GPS_INPUT": ("lat", "lon"),
    "HIL_GPS": ("lat", "lon"),
    "HIL_STATE": ("lat", "lon"),
    "HIL_STATE_QUATERNION": ("lat", "lon"),
    "FOLLOW_TARGET": ("lat", "lon"),
    "GPS_GLOBAL_ORIGIN": ("latitude", "longitude"),
    "HOME_POSITION": ("latitude", "longitude"),
    "SET_POSITION_TARGET_GLOBAL_INT": ("lat_int", "lon_int"),
    "POSITION_TARGET_GLOBAL_INT": ("lat_int", "lon_int"),
}
"""Messages that carry a geodetic position, and where."""

LOCAL_POSITION_TYPES: frozenset[str] = frozenset(
    {
        "LOCAL_POSITION_NED",
        "LOCAL_POSITION_NED_COV",
        "POSITION_TARGET_LOCAL_NED",
        "SET_POSITION_TARGET_LOCAL_NED",
        "ODOMETRY",
        "VISION_POSITION_ESTIMATE",
    }
)
"""Messages that carry a position in a local frame (no notion of a zero fix)."""

POSITION_TYPES: frozenset[str] = frozenset(GLOBAL_POSITION_FIELDS) | LOCAL_POSITION_TYPES


def is_zero_fix(msg: Any) -> bool:
    """True for a geodetic position message with lat = lon = 0: the "no GPS" placeholder
    autopilots send. Reported, not dropped, at this layer: whoever uses positions decides."""
    names = GLOBAL_POSITION_FIELDS.get(msg.get_type())
    if names is None:
        return False
    return getattr(msg, names[0], None) == 0 and getattr(msg, names[1], None) == 0


def load_dialect(dialect: ModuleType | str | None = None) -> ModuleType:
    """The pymavlink-generated dialect module to decode with: a module, a dotted name, or
    None for `DEFAULT_DIALECT`. Checked here so a wrong module fails at once, clearly."""
    if dialect is None:
        dialect = DEFAULT_DIALECT
    module = importlib.import_module(dialect) if isinstance(dialect, str) else dialect
    if not hasattr(module, "MAVLink") or not hasattr(module, "MAVError"):
        raise TypeError(
            f"dialect {module.__name__!r} is not a pymavlink-generated module "
            "(it has no MAVLink class); pass e.g. pymavlink.dialects.v20.common"
        )
    return module


# outcomes of probing one offset
_RECORD, _REJECT, _PARTIAL, _NEED_MORE = range(4)


class TlogParser:
    """Incremental, sans-IO tlog parser: `feed(bytes)` returns the records completed so far,
    `close()` ends the stream (a cut last record is reported there). `counters` is live.

    The same instance also serves the whole-buffer walk of `iter_tlog`; it keeps its own
    `MAVLink` codec object, so parsers do not share state."""

    def __init__(
        self,
        dialect: ModuleType | str | None = None,
        *,
        counters: TlogCounters | None = None,
        max_time_jump_s: float = DEFAULT_MAX_TIME_JUMP_S,
    ) -> None:
        if not max_time_jump_s > 0:
            raise ValueError(f"max_time_jump_s must be positive, got {max_time_jump_s!r}")
        self._dialect = load_dialect(dialect)
        self._mav = self._dialect.MAVLink(None)
        self._mav.robust_parsing = False
        self._mav_error: type[Exception] = self._dialect.MAVError
        self._unknown_id = getattr(self._dialect, "MAVLINK_MSG_ID_UNKNOWN", -2)
        # pymavlink skips CRC checks when MAV_IGNORE_CRC is set in the environment; a
        # reader that reports bad CRCs must not silently stop doing so.
        self._check_crc_ourselves = bool(getattr(self._dialect, "MAVLINK_IGNORE_CRC", 0))
        self._max_jump_us = int(max_time_jump_s * 1e6)
        self.counters = counters if counters is not None else TlogCounters()
        self._last_t_us: int | None = None
        self._before_t_us: int | None = None
        self._buf = bytearray()
        self._skipping = False  # the stream ended (so far) inside a run of garbage
        self._pending_skip = 0  # garbage bytes already consumed in that run
        self._closed = False

    # -- incremental interface -------------------------------------------------------

    def feed(self, data: bytes | bytearray | memoryview) -> list[TlogRecord]:
        """Add bytes; return the records they complete. Bytes that may still begin a record
        are kept until more data (or `close`) decides."""
        if self._closed:
            raise RuntimeError("TlogParser.feed() after close()")
        self._buf += data
        out, consumed = self._walk_collect(self._buf, final=False)
        del self._buf[:consumed]
        return out

    def close(self) -> list[TlogRecord]:
        """End of stream: decide on the bytes held back; a cut record becomes `truncated_tail`."""
        if self._closed:
            return []
        self._closed = True
        out, _ = self._walk_collect(self._buf, final=True)
        self._buf = bytearray()
        return out

    def _walk_collect(self, buf: Any, final: bool) -> tuple[list[TlogRecord], int]:
        end = [0]
        out = list(self.walk(buf, final=final, consumed=end))
        return out, end[0]

    # -- the framing walk ------------------------------------------------------------

    def walk(self, buf: Any, *, final: bool = True, consumed: list[int] | None = None
             ) -> Iterator[TlogRecord]:
        """Yield the records in `buf` (bytes, bytearray or mmap: anything with `find`).

        With `final=False` the walk stops where it needs more data, and `consumed[0]` is
        set to the offset up to which `buf` is done with. With `final=True` `buf` is the
        rest of the stream and the tail is settled."""
        n = len(buf)
        pos = 0
        skip_from: int | None = 0 if self._skipping else None
        tail_at: int | None = None
        magic_cache = [-1, -1]
        # Resuming inside garbage: offset 0 was kept only because it might become a
        # candidate; probe it (as the whole-file walk would) only if it is one.
        search = skip_from is not None
        while pos < n:
            if search:
                search = False
                nxt = self._next_candidate(buf, pos, magic_cache)
                if nxt is None:
                    # no magic further on: nothing before n - 8 can start a record
                    pos = n if final else max(pos, n - TIMESTAMP_LEN)
                    break
                pos = nxt
            kind, rec, end = self._probe(buf, pos, n, final, chained=skip_from is None)
            if kind == _RECORD:
                assert rec is not None
                if skip_from is not None:
                    self._note_skip(pos - skip_from)
                    skip_from = None
                    tail_at = None
                self._count(rec)
                yield rec
                pos = end
                continue
            if kind == _NEED_MORE:
                break
            if kind == _PARTIAL and tail_at is None:
                tail_at = pos
            if skip_from is None:
                skip_from = pos
            # garbage here: the next record can only start where byte +8 is a magic
            pos += 1
            search = True
        if final:
            if skip_from is not None:
                if tail_at is not None:
                    self._pending_skip += tail_at - skip_from
                    self.counters.truncated_tail = True
                    self.counters.tail_bytes = n - tail_at
                    logger.info("tlog ends with a cut record (%d bytes)", n - tail_at)
                    self._note_skip(0)
                else:
                    self._note_skip(n - skip_from)
            self._skipping = False
        else:
            if skip_from is not None:
                self._pending_skip += pos - skip_from
            self._skipping = skip_from is not None
        if consumed is not None:
            consumed[0] = pos

    def _note_skip(self, nbytes: int) -> None:
        total = self._pending_skip + nbytes
        self._pending_skip = 0
        if total > 0:
            self.counters.skipped_bytes += total
            self.counters.resyncs += 1
            logger.debug("tlog: skipped %d bytes of garbage", total)

    @staticmethod
    def _next_candidate(buf: Any, start: int, cache: list[int]) -> int | None:
        """Smallest offset p >= start whose byte p+8 is a MAVLink magic, or None."""
        hit = next_magic(buf, start + TIMESTAMP_LEN, cache)
        return None if hit is None else hit - TIMESTAMP_LEN

    def _time_plausible(self, t_us: int) -> bool:
        """Near the last record's stamp, or the one before it (the last may be the wild one)."""
        last, before = self._last_t_us, self._before_t_us
        return (last is None or abs(t_us - last) <= self._max_jump_us
                or (before is not None and abs(t_us - before) <= self._max_jump_us))

    def _probe(self, buf: Any, pos: int, n: int, final: bool, *, chained: bool = False
               ) -> tuple[int, TlogRecord | None, int]:
        """Is there a record at `pos`? -> (_RECORD, record, end) / _REJECT / _PARTIAL (looks
        like a record cut by EOF; final only) / _NEED_MORE (cannot tell yet; not final)."""
        avail = n - pos
        if avail < _MIN_PROBE:
            if not final:
                return _NEED_MORE, None, pos
            if avail > TIMESTAMP_LEN and buf[pos + TIMESTAMP_LEN] not in MARKERS:
                return _REJECT, None, pos
            if avail >= TIMESTAMP_LEN and not self._time_plausible(
                int.from_bytes(buf[pos : pos + TIMESTAMP_LEN], "big")
            ):
                return _REJECT, None, pos
            return _PARTIAL, None, pos
        plen = packet_length(buf, pos + TIMESTAMP_LEN)
        if plen is None:
            return _REJECT, None, pos
        end = pos + TIMESTAMP_LEN + plen
        t_us = int.from_bytes(buf[pos : pos + TIMESTAMP_LEN], "big")
        if end > n:
            if not final:
                return _NEED_MORE, None, pos
            return (_PARTIAL if self._time_plausible(t_us) else _REJECT), None, pos
        raw = bytes(buf[pos + TIMESTAMP_LEN : end])
        msg, error = self._decode(raw)
        if error is not None:
            # An unverifiable frame is a record only where a record would be.
            # Its stamp is near the last record's, or (a flipped bit in the stamp, which no
            # CRC covers) it starts right where the last record ended and the next
            # record follows it in time with the last one.
            time_ok = self._time_plausible(t_us)
            if not time_ok and not (chained and self._last_t_us is not None):
                return _REJECT, None, pos
            ref_us = t_us if time_ok else self._last_t_us
            assert ref_us is not None
            follows = self._record_follows(buf, end, n, ref_us, final)
            if follows is None:
                return _NEED_MORE, None, pos
            if not follows:
                return _REJECT, None, pos
        signed = is_signed(raw)
        return _RECORD, TlogRecord(t_us, raw, msg, error, signed), end

    def _record_follows(self, buf: Any, at: int, n: int, t_us: int, final: bool) -> bool | None:
        """Does a record (plausibly) start at `at`: its header frames and its stamp is near
        `t_us`, or it is a whole packet whose CRC checks? None: cannot tell yet."""
        if n - at < _MIN_PROBE:
            # EOF (or a cut record) right after: as good as it gets at the end
            return True if final else None
        plen = packet_length(buf, at + TIMESTAMP_LEN)
        if plen is None:
            return False
        t_next = int.from_bytes(buf[at : at + TIMESTAMP_LEN], "big")
        if abs(t_next - t_us) <= self._max_jump_us:
            return True
        # the next stamp is wild (a flipped bit?): the next packet checks, or the record
        # after it frames and is stamped near `t_us`
        end = at + TIMESTAMP_LEN + plen
        if end > n:
            return None if not final else False
        _, error = self._decode(bytes(buf[at + TIMESTAMP_LEN : end]))
        if error is None:
            return True
        if n - end < _MIN_PROBE:
            return True if final else None
        if packet_length(buf, end + TIMESTAMP_LEN) is None:
            return False
        t_after = int.from_bytes(buf[end : end + TIMESTAMP_LEN], "big")
        return abs(t_after - t_us) <= self._max_jump_us

    def _decode(self, raw: bytes) -> tuple[Any | None, str | None]:
        try:
            msg = self._mav.decode(bytearray(raw))
        except self._mav_error as exc:
            text = str(getattr(exc, "message", exc))
            if "CRC" in text:
                return None, BAD_CRC
            logger.debug("tlog: undecodable packet: %s", text)
            return None, UNDECODABLE
        except Exception as exc:  # pymavlink raises assorted errors on odd payloads
            logger.debug("tlog: undecodable packet: %r", exc)
            return None, UNDECODABLE
        if msg.get_msgId() == self._unknown_id:
            return None, UNKNOWN_MSGID
        if self._check_crc_ourselves and not self._crc_ok(raw, msg.get_msgId()):
            return None, BAD_CRC
        return msg, None

    def _crc_ok(self, raw: bytes, msgid: int) -> bool:
        return crc_ok(raw, self._dialect.mavlink_map[msgid].crc_extra)

    def _count(self, rec: TlogRecord) -> None:
        c = self.counters
        c.records += 1
        if wire_version(rec.raw) == 2:
            c.mavlink2 += 1
        else:
            c.mavlink1 += 1
        if rec.signed:
            c.signed += 1
        if rec.error is None:
            c.decoded += 1
            c.decoded_bytes += TIMESTAMP_LEN + len(rec.raw)
        elif rec.error == UNKNOWN_MSGID:
            c.unknown_msgid += 1
            c.unknown_bytes += TIMESTAMP_LEN + len(rec.raw)
        elif rec.error == BAD_CRC:
            c.bad_crc += 1
        else:
            c.undecodable += 1
        self._before_t_us = self._last_t_us
        self._last_t_us = rec.t_us


Source = bytes | bytearray | memoryview | str | os.PathLike[str]


def iter_tlog(
    source: Source,
    *,
    dialect: ModuleType | str | None = None,
    counters: TlogCounters | None = None,
    max_time_jump_s: float = DEFAULT_MAX_TIME_JUMP_S,
) -> Iterator[TlogRecord]:
    """Yield every record of a capture, in file order: the fast path.

    `source` is the capture's bytes or a path (memory-mapped, so a large file costs no
    copy). Pass a `TlogCounters` to learn what was skipped; it is complete once the
    iterator is exhausted."""
    parser = TlogParser(dialect, counters=counters, max_time_jump_s=max_time_jump_s)
    if isinstance(source, bytes | bytearray):
        yield from parser.walk(source, final=True)
        return
    if isinstance(source, memoryview):
        yield from parser.walk(source.tobytes(), final=True)
        return
    path = Path(source)
    with path.open("rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size == 0:
            return
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mapped:
            yield from parser.walk(mapped, final=True)


def read_tlog(
    source: Source,
    *,
    dialect: ModuleType | str | None = None,
    max_time_jump_s: float = DEFAULT_MAX_TIME_JUMP_S,
) -> TlogCapture:
    """Read a whole capture into memory: records and counters."""
    counters = TlogCounters()
    records = list(
        iter_tlog(source, dialect=dialect, counters=counters, max_time_jump_s=max_time_jump_s)
    )
    return TlogCapture(records=records, counters=counters)



# -- is it a tlog at all ------------------------------------------------------------

MIN_TLOG_SHARE = 0.5
"""A file is called a tlog when at least this share of its bytes are records that
decoded or, for ids the dialect does not know, sit where records would: the 0xFE-filled
file, random bytes or a text file frame as bad-CRC records or garbage, and fall short."""


def tlog_verdict(counters: TlogCounters, size_bytes: int, *, dialect: str | None = None
                 ) -> str | None:
    """None when a read looks like a tlog (or the file is empty), else one line saying why not,
    with the figure the heuristic judged (`MIN_TLOG_SHARE`)."""
    if size_bytes <= 0:
        return None
    good = counters.decoded_bytes + counters.unknown_bytes
    share = good / size_bytes
    if share >= MIN_TLOG_SHARE and counters.decoded > 0:
        return None
    text = (f"not a tlog: only {100 * share:.1f} % of its {size_bytes:,} bytes are MAVLink "
            f"records that check (a tlog has >= {100 * MIN_TLOG_SHARE:.0f} %); "
            f"{counters.records:,} framed records, {counters.decoded:,} decoded, "
            f"{counters.bad_crc:,} with a bad CRC, {counters.skipped_bytes:,} bytes of garbage")
    if counters.unknown_msgid > counters.decoded:
        text += (f"; most frames have ids dialect {dialect or DEFAULT_DIALECT} does not know: "
                 "try --dialect")
    return text


# -- are its timestamps plausible ---------------------------------------------------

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


# -- one run or several -------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RunPart:
    """One fleettrack run inside a tlog: its records [first, end) in file order."""

    first: int
    end: int
    start_us: int


class MultiRunError(ValueError):
    """A tlog holds several runs (concatenated captures); the message says how to split it."""


def run_parts(records: Sequence[TlogRecord]) -> list[RunPart]:
    """The fleettrack runs in a capture: a new run starts at each first chunk of a run
    header (the simulator's STATUSTEXT, `ids.RUN_INFO_STATUSTEXT_ID`, chunk 0). Records
    before the first header belong to the first part. Empty for a capture with no header."""

    starts = run_starts(records)
    if not starts:
        return []
    ends = [*starts[1:], len(records)]
    return [RunPart(a, b, records[a].t_us) for a, b in zip(starts, ends, strict=True)]


def run_starts(records: Iterable[TlogRecord]) -> list[int]:
    """Where `run_parts`' runs start (record indices, the first 0), read from a stream of
    records that keeps none of them. Empty for a capture with no run header."""
    from fleettrack.mavlink import ids

    starts = []
    for i, rec in enumerate(records):
        m = rec.msg
        if (m is not None and rec.sysid == ids.GROUND_SYSTEM and rec.msg_type == "STATUSTEXT"
                and getattr(m, "id", None) == ids.RUN_INFO_STATUSTEXT_ID
                and getattr(m, "chunk_seq", None) == 0):
            starts.append(i)
    if starts:
        starts[0] = 0
    return starts


RUN_DIALECT = "fleettrack.mavlink.generated.fleettrack"


def _quick_parts(data: bytes | mmap.mmap, dialect: ModuleType) -> tuple[list[int], float] | None:
    """A fast look at a cleanly framed capture: (record indices of the run headers, share
    of sampled records whose CRC checks), hopping from record to record with
    `framing.iter_tlog_frames` (the fast walk `TlogParser` is pinned to by the tests) and
    decoding only the STATUSTEXTs of the ground system. None when the framing is not
    clean (garbage, a cut record): then only the full reader can tell."""
    from fleettrack.mavlink import ids

    starts = array.array("q")  # 8 bytes a record, not an int object and a pointer
    headers: list[int] = []
    mav = dialect.MAVLink(None)
    tail = [0]
    end = 0
    try:
        for start, end, msgid, sysid, _ in iter_tlog_frames(data, tail):
            if msgid == MSG_STATUSTEXT and sysid == ids.GROUND_SYSTEM:
                try:
                    m = mav.decode(bytearray(data[start:end]))
                except Exception:  # noqa: BLE001 - a bad record: not a header
                    m = None
                if (m is not None and getattr(m, "id", None) == ids.RUN_INFO_STATUSTEXT_ID
                        and getattr(m, "chunk_seq", None) == 0):
                    headers.append(len(starts))
            starts.append(start)
    except FrameError:
        return None
    if not starts or tail[0] or end != len(data):
        return None
    step = max(1, len(starts) // 256)
    good = tried = 0
    for at in starts[::step]:
        n = packet_length(data, at)
        if n is None:  # a start the walk took, with header flags MAVLink 2 says to drop
            continue
        raw = data[at:at + n]
        cls = dialect.mavlink_map.get(packet_ids(raw)[3])
        if cls is None:
            continue
        tried += 1
        good += crc_ok(raw, cls.crc_extra)
    return headers, (good / tried if tried else 0.0)


CAPTURE_MAX_BYTES = 4 * 2**30
"""The largest capture a command reads whole (4 GiB)."""
HEAD_BYTES = 64 * 1024
"""How much of a file's start must hold a MAVLink start marker past a record's timestamp
for the file to be taken for a capture."""


def check_capture_file(path: str | os.PathLike[str]) -> int:
    """The size of `path` if it can be a capture, else ValueError in one line, decided
    without reading it whole: a regular file (not a device such as /dev/zero, a FIFO or
    a directory), at most `CAPTURE_MAX_BYTES`, whose first `HEAD_BYTES` hold a MAVLink
    start marker where a packet can begin (after an 8-byte timestamp)."""
    import stat

    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise ValueError(f"{p}: cannot read it ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        kind = ("a directory" if stat.S_ISDIR(st.st_mode) else
                "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else
                "a pipe" if stat.S_ISFIFO(st.st_mode) else "not a regular file")
        raise ValueError(f"{p}: is {kind}, not a capture (a .tlog file)")
    if st.st_size > CAPTURE_MAX_BYTES:
        raise ValueError(f"{p}: {st.st_size / 2**30:.1f} GiB is more than the "
                         f"{CAPTURE_MAX_BYTES / 2**30:g} GiB a capture may be; split it first")
    with p.open("rb") as fh:
        head = fh.read(HEAD_BYTES)
    if not any(bytes([m]) in head[TIMESTAMP_LEN:] for m in MARKERS):
        raise ValueError(f"{p}: does not start like a capture (no MAVLink packet in its "
                         f"first {len(head)} bytes): not a tlog")
    return st.st_size


def check_one_run(path: str | os.PathLike[str], *, command: str = "this command") -> None:
    """Raise ValueError (one line) when `path` is not a tlog, or `MultiRunError` when it holds
    several fleettrack runs, naming the way out (`fleettrack tlog split`).

    A cleanly framed file is judged by a fast hop through its records (sampled CRCs, the
    run headers); anything else by the full reader. What is no regular file, or does not
    start like one, is refused before it is read (`check_capture_file`)."""
    p = Path(path)
    size = check_capture_file(p)
    quick = None
    if size:
        with p.open("rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as data:
            quick = _quick_parts(data, load_dialect(RUN_DIALECT))
    if quick is not None and quick[1] >= MIN_TLOG_SHARE:
        firsts_at = quick[0]
    else:  # the full reader, as a stream: no record kept
        counters = TlogCounters()
        firsts_at = run_starts(iter_tlog(p, dialect=RUN_DIALECT, counters=counters))
        verdict = tlog_verdict(counters, size, dialect=RUN_DIALECT)
        if verdict is not None:
            raise ValueError(f"{p}: {verdict}")
    count = len(firsts_at)
    firsts = "run headers at records " + ", ".join(map(str, firsts_at[:6])) + (
        " ..." if count > 6 else "")
    if count > 1:
        raise MultiRunError(
            f"{p} holds {count} runs (concatenated captures; {firsts}): {command} reads one "
            f"run; split it with `fleettrack tlog split {p}`")


def split_runs(path: str | os.PathLike[str], out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write each run of a multi-run tlog to `out_dir`/<stem>-<k>.tlog, byte for byte (the
    records as stored; garbage between records is dropped). Returns the files written."""
    p = Path(path)
    # two streaming reads, none of the records kept: where the runs start, then the copy
    starts = run_starts(iter_tlog(p, dialect=RUN_DIALECT)) or [0]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / f"{p.stem}-{k}.tlog" for k in range(1, len(starts) + 1)]
    part = -1
    fh = None
    try:
        for i, rec in enumerate(iter_tlog(p, dialect=RUN_DIALECT)):
            while part + 1 < len(starts) and i >= starts[part + 1]:
                part += 1
                if fh is not None:
                    fh.close()
                fh = written[part].open("wb")
            assert fh is not None
            fh.write(rec.t_us.to_bytes(TIMESTAMP_LEN, "big") + rec.raw)
    finally:
        if fh is not None:
            fh.close()
    for target in written[part + 1:]:  # a run with no record (an empty capture)
        target.write_bytes(b"")
    return written

__all__ = [
    "BAD_CRC",
    "DEFAULT_MAX_SKEW_S",
    "MultiRunError",
    "RunPart",
    "TimeCheck",
    "TimeJump",
    "check_capture_file",
    "check_one_run",
    "check_time_columns",
    "check_times",
    "TimeColumns",
    "run_parts",
    "run_starts",
    "split_runs",
    "tlog_verdict",
    "DEFAULT_DIALECT",
    "GLOBAL_POSITION_FIELDS",
    "LOCAL_POSITION_TYPES",
    "POSITION_TYPES",
    "UNDECODABLE",
    "UNKNOWN_MSGID",
    "TlogCapture",
    "TlogCounters",
    "TlogParser",
    "TlogRecord",
    "is_zero_fix",
    "iter_tlog",
    "load_dialect",
    "packet_length",
    "read_tlog",
]
