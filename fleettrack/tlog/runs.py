"""Is a file a tlog at all, and does it hold one fleettrack run or several.

`check_capture_file` refuses what is no capture before it is read; `tlog_verdict`
judges a read by the share of its bytes that are records; `check_one_run` refuses
a concatenation of runs (a fast hop through a cleanly framed file, else the walker:
`reader.fast_else_robust`), and `split_runs` cuts one into its runs, byte for byte.
"""

from __future__ import annotations

import array
import mmap
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

from fleettrack.mavlink.framing import (
    MARKERS,
    MSG_STATUSTEXT,
    FrameError,
    crc_ok,
    iter_tlog_frames,
    packet_ids,
    packet_length,
)
from fleettrack.tlog.reader import (
    DEFAULT_DIALECT,
    TIMESTAMP_LEN,
    NotClean,
    TlogCounters,
    TlogRecord,
    fast_else_robust,
    iter_tlog,
    load_dialect,
)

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

    def fast(data: bytes | mmap.mmap) -> list[int]:
        quick = _quick_parts(data, load_dialect(RUN_DIALECT))
        if quick is None or quick[1] < MIN_TLOG_SHARE:
            raise NotClean
        return quick[0]

    def robust() -> list[int]:  # the full reader, as a stream: no record kept
        counters = TlogCounters()
        starts = run_starts(iter_tlog(p, dialect=RUN_DIALECT, counters=counters))
        verdict = tlog_verdict(counters, size, dialect=RUN_DIALECT)
        if verdict is not None:
            raise ValueError(f"{p}: {verdict}")
        return starts

    firsts_at = fast_else_robust(p, fast, robust)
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
    "CAPTURE_MAX_BYTES",
    "HEAD_BYTES",
    "MIN_TLOG_SHARE",
    "RUN_DIALECT",
    "MultiRunError",
    "RunPart",
    "check_capture_file",
    "check_one_run",
    "run_parts",
    "run_starts",
    "split_runs",
    "tlog_verdict",
]
