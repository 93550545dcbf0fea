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
also hopped through by `framing.iter_tlog_frames`, which gives the walker's
records or refuses: `fast_else_robust` is the one pairing of such a fast pass
with the walker (`runs.check_one_run`, `evaluation.runlog.load_run`), and the
tests hold the fast pass to the walker, on the real captures and on synthetic ones.

The checks of a capture live beside this module: `times` (are its timestamps
plausible) and `runs` (is it a tlog at all, one run or several, splitting).

Nothing here reads the clock or touches a socket; zero fixes (lat = lon = 0)
are records like any other at this layer: see `is_zero_fix`.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import mmap
import os
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, TypeVar

from fleettrack.mavlink.framing import (
    MARKERS,
    MIN_PROBE,
    crc_ok,
    is_signed,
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


# -- a fast pass, else the walker --------------------------------------------------

_T = TypeVar("_T")


class NotClean(Exception):
    """A fast pass over a capture met what only the walker reads: garbage between
    records, a frame that does not check, a cut record."""


@contextlib.contextmanager
def mapped(path: str | os.PathLike[str]) -> Iterator[bytes | mmap.mmap]:
    """The file at `path` memory-mapped for reading, while the block runs (``b""`` when it
    is empty: an empty file cannot be mapped)."""
    with Path(path).open("rb") as fh:
        if os.fstat(fh.fileno()).st_size == 0:
            yield b""
            return
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as data:
            yield data


def fast_else_robust(path: str | os.PathLike[str], fast: Callable[[bytes | mmap.mmap], _T],
                     robust: Callable[[], _T]) -> _T:
    """`fast(data)` over the capture at `path`, memory-mapped (`mapped`); when that raises
    `NotClean`, `robust()`, which reads the file again from its start with the walker
    (`iter_tlog`). The one place a fast hop (`framing.iter_tlog_frames`) is paired with
    the robust reader; whatever `fast` returns must not hold a view of `data`, which is
    unmapped on return."""
    try:
        with mapped(path) as data:
            return fast(data)
    except NotClean:
        pass
    return robust()


__all__ = [
    "BAD_CRC",
    "DEFAULT_DIALECT",
    "GLOBAL_POSITION_FIELDS",
    "LOCAL_POSITION_TYPES",
    "POSITION_TYPES",
    "TIMESTAMP_LEN",
    "UNDECODABLE",
    "UNKNOWN_MSGID",
    "NotClean",
    "TlogCapture",
    "TlogCounters",
    "TlogParser",
    "TlogRecord",
    "fast_else_robust",
    "is_zero_fix",
    "iter_tlog",
    "load_dialect",
    "mapped",
    "packet_length",
    "read_tlog",
]
