"""Append records to a `.tlog` so that a crash never costs more than the last record.

Each record (8-byte big-endian microsecond timestamp + raw packet) is built as one
bytes object and appended whole to a pending buffer; a flush hands the pending
buffer to the OS in one unbuffered `write()`. The file therefore only ever grows
by whole records: a killed process loses the records not yet flushed, and only a
write cut by the OS itself (power loss, full disk) can leave a partial last
record, which the reader reports as `truncated_tail`. `close()` flushes and
fsyncs. Timestamps are arguments (the run's one clock), never read here.
"""

from __future__ import annotations

import logging
import os
import struct
import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType

from fleettrack.mavlink.framing import packet_length
from fleettrack.tlog.reader import TIMESTAMP_LEN

logger = logging.getLogger(__name__)

_TIMESTAMP = struct.Struct(">Q")
_MAX_T_US = 2**64 - 1


class TlogWriter:
    """Append-only tlog writer; a context manager.

    `flush_interval_s`: pending records reach the OS at most this long after they were
    written (0 flushes every record: one write() per record). The interval is measured
    with `clock` (monotonic seconds; injectable for tests), checked on each write.
    `fsync_on_flush` additionally fsyncs every flush, for recorders that must survive
    power loss, at a cost in throughput."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        flush_interval_s: float = 1.0,
        fsync_on_flush: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not flush_interval_s >= 0:
            raise ValueError(f"flush_interval_s must be >= 0, got {flush_interval_s!r}")
        self.path = Path(path)
        self._flush_interval_s = float(flush_interval_s)
        self._fsync_on_flush = fsync_on_flush
        self._clock = clock
        # buffering=0: our own pending buffer decides where write() boundaries fall
        self._file = open(self.path, "ab", buffering=0)  # noqa: SIM115 - closed in close()
        self._pending = bytearray()
        self._last_flush = clock()
        self.records_written = 0
        self.bytes_written = 0

    @property
    def closed(self) -> bool:
        return self._file.closed

    def write(self, t_us: int, raw: bytes | bytearray, *, framed: bool = False) -> None:
        """Append one record: `raw` must be exactly one MAVLink packet (as sent on the wire).

        `framed=True`: the caller framed or parsed `raw` itself (a codec's output or a
        decoded frame), so its framing is not checked again; the time still is.
        """
        if self._file.closed:
            raise ValueError(f"write to closed TlogWriter ({self.path})")
        if not isinstance(t_us, int) or not 0 <= t_us <= _MAX_T_US:
            raise ValueError(f"t_us must be an int in [0, 2**64), got {t_us!r}")
        if not framed:
            self._check_packet(raw)
        self._pending += _TIMESTAMP.pack(t_us) + bytes(raw)
        self.records_written += 1
        if (
            self._flush_interval_s == 0
            or self._clock() - self._last_flush >= self._flush_interval_s
        ):
            self.flush()

    @staticmethod
    def _check_packet(raw: bytes | bytearray) -> None:
        if not isinstance(raw, bytes | bytearray):
            raise TypeError(f"raw must be bytes, got {type(raw).__name__}")
        if len(raw) < 3:
            raise ValueError(f"raw is {len(raw)} bytes, too short for a MAVLink packet")
        expected = packet_length(raw, 0)
        if expected is None:
            raise ValueError(
                f"raw does not start like a MAVLink packet (first byte 0x{raw[0]:02x}, "
                "expected 0xFD or 0xFE, and no unknown incompat flags)"
            )
        if expected != len(raw):
            raise ValueError(
                f"raw is {len(raw)} bytes but its header says {expected}: "
                "pass exactly one whole packet per record"
            )

    def flush(self) -> None:
        """Hand pending records to the OS in one write() (retrying on a short write)."""
        view = memoryview(self._pending)
        try:
            while view:
                n = self._file.write(view)
                if n is None:  # non-blocking file with no room: cannot happen for files
                    continue
                view = view[n:]
        finally:
            view.release()
        self.bytes_written += len(self._pending)
        self._pending.clear()
        if self._fsync_on_flush:
            os.fsync(self._file.fileno())
        self._last_flush = self._clock()

    def close(self) -> None:
        """Flush, fsync and close; idempotent."""
        if self._file.closed:
            return
        try:
            self.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()
        logger.debug("closed %s: %d records", self.path, self.records_written)

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


__all__ = ["TIMESTAMP_LEN", "TlogWriter"]
