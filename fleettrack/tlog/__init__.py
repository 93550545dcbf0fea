"""The tlog layer: read and write standard `.tlog` captures.

A record is an 8-byte big-endian microsecond UNIX timestamp followed by one raw
MAVLink packet. `reader` frames and decodes (robust to real captures), `writer`
appends records crash-safely. No sockets here: replay lives in `tools.replay`.
"""

from fleettrack.tlog.reader import (
    BAD_CRC,
    DEFAULT_DIALECT,
    GLOBAL_POSITION_FIELDS,
    LOCAL_POSITION_TYPES,
    POSITION_TYPES,
    UNDECODABLE,
    UNKNOWN_MSGID,
    TlogCapture,
    TlogCounters,
    TlogParser,
    TlogRecord,
    is_zero_fix,
    iter_tlog,
    load_dialect,
    packet_length,
    read_tlog,
)
from fleettrack.tlog.writer import TlogWriter

__all__ = [
    "BAD_CRC",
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
    "TlogWriter",
    "is_zero_fix",
    "iter_tlog",
    "load_dialect",
    "packet_length",
    "read_tlog",
]
