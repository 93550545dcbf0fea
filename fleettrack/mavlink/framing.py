"""The one owner of MAVLink framing: constants, frame lengths, message ids, scanners, layouts.

Every other module asks this one where a frame starts and ends, which id it
carries and how its payload is laid out (`codec` for datagrams and streams,
`tlog.reader`, `tlog.runs` and `evaluation.runlog` for captures); nobody else writes a byte
offset or a message id number.

MAVLink 2 frames to and from the generated dialect's message objects, without the detours:

pymavlink's generic `MAVLink.decode` and `MAVLink_message._pack` look up the
same per-message tables on every call, build a CRC object per frame and copy
the buffer several times: most of a fleet process's codec time, and the codec
was a third of the fleet's CPU. A `Layout` reads those tables (wire struct,
CRC extra, field order, array lengths) once per message id from the generated
class, and packs and unpacks with them. The results are pymavlink's own: the
same bytes out and the same message objects in (the generated classes, their
fields and header), which the tests check for every message of the dialect.

Messages with a char field keep pymavlink's path: its classes keep the raw
bytes of a string beside the decoded text, in attributes of their own, and
those messages (STATUSTEXT, labels) are not the hot ones. Sans IO and
policy-free: no signing checks, counters or value checks here (`codec.Codec`
does those); a bad frame raises `FrameError`.
"""

from __future__ import annotations

import hashlib
import itertools
import operator
import re
import struct
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from fleettrack.mavlink.generated import fleettrack as dialect

HEADER_V2 = struct.Struct("<BBBBBBBHB")
HEADER_LEN_V2 = 10
HEADER_LEN_V1 = 6
MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
MARKERS = (MAGIC_V1, MAGIC_V2)
IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13
"""A MAVLink 2 signature: link id (1 byte), timestamp (6), truncated SHA-256 (6)."""
SIGNATURE_HASH_LEN = 6
CRC_LEN = 2
MAX_FRAME_LEN = HEADER_LEN_V2 + 255 + CRC_LEN + SIGNATURE_LEN
TLOG_TIMESTAMP_LEN = 8
"""A tlog record: an 8-byte big-endian microsecond timestamp, then one whole frame."""

# The message ids the project dispatches on, by name (from the generated dialect).
MSG_HEARTBEAT = dialect.MAVLINK_MSG_ID_HEARTBEAT
MSG_LOCAL_POSITION_NED = dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED
MSG_GLOBAL_POSITION_INT = dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
MSG_SET_POSITION_TARGET_LOCAL_NED = dialect.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
MSG_FOLLOW_TARGET = dialect.MAVLINK_MSG_ID_FOLLOW_TARGET
MSG_STATUSTEXT = dialect.MAVLINK_MSG_ID_STATUSTEXT
MSG_FLEET_ESTIMATE = dialect.MAVLINK_MSG_ID_FLEET_ESTIMATE
MSG_FLEET_VERDICT = dialect.MAVLINK_MSG_ID_FLEET_VERDICT
MSG_FLEET_TRUTH = dialect.MAVLINK_MSG_ID_FLEET_TRUTH
MSG_FLEET_FAULT_LABEL = dialect.MAVLINK_MSG_ID_FLEET_FAULT_LABEL
MSG_FLEET_DROP = dialect.MAVLINK_MSG_ID_FLEET_DROP
MSG_FLEET_LINKS = dialect.MAVLINK_MSG_ID_FLEET_LINKS
LINKS_MAX = dialect.MAVLink_fleet_links_message.array_lengths[
    dialect.MAVLink_fleet_links_message.fieldnames.index("neighbours")]
"""The most neighbours one FLEET_LINKS carries (its arrays' length)."""
MSG_FLEET_RELAY = dialect.MAVLINK_MSG_ID_FLEET_RELAY
DIALECT_MODULE = dialect.__name__
"""The generated dialect's import name (what `tlog.reader.iter_tlog(dialect=...)` takes)."""
DATAGRAM_BUDGET = 8192
"""Most bytes of MAVLink packets the fleet batches into one UDP datagram."""
MIN_PROBE = 3
"""Bytes of a packet's start (magic, length, v2 flags) that `packet_length` needs."""


def packet_length(buf: Any, at: int) -> int | None:
    """Length of the MAVLink 1 or 2 packet starting at `buf[at]` (needs `MIN_PROBE` bytes
    there), or None when those bytes cannot start one (bad magic, or a v2 incompat flag
    other than signing: MAVLink 2 says drop such a packet)."""
    magic = buf[at]
    if magic == MAGIC_V2:
        flags = buf[at + 2]
        return None if flags & ~IFLAG_SIGNED else frame_length(magic, buf[at + 1], flags)
    if magic == MAGIC_V1:
        return frame_length(magic, buf[at + 1])
    return None


def packet_ids(raw: Any) -> tuple[int, int, int, int]:
    """(seq, system, component, message id) from a whole packet's header, v1 or v2."""
    return (raw[4] if raw[0] == MAGIC_V2 else raw[2]), *frame_source(raw), frame_msgid(raw)


def is_signed(raw: Any) -> bool:
    """Whether a whole packet carries a MAVLink 2 signature."""
    return raw[0] == MAGIC_V2 and bool(raw[2] & IFLAG_SIGNED)


def next_magic(buf: Any, start: int, cache: list[int]) -> int | None:
    """Smallest offset >= `start` holding a MAVLink magic byte, or None: the scanner's step.

    `cache` (two ints, initially [-1, -1]) keeps, per magic, the last hit in this buffer
    (len(buf) for none), so that a buffer holding only one of the two magics is not
    searched to its end again at every resync. `buf` is anything with `find`."""
    best: int | None = None
    n = len(buf)
    for i, magic in enumerate((b"\xfd", b"\xfe")):
        hit = cache[i]
        if hit < start:
            hit = buf.find(magic, start)
            if hit < 0:
                hit = n
            cache[i] = hit
        if hit < n and (best is None or hit < best):
            best = hit
    return best

if dialect.mcrf4xx is not None:  # fastcrc, a dependency of pymavlink
    crc16: Callable[[bytes], int] = dialect.mcrf4xx
else:  # pragma: no cover - pure Python fallback, as pymavlink has
    def crc16(data: bytes) -> int:
        return int(dialect.x25crc(data).crc)


_HEADER = dialect.MAVLink_header


class FrameError(ValueError):
    """A frame that does not unpack: wrong length or checksum."""


# -- where frames start and end ---------------------------------------------------


def frame_length(magic: int, payload_len: int, incompat_flags: int = 0) -> int:
    """Bytes of a whole frame, from its start marker, payload length and (v2) flags."""
    if magic == MAGIC_V2:
        return HEADER_LEN_V2 + payload_len + CRC_LEN + (
            SIGNATURE_LEN if incompat_flags & IFLAG_SIGNED else 0)
    return HEADER_LEN_V1 + payload_len + CRC_LEN


def header_len(magic: int) -> int:
    return HEADER_LEN_V2 if magic == MAGIC_V2 else HEADER_LEN_V1


def frame_msgid(data: bytes, i: int = 0) -> int:
    """The message id of the frame starting at data[i] (its header must be there)."""
    if data[i] == MAGIC_V2:
        return data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
    return data[i + 5]


def frame_source(data: bytes, i: int = 0) -> tuple[int, int]:
    """(system id, component id) of the frame starting at data[i]."""
    if data[i] == MAGIC_V2:
        return data[i + 5], data[i + 6]
    return data[i + 3], data[i + 4]


def signature_fields(frame: bytes) -> tuple[int, int, bytes]:
    """(link id, 48-bit timestamp, 6-byte signature) of a whole signed MAVLink 2 frame."""
    tail = len(frame) - SIGNATURE_LEN
    return (frame[tail], int.from_bytes(frame[tail + 1:len(frame) - SIGNATURE_HASH_LEN],
                                        "little"), bytes(frame[len(frame) - SIGNATURE_HASH_LEN:]))


def signed_body(frame: bytes) -> bytes:
    """What a signed frame's signature covers: the frame up to its signature bytes (the
    header, payload, CRC, link id and timestamp)."""
    return bytes(frame[:len(frame) - SIGNATURE_HASH_LEN])


def crc_ok(raw: bytes, crc_extra: int) -> bool:
    """Whether a whole MAVLink 1 or 2 frame's checksum fits its bytes and `crc_extra`."""
    end = len(raw) - CRC_LEN - (SIGNATURE_LEN if is_signed(raw) else 0)
    return crc16(bytes(raw[1:end]) + bytes([crc_extra])) == int.from_bytes(
        raw[end:end + CRC_LEN], "little")


def wire_version(raw: bytes) -> int:
    """2 for a MAVLink 2 frame, else 1."""
    return 2 if raw[0] == MAGIC_V2 else 1


def next_marker(data: bytes, start: int) -> int:
    """Index of the next MAVLink 1 or 2 start marker at or after `start`, else len(data):
    `next_magic` for a one-off search (no cache kept between calls)."""
    hit = next_magic(data, start, [-1, -1])
    return len(data) if hit is None else hit


class TlogScan:
    """A tlog whose framing is clean, cut into records (`scan_tlog`)."""

    __slots__ = ("records", "tail_bytes")

    def __init__(self) -> None:
        self.records: list[tuple[int, int, int, int, int]] = []
        """(frame start, frame end, message id, system id, component id), in file order."""
        self.tail_bytes = 0
        """Bytes of a last record cut short (0: the file ends on a record boundary)."""


def scan_tlog(data: bytes) -> TlogScan:
    """Every record of a tlog written record by record (the recorder's); FrameError at
    the first byte where a frame should start and none does. CRCs are not checked here.
    A list of every record: `iter_tlog_frames` gives them one at a time."""
    scan = TlogScan()
    tail = [0]
    scan.records = list(iter_tlog_frames(data, tail))
    scan.tail_bytes = tail[0]
    return scan


def iter_tlog_frames(data: Any, tail: list[int] | None = None
                     ) -> Iterator[tuple[int, int, int, int, int]]:
    """`scan_tlog`'s records one at a time, (frame start, frame end, message id, system id,
    component id), holding none of them: FrameError where a frame should start and none
    does (after the records before it). Once exhausted, `tail[0]` is the bytes of a last
    record cut short. `data` is anything indexable that slices to bytes (bytes, mmap)."""
    n = len(data)
    pos = 0
    while pos + TLOG_TIMESTAMP_LEN < n:
        i = pos + TLOG_TIMESTAMP_LEN
        magic = data[i]
        if magic == MAGIC_V2:
            if i + HEADER_LEN_V2 > n:
                if tail is not None:
                    tail[0] = n - pos
                return
            end = i + frame_length(magic, data[i + 1], data[i + 2])
        elif magic == MAGIC_V1:
            end = i + frame_length(magic, data[i + 1]) if i + 1 < n else n + 1
        else:
            raise FrameError(f"no frame start at byte {i}: framing is not clean")
        if end > n:
            if tail is not None:
                tail[0] = n - pos
            return
        system, component = frame_source(data, i)
        yield i, end, frame_msgid(data, i), system, component
        pos = end


class Fields:
    """A message's fields as plain attributes, under their MAVLink names (`FieldReader`)."""

    __slots__ = ("__dict__",)


class FieldReader:
    """Any message id's fields read straight from a frame (MAVLink 1 or 2, char fields too),
    CRC checked, into a `Fields`: cheaper than pymavlink's objects when only values count."""

    __slots__ = ("wire", "crc_extra", "groups")

    def __init__(self, cls: Any):
        self.wire: struct.Struct = cls.unpacker
        self.crc_extra = bytes([cls.crc_extra])
        codes = re.findall(r"(\d*)([a-zA-Z?])", cls.unpacker.format.lstrip("<"))
        # a char[n] field is one 'ns' value; other arrays are n values
        self.groups = tuple((name, 0 if code == "s" else int(count or 0))
                            for name, (count, code) in zip(cls.ordered_fieldnames, codes,
                                                           strict=True))

    def read(self, frame: bytes) -> Fields:
        """The fields of one whole frame of this id; FrameError on a bad CRC or payload."""
        magic = frame[0]
        sig = SIGNATURE_LEN if magic == MAGIC_V2 and frame[2] & IFLAG_SIGNED else 0
        body_end = len(frame) - CRC_LEN - sig
        if crc16(frame[1:body_end] + self.crc_extra) != frame[body_end] | frame[body_end + 1] << 8:
            raise FrameError("invalid MAVLink CRC")
        payload = frame[header_len(magic):body_end]
        size = self.wire.size
        if len(payload) < size:  # MAVLink 2 drops trailing zero bytes: put them back
            payload = payload + bytes(size - len(payload))
        try:
            values = self.wire.unpack(payload[:size])
        except struct.error as exc:
            raise FrameError(f"payload does not unpack: {exc}") from None
        f = Fields()
        attrs = f.__dict__
        i = 0
        for name, length in self.groups:
            if length:
                attrs[name] = values[i:i + length]
                i += length
            else:
                attrs[name] = values[i]
                i += 1
        return f


def field_reader(msgid: int) -> FieldReader:
    """The `FieldReader` of a message id of the dialect (KeyError if it has none)."""
    return FieldReader(dialect.mavlink_map[msgid])


# -- layouts: MAVLink 2 messages packed and unpacked with the generated tables ---------


class Layout:
    """How one message id goes on the wire, read from its generated class."""

    __slots__ = ("cls", "msgid", "crc_extra", "wire", "size", "names", "arrange", "get_wire",
                 "flatten", "base", "build", "args_to_wire")

    def __init__(self, cls: Any):
        self.cls = cls
        self.msgid: int = cls.id
        self.crc_extra = bytes([cls.crc_extra])
        self.wire: struct.Struct = cls.unpacker
        self.size: int = cls.unpacker.size
        self.names: tuple[str, ...] = tuple(cls.fieldnames)
        if "char" in cls.fieldtypes:
            raise ValueError(f"{cls.msgname} has a char field: pymavlink's path")
        # Unpacked tuple -> constructor arguments, as MAVLink.decode arranges them: the
        # i-th argument is wire field orders[i]; an array of more than one item is a list.
        lengths = list(cls.lengths)
        starts = [sum(lengths[:k]) for k in range(len(lengths))]
        self.arrange = tuple((starts[order], lengths[order]) for order in cls.orders)
        # Message -> the wire struct's items: the generated pack() indexes every array
        # field by its array length.
        wire_names = list(cls.ordered_fieldnames)
        self.get_wire = operator.attrgetter(*wire_names) if len(wire_names) > 1 else (
            lambda m, _n=wire_names[0]: (getattr(m, _n),))
        self.flatten = tuple(cls.array_lengths) if any(cls.array_lengths) else None
        # constructor arguments (`names` order) -> the wire struct's items, for a message
        # without arrays (`pack_args`)
        self.args_to_wire: Callable[[Sequence[Any]], Sequence[Any]] | None = None
        if self.flatten is None:
            order = [self.names.index(w) for w in wire_names]
            self.args_to_wire = (operator.itemgetter(*order) if len(order) > 1
                                 else lambda a, _i=order[0]: (a[_i],))
        # what MAVLink_message.__init__ and the generated __init__ set besides the fields
        proto = cls.__new__(cls)
        dialect.MAVLink_message.__init__(proto, cls.id, cls.msgname)
        proto._fieldnames = cls.fieldnames
        proto._instance_field = cls.instance_field
        proto._instance_offset = cls.instance_offset
        self.base = {k: v for k, v in proto.__dict__.items()
                     if k not in ("_header", "_msgbuf", "_payload", "_crc")}
        self.build: Callable[[tuple[Any, ...], bytes, bool], Any] = self._first_build
        # (written out on first use: ~1 ms a message id)

    def _first_build(self, items: tuple[Any, ...], frame: bytes, signed: bool) -> Any:
        self.build = self._builder()
        return self.build(items, frame, signed)

    # -- unpack --

    def unpack(self, frame: bytes, signed: bool) -> tuple[Any, ...]:
        """The wire struct's items of one whole MAVLink 2 frame of this id (FrameError if
        its length or CRC is wrong), in wire order, arrays flat."""
        mlen = frame[1]
        end = HEADER_LEN_V2 + mlen
        if len(frame) != end + (CRC_LEN + SIGNATURE_LEN if signed else CRC_LEN):
            raise FrameError(f"frame of {len(frame)} bytes does not fit payload length {mlen}")
        crc = frame[end] | (frame[end + 1] << 8)
        if crc16(frame[1:end] + self.crc_extra) != crc:
            raise FrameError(f"invalid MAVLink CRC in msgID {self.msgid} 0x{crc:04x}")
        if mlen < self.size:  # MAVLink 2 drops trailing zero bytes: put them back
            return self.wire.unpack(frame[HEADER_LEN_V2:end] + bytes(self.size - mlen))
        return self.wire.unpack(frame[HEADER_LEN_V2:HEADER_LEN_V2 + self.size])

    def message(self, frame: bytes, signed: bool) -> Any:
        """The message of one whole MAVLink 2 frame of this id (FrameError if it fails)."""
        return self.build(self.unpack(frame, signed), frame, signed)

    def _builder(self) -> Callable[[tuple[Any, ...], bytes, bool], Any]:
        """`build(items, frame, signed)`: the message object, as `MAVLink.decode` makes it.

        Written out per message id (as dataclasses and namedtuple write their
        methods): the attributes as one dict display, fields in their places and
        arrays sliced out, instead of a generic loop over the field plan.
        """
        env: dict[str, Any] = {"new": object.__new__, "cls": self.cls, "Header": _HEADER}
        entries = []
        for k, (name, value) in enumerate(self.base.items()):
            env[f"base{k}"] = value
            entries.append(f"{name!r}: base{k}")
        for name, (start, n) in zip(self.names, self.arrange, strict=True):
            entries.append(f"{name!r}: items[{start}]" if n == 1
                           else f"{name!r}: list(items[{start}:{start + n}])")
        source = f"""
def build(items, frame, signed):
    end = {HEADER_LEN_V2} + frame[1]
    header = new(Header)
    header.__dict__ = {{"mlen": frame[1], "seq": frame[4], "srcSystem": frame[5],
                       "srcComponent": frame[6], "msgId": {self.msgid},
                       "incompat_flags": frame[2], "compat_flags": frame[3]}}
    m = new(cls)
    m.__dict__ = fields = {{{", ".join(entries)},
                           "_header": header, "_msgbuf": frame,
                           "_payload": frame[{HEADER_LEN_V2}:end],
                           "_crc": frame[end] | (frame[end + 1] << 8)}}
    if signed:
        fields["_link_id"] = frame[-{SIGNATURE_LEN}]
    return m
"""
        exec(source, env)  # noqa: S102 - our own text, from the generated tables
        return env["build"]  # type: ignore[no-any-return]

    # -- pack --

    def pack_args(self, args: Sequence[Any]) -> bytes:
        """The full payload of the message the generated constructor would make of `args`
        (its arguments, in order), without making it: the bytes `payload` gives for that
        message. Messages without array fields only (ValueError otherwise); struct.error
        if a value misfits."""
        if self.args_to_wire is None:
            raise ValueError(f"{self.cls.msgname} has array fields: build its message")
        if len(args) != len(self.names):
            raise struct.error(f"{self.cls.msgname} takes {len(self.names)} fields, "
                               f"got {len(args)}")
        return self.wire.pack(*self.args_to_wire(args))

    def payload(self, msg: Any) -> bytes:
        """The full (untruncated) payload of `msg`; struct.error/TypeError if a field misfits."""
        items: Sequence[Any] = self.get_wire(msg)
        if self.flatten is not None:
            flat: list[Any] = []
            for value, n in zip(items, self.flatten, strict=True):
                if n:
                    flat.extend(value[:n])
                else:
                    flat.append(value)
            items = flat
        return self.wire.pack(*items)


def frame(layout: Layout, msg: Any, seq: int, system: int, component: int,
          signing: tuple[bytes, int, int] | None = None) -> bytes:
    """One MAVLink 2 frame of `msg`, as pymavlink packs it; signed with (key, link, timestamp).

    The payload's trailing zero bytes are dropped (MAVLink 2), all but one. The
    message's header, buffer and CRC are set as pymavlink's pack sets them.
    """
    payload = layout.payload(msg)
    out = frame_payload(layout, payload, seq, system, component, signing)
    mlen = out[1]
    msg._header = dialect.MAVLink_header(layout.msgid, out[2], 0, mlen, seq, system, component)
    msg._payload = out[HEADER_LEN_V2:HEADER_LEN_V2 + mlen]
    msg._crc = int.from_bytes(out[HEADER_LEN_V2 + mlen:HEADER_LEN_V2 + mlen + 2], "little")
    msg._msgbuf = bytearray(out)
    return out


def frame_payload(layout: Layout, payload: bytes, seq: int, system: int, component: int,
                  signing: tuple[bytes, int, int] | None = None) -> bytes:
    """One MAVLink 2 frame around a packed payload (`Layout.payload`) of this message id."""
    payload = payload.rstrip(b"\x00") or payload[:1]
    flags = IFLAG_SIGNED if signing is not None else 0
    msgid = layout.msgid
    head = HEADER_V2.pack(MAGIC_V2, len(payload), flags, 0, seq, system, component,
                          msgid & 0xFFFF, msgid >> 16)
    body = head + payload
    out = body + crc16(body[1:] + layout.crc_extra).to_bytes(2, "little")
    if signing is not None:
        key, link_id, timestamp = signing
        out += bytes([link_id]) + timestamp.to_bytes(6, "little")
        out += hashlib.sha256(key + out).digest()[:6]
    return out


LAYOUTS: dict[int, Layout] = {msgid: Layout(cls) for msgid, cls in dialect.mavlink_map.items()
                              if "char" not in cls.fieldtypes}
"""Every message of the dialect without a char field, by id."""


# -- FLEET_RELAY: a relay round message cut into parts ----------------------------------

RELAY_HEADER = struct.Struct("<QHHBBBB")
"""A part's fields before its data: time_usec, part, parts, uav_id, stage, n_known, n_obs."""
RELAY_DATA_LEN = 239
"""Data bytes of one part: `n_known` known lags (part 0), then `n_obs` records."""
RELAY_RECORD = struct.Struct("<BBffff")
"""One observation: step lag (from the message's step), source, z east, z north [m],
var east, var north [m^2] (float32)."""
RELAY_NO_STEP = 255
"""A known lag meaning "nothing known" (or more than 254 steps ago)."""
LAGSUM_DATA_LEN = 200
"""Data bytes of one FLEET_LAGSUM part: its entries (part 0: after the layout byte)."""


def lagsum_entry_size(layout: int) -> int:
    """Bytes of one FLEET_LAGSUM entry in data layout `layout` (`rules.lagsum.wire`): two
    run lengths, then three sums (two with bit 1: the own observation folded into the
    runs') of four float32 (three with bit 0: one variance for both axes)."""
    return 2 + (2 if layout & 2 else 3) * (3 if layout & 1 else 4) * 4


def lagsum_per_part(layout: int) -> int:
    """Entries one FLEET_LAGSUM part holds in data layout `layout` (every part as many as
    part 0, after its layout byte)."""
    return (LAGSUM_DATA_LEN - 1) // lagsum_entry_size(layout)


RELAY_MAX_PARTS = 65535
_RELAY_LAYOUT = LAYOUTS[MSG_FLEET_RELAY]
_RELAY_PAYLOAD_LEN = RELAY_HEADER.size + RELAY_DATA_LEN
assert _RELAY_LAYOUT.size == _RELAY_PAYLOAD_LEN  # the dialect's FLEET_RELAY is this layout
RELAY_PER_PART = RELAY_DATA_LEN // RELAY_RECORD.size
"""Records in a part after the first (13)."""


def relay_payloads(time_usec: int, uav: int, stage: int, known_lags: bytes,
                   records: Sequence[tuple[int, int, float, float, float, float]]
                   ) -> list[bytes]:
    """The payloads of one relay round message's parts, in order: part 0 holds the known
    lags and as many records as fit after them, every later part `RELAY_PER_PART` records.
    struct.error for a value that does not fit its field; ValueError for a message too
    large for `RELAY_MAX_PARTS` parts or for `n_known`."""
    n_known = len(known_lags)
    if n_known > RELAY_DATA_LEN or n_known > 255:
        raise ValueError(f"relay: {n_known} known lags do not fit a part")
    first = (RELAY_DATA_LEN - n_known) // RELAY_RECORD.size
    rest = max(0, len(records) - first)
    parts = 1 + -(-rest // RELAY_PER_PART)
    if parts > RELAY_MAX_PARTS:
        raise ValueError(f"relay: {len(records)} observations need {parts} parts, "
                         f"more than {RELAY_MAX_PARTS}")
    out = []
    start = 0
    for part in range(parts):
        take = first if part == 0 else RELAY_PER_PART
        chunk = records[start:start + take]
        start += take
        data = _records_struct(len(chunk)).pack(*itertools.chain.from_iterable(chunk))
        if part == 0:
            data = known_lags + data
        head = RELAY_HEADER.pack(time_usec, part, parts, uav, stage,
                                 n_known if part == 0 else 0, len(chunk))
        out.append(head + data + bytes(RELAY_DATA_LEN - len(data)))
    return out


_RECORDS_STRUCTS: dict[int, struct.Struct] = {}


def _records_struct(n: int) -> struct.Struct:
    """The layout of n records back to back (one pack call for a part's records)."""
    st = _RECORDS_STRUCTS.get(n)
    if st is None:
        st = _RECORDS_STRUCTS[n] = struct.Struct("<" + RELAY_RECORD.format[1:] * n)
    return st


def relay_frame(payload: bytes, seq: int, system: int, component: int,
                signing: tuple[bytes, int, int] | None = None) -> bytes:
    """One MAVLink 2 frame of a FLEET_RELAY payload (`relay_payloads`)."""
    return frame_payload(_RELAY_LAYOUT, payload, seq, system, component, signing)


def relay_unpack(frame: bytes, signed: bool) -> tuple[tuple[int, ...], bytes]:
    """(header fields as `RELAY_HEADER`, the data bytes) of one whole FLEET_RELAY frame;
    FrameError if its length or CRC is wrong, or its counts overrun the data."""
    mlen = frame[1]
    end = HEADER_LEN_V2 + mlen
    if len(frame) != end + (CRC_LEN + SIGNATURE_LEN if signed else CRC_LEN):
        raise FrameError(f"frame of {len(frame)} bytes does not fit payload length {mlen}")
    if crc16(frame[1:end] + _RELAY_LAYOUT.crc_extra) != frame[end] | (frame[end + 1] << 8):
        raise FrameError(f"invalid MAVLink CRC in msgID {MSG_FLEET_RELAY}")
    payload = frame[HEADER_LEN_V2:end]
    if mlen < _RELAY_PAYLOAD_LEN:  # MAVLink 2 drops trailing zero bytes: put them back
        payload += bytes(_RELAY_PAYLOAD_LEN - mlen)
    head = RELAY_HEADER.unpack_from(payload)
    return head, payload[RELAY_HEADER.size:_RELAY_PAYLOAD_LEN]


def relay_records(data: bytes, n_known: int, n_obs: int
                  ) -> tuple[bytes, list[tuple[int, int, float, float, float, float]]]:
    """(known lags, records) of one part's data; ValueError if the counts overrun it."""
    end = n_known + n_obs * RELAY_RECORD.size
    if end > len(data):
        raise ValueError(f"relay part: {n_known} lags and {n_obs} records overrun "
                         f"{len(data)} data bytes")
    return data[:n_known], list(RELAY_RECORD.iter_unpack(data[n_known:end]))


def split_frames(buf: bytes) -> list[bytes]:
    """Consecutive whole MAVLink packets of `buf`, each on its own (ValueError if `buf` is
    not packets back to back): to cut an oversized batch into datagrams."""
    out = []
    i = 0
    while i < len(buf):
        n = packet_length(buf, i) if len(buf) - i >= MIN_PROBE else None
        if n is None or i + n > len(buf):
            raise ValueError(f"no whole MAVLink packet at byte {i}")
        out.append(buf[i:i + n])
        i += n
    return out
