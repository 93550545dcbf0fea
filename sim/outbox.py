"""Batching of outgoing UDP: what one loop turn sends to one address leaves as one datagram.

A datagram may hold several MAVLink packets (the receivers parse them all); on
loopback the syscall per datagram, not the bytes, is what costs.
"""

from __future__ import annotations

import asyncio

from fleettrack.mavlink.framing import DATAGRAM_BUDGET, split_frames

Addr = tuple[str, int]


class Outbox:
    def __init__(self) -> None:
        self._boxes: dict[tuple[int, Addr], tuple[asyncio.DatagramTransport, Addr,
                                                  list[bytes]]] = {}
        self._scheduled = False

    def queue(self, tr: asyncio.DatagramTransport, addr: Addr, raw: bytes) -> None:
        """Send soon, with the rest of this loop turn's packets for `addr` on `tr`."""
        key = (id(tr), addr)
        box = self._boxes.get(key)
        if box is None:
            self._boxes[key] = box = (tr, addr, [])
        box[2].append(raw)
        if not self._scheduled:
            self._scheduled = True
            asyncio.get_running_loop().call_soon(self.flush)

    def flush(self) -> None:
        self._scheduled = False
        boxes, self._boxes = self._boxes, {}
        for box in boxes.values():
            send(*box)

    def flush_one(self, tr: asyncio.DatagramTransport, addr: Addr) -> None:
        """Send now what is queued for `addr` on `tr` (the rest leaves with the loop turn)."""
        box = self._boxes.pop((id(tr), addr), None)
        if box is not None:
            send(*box)


def send(tr: asyncio.DatagramTransport, addr: Addr, packets: list[bytes]) -> None:
    chunk: list[bytes] = []
    size = 0
    for item in packets:
        # a relay round message's parts come as one item: cut into packets when too big
        for raw in (split_frames(item) if len(item) > DATAGRAM_BUDGET else (item,)):
            if size + len(raw) > DATAGRAM_BUDGET and chunk:
                tr.sendto(b"".join(chunk), addr)
                chunk, size = [], 0
            chunk.append(raw)
            size += len(raw)
    if chunk:
        tr.sendto(b"".join(chunk), addr)
