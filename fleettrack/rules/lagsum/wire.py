"""FLEET_LAGSUM: the wire form of a lagsum round message (`rules.lagsum.core`).

A round message's entries (one per window step, newest first) go into parts; each part is
one FLEET_LAGSUM frame whose header says its first entry's lag from the message's step.
Part 0's data begins with the message's layout byte (`SHARED`, `FOLDED`): 50-byte entries,
three to a part, in general; 26-byte entries, seven to a part, on the ring with one sensor
variance for both axes (every scenario's). The numbers are float32 on the wire.
`wire_bytes` is the model's count of the bytes a message takes on the wire (MAVLink 2
frames, trailing zeros dropped), which the Monte Carlo figures use and
`tests/test_lagsum_wire.py` holds to the frames pymavlink parses.

Live, the codec sends a message's parts (`encode_frames`, signed when the fleet is), a
receiver decodes each part as a `LagSumFrame` (`light_lagsum`) or pymavlink's message,
and, once `RelayAssembler` has them all, `message_from_parts` checks them against the
fleet and gives the core's message back.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from typing import Any

import numpy as np

from fleettrack.mavlink import framing
from fleettrack.mavlink.frames import LightFrame
from fleettrack.mavlink.round_wire import RoundWire
from fleettrack.mavlink.values import s_to_usec, usec_to_s
from fleettrack.rules.lagsum.core import ZERO, Info, LagSumMessage, window
from fleettrack.rules.relay.core import step_index

MSG_FLEET_LAGSUM = framing.dialect.MAVLINK_MSG_ID_FLEET_LAGSUM
HEADER = struct.Struct("<QHHBBBB")
"""A part's fields before its data: time_usec, part, parts, uav_id, stage, first_lag,
n_entries."""
SHARED, FOLDED = 1, 2
"""Data layout bits (part 0's first data byte). SHARED: every sum's two informations are
equal (one variance for both axes), so a sum is three float32 (sum z_e/v, sum z_n/v,
sum 1/v), not four. FOLDED: the message's runs hold the sender's own observation
(`LagSumMessage.folded`, the ring), so an entry has no own sum."""
DATA_LEN = framing.LAGSUM_DATA_LEN
LAYOUT = framing.LAYOUTS[MSG_FLEET_LAGSUM]
assert LAYOUT.size == HEADER.size + DATA_LEN  # the dialect's FLEET_LAGSUM is this layout
FRAME_OVERHEAD = 12
"""MAVLink 2 bytes around a payload: 10 of header, 2 of checksum (unsigned)."""
SIGNATURE_LEN = 13


def entry_struct(layout: int) -> struct.Struct:
    """One window step in data layout `layout`: right and left run lengths, then the own
    (unless FOLDED), right and left sums."""
    sums = 2 if layout & FOLDED else 3
    return struct.Struct(f"<BB{sums * (3 if layout & SHARED else 4)}f")


ENTRIES = {layout: entry_struct(layout) for layout in range(4)}
PER_PART = {layout: framing.lagsum_per_part(layout) for layout in range(4)}
for _layout, _entry in ENTRIES.items():
    assert _entry.size == framing.lagsum_entry_size(_layout)


def layout_of(msg: LagSumMessage) -> int:
    """The data layout a message goes in: FOLDED as the message is, SHARED when every sum
    has one information for both axes."""
    shared = all(o[2] == o[3] and r[1][2] == r[1][3] and left[1][2] == left[1][3]
                 for o, (r, left) in zip(msg.own, msg.runs, strict=True))
    return (SHARED if shared else 0) | (FOLDED if msg.folded else 0)


def graph_layout(hops: np.ndarray) -> int:
    """The layout of a fleet's messages whose sensors have one variance for both axes (a
    scenario's): FOLDED on the ring (every follower two neighbours), where lagsum folds."""
    degree = (np.asarray(hops) == 1).sum(axis=1)
    return SHARED | (FOLDED if int(degree.max()) <= 2 else 0)


def payloads(msg: LagSumMessage, dt_s: float) -> list[bytes]:
    """The payloads of one round message's parts, in order (entries newest first).
    ValueError for a message the layout cannot carry (a lag or run length over 255)."""
    k = step_index(msg.t_s, dt_s)
    entries = list(zip(msg.own, msg.runs, strict=True))[::-1]  # newest (lag 0) first
    last = msg.first + len(entries) - 1
    if last != k:
        raise ValueError(f"lagsum: the message's last entry is step {last}, not its step {k}")
    layout = layout_of(msg)
    if msg.folded and any(o != ZERO for o in msg.own):
        raise ValueError("lagsum: a folded message holds its own observation in its runs")
    entry, per = ENTRIES[layout], PER_PART[layout]
    width = 3 if layout & SHARED else 4
    parts = max(1, -(-len(entries) // per))
    if len(entries) > 255 or parts > 65535:
        raise ValueError(f"lagsum: {len(entries)} entries do not fit the layout")
    out = []
    for part in range(parts):
        chunk = entries[part * per:(part + 1) * per]
        data = bytearray([layout] if part == 0 else [])
        for own, (right, left) in chunk:
            if not (0 <= right[0] <= 255 and 0 <= left[0] <= 255):
                raise ValueError(f"lagsum: a run of {max(right[0], left[0])} followers "
                                 "does not fit its field (at most 255)")
            sums = (right[1], left[1]) if layout & FOLDED else (own, right[1], left[1])
            data += entry.pack(right[0], left[0], *(v for s in sums for v in s[:width]))
        head = HEADER.pack(s_to_usec(msg.t_s), part, parts, msg.uav, msg.stage,
                           part * per, len(chunk))
        out.append(head + bytes(data) + bytes(DATA_LEN - len(data)))
    return out


def frames(msg: LagSumMessage, dt_s: float, seq: int, system: int, component: int
           ) -> list[bytes]:
    """The MAVLink 2 frames of one round message (unsigned), sequence numbers from `seq`."""
    return [framing.frame_payload(LAYOUT, p, (seq + i) % 256, system, component)
            for i, p in enumerate(payloads(msg, dt_s))]


def frame(payload: bytes, seq: int, system: int, component: int,
          signing: tuple[bytes, int, int] | None = None) -> bytes:
    """One MAVLink 2 frame of a FLEET_LAGSUM part's payload (`payloads`), signed with
    `signing` (key, link id, timestamp) when given."""
    return framing.frame_payload(LAYOUT, payload, seq, system, component, signing)


def part_bytes(m: Any) -> int:
    """Length of one received FLEET_LAGSUM part's frame (unsigned), from its fields: what
    the model counts (`wire_bytes`), as a recorder reads it back."""
    payload = HEADER.pack(int(m.time_usec), int(m.part), int(m.parts), int(m.uav_id),
                          int(m.stage), int(m.first_lag), int(m.n_entries)) + bytes(m.data)
    return FRAME_OVERHEAD + len(payload.rstrip(b"\x00") or payload[:1])


def wire_bytes(msg: LagSumMessage, dt_s: float, signed: bool = False) -> int:
    """Bytes the round message takes on the wire: its frames, trailing zeros dropped."""
    tail = SIGNATURE_LEN if signed else 0
    return sum(FRAME_OVERHEAD + tail + len(p.rstrip(b"\x00") or p[:1])
               for p in payloads(msg, dt_s))


def entries_bytes(entries: int, zero_tail: int = 0, layout: int = 0) -> int:
    """Wire bytes of a round message of `entries` entries in data layout `layout` whose last
    `zero_tail` bytes are zero (the model's count without the message: a run-free newest
    entry ends in zeros)."""
    per = PER_PART[layout]
    parts = max(1, -(-entries // per))
    data = entries * ENTRIES[layout].size - zero_tail
    return parts * (FRAME_OVERHEAD + HEADER.size) + 1 + data


def from_parts(parts: Sequence[tuple[tuple[int, ...], bytes]], dt_s: float) -> LagSumMessage:
    """A round message from its parts' (header fields as `HEADER`, data bytes), in any
    order. ValueError when parts are missing, disagree or hold numbers that cannot be."""
    if not parts:
        raise ValueError("lagsum: no parts")
    heads = sorted(parts, key=lambda p: p[0][1])
    t_usec, _, n_parts, uav, stage = heads[0][0][:5]
    if [h[1] for h, _ in heads] != list(range(n_parts)):
        raise ValueError(f"lagsum: parts {[h[1] for h, _ in heads]} of {n_parts}")
    layout = heads[0][1][0] if heads[0][1] else -1  # part 0's first data byte
    if layout not in ENTRIES:
        raise ValueError(f"lagsum: data layout {layout} is none of 0..3")
    entry, per = ENTRIES[layout], PER_PART[layout]
    width = 3 if layout & SHARED else 4
    newest_first: list[tuple[Info, tuple[int, Info], tuple[int, Info]]] = []
    for (t, part, n, u, st, first_lag, count), data in heads:
        if (t, n, u, st) != (t_usec, n_parts, uav, stage) or first_lag != part * per:
            raise ValueError("lagsum: parts of different messages")
        if count > per or (part < n - 1 and count != per):
            raise ValueError(f"lagsum: part {part} holds {count} entries")
        data = data + bytes(DATA_LEN - len(data))
        start = 1 if part == 0 else 0
        if any(data[start + count * entry.size:]):
            raise ValueError(f"lagsum: part {part} holds bytes after its {count} entries")
        for e in range(count):
            v = entry.unpack_from(data, start + e * entry.size)
            sums = [_info(v[2 + i * width:2 + (i + 1) * width], layout)
                    for i in range(2 if layout & FOLDED else 3)]
            own = ZERO if layout & FOLDED else sums[0]
            newest_first.append((own, (v[0], sums[-2]), (v[1], sums[-1])))
    entries = newest_first[::-1]
    t_s = usec_to_s(t_usec)
    first = step_index(t_s, dt_s) - len(entries) + 1
    return LagSumMessage(uav, t_s, stage, first, tuple(e[0] for e in entries),
                         tuple((e[1], e[2]) for e in entries), bool(layout & FOLDED))


def _info(v: Sequence[float], layout: int) -> Info:
    """A sum's four numbers from its packed ones (SHARED: the information twice)."""
    if layout & SHARED:
        return (v[0], v[1], v[2], v[2])
    return (v[0], v[1], v[2], v[3])


def unpack(frame: bytes) -> tuple[tuple[int, ...], bytes]:
    """(header fields as `HEADER`, the data bytes) of one whole unsigned FLEET_LAGSUM frame
    (its payload's trailing zeros restored)."""
    n = frame[1]
    payload = frame[10:10 + n] + bytes(LAYOUT.size - n)
    return HEADER.unpack_from(payload), payload[HEADER.size:]


class LagSumFrame(LightFrame):
    """A received FLEET_LAGSUM part without pymavlink's object (the codec's light form):
    its header fields under their MAVLink names, its data bytes and the frame (to record
    and forward)."""

    __slots__ = ("time_usec", "part", "parts", "uav_id", "stage", "first_lag", "n_entries",
                 "data")
    msgname, msgid = "FLEET_LAGSUM", MSG_FLEET_LAGSUM

    def __init__(self, head: tuple[int, ...], data: bytes, raw: bytes):
        (self.time_usec, self.part, self.parts, self.uav_id, self.stage, self.first_lag,
         self.n_entries) = head
        self.data = data
        self._frame = raw
        self._signed = False
        self._link_id = None

    def __repr__(self) -> str:
        return (f"LagSumFrame(uav_id={self.uav_id}, time_usec={self.time_usec}, "
                f"stage={self.stage}, part={self.part}/{self.parts})")


def light_lagsum(raw: bytes, signed: bool) -> LagSumFrame:
    """The `LagSumFrame` of one whole FLEET_LAGSUM frame (signed: its 13-byte signature
    follows the checksum); FrameError if its length or checksum is wrong."""
    mlen = raw[1]
    end = framing.HEADER_LEN_V2 + mlen
    if len(raw) != end + framing.CRC_LEN + (framing.SIGNATURE_LEN if signed else 0):
        raise framing.FrameError(f"frame of {len(raw)} bytes does not fit payload length "
                                 f"{mlen}")
    if framing.crc16(raw[1:end] + LAYOUT.crc_extra) != raw[end] | (raw[end + 1] << 8):
        raise framing.FrameError(f"invalid MAVLink CRC in msgID {MSG_FLEET_LAGSUM}")
    payload = raw[framing.HEADER_LEN_V2:end] + bytes(LAYOUT.size - mlen)
    return LagSumFrame(HEADER.unpack_from(payload), payload[HEADER.size:LAYOUT.size], raw)


def message_from_parts(parts: Sequence[Any], n: int, dt_s: float) -> LagSumMessage:
    """The lagsum round message of its whole set of parts (`RelayAssembler`; each a
    `LagSumFrame` or pymavlink's message), in a fleet of `n`: ValueError if they disagree,
    name a follower the fleet has not, reach before the run's first step, or hold a run
    longer than the fleet or a number that is not finite or an information below zero."""
    msg = from_parts([((int(p.time_usec), int(p.part), int(p.parts), int(p.uav_id),
                        int(p.stage), int(p.first_lag), int(p.n_entries)), bytes(p.data))
                      for p in parts], dt_s)
    if not 1 <= msg.uav <= n:
        raise ValueError(f"lagsum: follower {msg.uav} in a fleet of {n}")
    if msg.first < 0:
        raise ValueError(f"lagsum: an entry of step {msg.first}, before the run's first")
    for own, (right, left) in zip(msg.own, msg.runs, strict=True):
        if right[0] > n - 1 or left[0] > n - 1:
            raise ValueError(f"lagsum: a run of {max(right[0], left[0])} followers in a "
                             f"fleet of {n}")
        for info in (own, right[1], left[1]):
            if not all(map(math.isfinite, info)) or info[2] < 0 or info[3] < 0:
                raise ValueError(f"lagsum: the sum {info} cannot be an observation's")
    return msg


def largest_round_bytes(n: int, hops: np.ndarray, rounds: int, lags: int) -> int:
    """The largest lagsum round message at `rounds` rounds per step: an entry per window
    step, in the layout of a scenario's sensors (`fusion.budget` fits to it)."""
    return entries_bytes(window(hops, rounds, lags) + 1, layout=graph_layout(hops))


WIRE = RoundWire(
    rule="lagsum", msgid=MSG_FLEET_LAGSUM, message=LagSumMessage, payloads=payloads,
    from_parts=message_from_parts, light=light_lagsum, part_bytes=part_bytes,
    largest_round_bytes=largest_round_bytes)
"""The lagsum rule's wire form, as `mavlink.round_wire` registers it."""
