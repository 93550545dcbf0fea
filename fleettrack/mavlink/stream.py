"""MAVLink packets cut out of a byte stream (a serial line, a pty, TCP). Pure.

`StreamFramer.feed(chunk)` takes bytes as they come, in pieces of any size, and gives
back the whole packets they complete, each on its own (a datagram's worth); bytes that
cannot start a packet are skipped up to the next magic and counted. The checksum is
the receiver's to check: a packet with a bad one is passed on whole, as a serial
radio passes it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from fleettrack.mavlink.framing import MAGIC_V1, MAGIC_V2, MIN_PROBE, packet_length


@dataclass
class StreamFramer:
    skipped_bytes: int = 0
    """Bytes dropped because no packet started there (line noise, a cut-off packet)."""
    packets: int = 0
    _buf: bytearray = field(default_factory=bytearray)

    def feed(self, chunk: bytes) -> list[bytes]:
        self._buf += chunk
        out = []
        buf = self._buf
        i = 0
        while len(buf) - i >= MIN_PROBE:
            if buf[i] not in (MAGIC_V1, MAGIC_V2):
                j = _next_magic(buf, i + 1)
                self.skipped_bytes += j - i
                i = j
                continue
            n = packet_length(buf, i)
            if n is None:  # a magic byte that starts nothing: skip it
                self.skipped_bytes += 1
                i += 1
                continue
            if len(buf) - i < n:
                break
            out.append(bytes(buf[i:i + n]))
            i += n
        del buf[:i]
        self.packets += len(out)
        return out


def _next_magic(buf: bytearray, start: int) -> int:
    hits = [k for k in (buf.find(MAGIC_V1, start), buf.find(MAGIC_V2, start)) if k >= 0]
    return min(hits) if hits else len(buf)
