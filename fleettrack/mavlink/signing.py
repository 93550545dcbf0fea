"""MAVLink 2 message signing (as pymavlink's `MAVLinkSigning`): the constants, the clock,
and the check of one signed frame.

A 32-byte secret key; a 48-bit timestamp in units of 10 µs since 2015-01-01T00:00:00Z;
a 6-byte truncated SHA-256 of key + frame. Replay protection (per system id,
component id, link id stream: a timestamp strictly greater than the stream's last, a new
stream at most one minute behind the local clock) is `Codec`'s, which keeps the streams.

`Resigner` signs again, with a key of its own, packets captured from another link (a
replay into a signed fleet).
"""

from __future__ import annotations

import hashlib
import hmac
import math
from typing import Any

from fleettrack.mavlink import framing
from fleettrack.mavlink.generated import fleettrack as dialect

KEY_LEN = 32

UNSIGNED_ACCEPTED: frozenset[int] = frozenset({dialect.MAVLINK_MSG_ID_RADIO_STATUS})
"""What a signing codec takes unsigned, as ArduPilot once signing is on: RADIO_STATUS only
(a SiK radio inserts it into the stream; it commands nothing)."""

SIGNING_EPOCH_UNIX_S = 1_420_070_400
"""2015-01-01T00:00:00Z, the origin of MAVLink signing timestamps, in Unix seconds."""
SIGNING_TICKS_PER_S = 100_000
"""Signing timestamps count 10 µs ticks."""
SIGNING_NEW_STREAM_WINDOW = 60 * SIGNING_TICKS_PER_S
"""A new signed stream may be at most one minute behind the local clock (as pymavlink)."""
_SIGNING_TS_MAX = (1 << 48) - 1


def signing_timestamp(now_s: float) -> int:
    """Unix time in seconds -> MAVLink signing timestamp (10 µs ticks since 2015-01-01 UTC)."""
    if not math.isfinite(now_s):
        raise ValueError(f"now_s must be finite, got {now_s!r}")
    ticks = math.floor((now_s - SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S)
    return min(max(ticks, 0), _SIGNING_TS_MAX)



_HASH = framing.SIGNATURE_HASH_LEN


def signature(key: bytes, body: bytes) -> bytes:
    """The 6-byte signature of a frame's `framing.signed_body` under `key`."""
    return hashlib.sha256(key + body).digest()[:framing.SIGNATURE_HASH_LEN]


def verify(key: bytes, frame: bytes) -> tuple[int, int] | None:
    """(link id, timestamp) of a whole signed frame whose signature `key` verifies, else
    None (wrong key, tampering)."""
    # `framing.signature_fields` and `signed_body` written out: once per signed frame in
    n = len(frame)
    body = n - framing.SIGNATURE_HASH_LEN
    if not hmac.compare_digest(hashlib.sha256(key + bytes(frame[:body])).digest()[:_HASH],
                               bytes(frame[body:])):
        return None
    tail = n - framing.SIGNATURE_LEN
    return frame[tail], int.from_bytes(frame[tail + 1:body], "little")


class NullFile:
    """The generated MAVLink class wants a file; neither the codec nor `Resigner` writes."""

    def write(self, data: bytes) -> None:  # pragma: no cover - never called
        pass


class Resigner:
    """Re-frame captured packets as MAVLink 2, signed with `key`.

    Each packet is decoded with `dialect` (any generated pymavlink dialect: a capture's),
    packed again as MAVLink 2 with its own system id, component id and sequence number,
    and signed at the caller's clock: one signing stream per system/component, timestamps
    strictly increasing, also when the same capture is sent again. The payload is
    unchanged; the bytes are not the captured ones (header flag, CRC and signature).

    `resign(raw, now_s)` gives the signed packet, or None for a packet the dialect cannot
    decode (counted in `failed`). `now_s` is Unix time, the signing clock.
    """

    def __init__(self, key: bytes, dialect: Any, link_id: int = 0) -> None:
        if len(key) != KEY_LEN:
            raise ValueError(f"signing key must be {KEY_LEN} bytes, got {len(key)}")
        self._key = key
        self._dialect = dialect
        self._link_id = link_id
        self._rx = dialect.MAVLink(NullFile(), 255, 0)
        self._tx: dict[tuple[int, int], Any] = {}
        self.resigned = 0
        self.failed = 0

    def resign(self, raw: bytes, now_s: float) -> bytes | None:
        try:
            msg = self._rx.decode(bytearray(raw))
        except Exception:  # a capture's bytes: never raise into the send loop
            self.failed += 1
            return None
        ids = (msg.get_srcSystem(), msg.get_srcComponent())
        mav = self._tx.get(ids)
        if mav is None:
            mav = self._dialect.MAVLink(NullFile(), *ids)
            mav.signing.secret_key = self._key
            mav.signing.link_id = self._link_id
            mav.signing.sign_outgoing = True
            self._tx[ids] = mav
        mav.signing.timestamp = max(mav.signing.timestamp, signing_timestamp(now_s))
        mav.seq = msg.get_seq()
        self.resigned += 1
        return bytes(msg.pack(mav))
