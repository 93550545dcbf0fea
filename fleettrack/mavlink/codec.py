"""Sans-IO MAVLink 2 codec of the fleet: `Codec` (scan, resync, signing, admission,
counters) and `Packed`; and, re-exported, the names of the modules it is made of.

The package by job (none imports this module):

- `framing`: frame lengths, ids, layouts, scanners (the one owner of byte offsets);
- `signing`: the signing constants, clock and signature check;
- `counters`: `CodecCounters`, what a codec drops and why;
- `values`: wire-type conversions and the value-check table decode applies;
- `frames`: light frames (`EstimateFrame`, `RelayFrame`, `LightFrame`, `Decoded`), with
  one generated light class a message id in `generated/light.py`;
- `messages`: core values to messages and back (estimates, verdicts, observations, truth),
  and `Packed`, a message given by its arguments;
- `records`: the simulator's records and commands (labels, drops, links, counters, ...);
- `round_wire`: the rules' own round messages' forms (each in its folder's `wire`),
  which `encode_round` and the light decoders read; relay's parts are re-exported;
- `enums`: the dialect's enums as Python enums.

Every public name of those modules stays importable from here (`__all__` below lists
them), so `from fleettrack.mavlink import codec` reaches the whole wire form.
Other code builds messages with these helpers or with `Codec.mav.<name>_encode(...)`,
and reads enum constants from `dialect` re-exported here.

`Codec` takes bytes and gives messages, and back; it never touches a socket or
reads a clock: the signing timestamp comes from the caller (`now_s`).
Bad input from the network never raises: every dropped frame is counted in
`Codec.counters` (and logged at a rate halving with each repeat).

Framing. Each datagram is parsed on its own, from a clean state (pymavlink's
stateful `parse_buffer` is not used, so one bad datagram never affects the
next). Frames are located by their start marker and length; a frame that fails
(bad CRC, truncated, unknown id in the middle of other bytes) is dropped and the
scan resumes one byte after its start marker, so a valid packet that follows a
damaged one in the same datagram is still found. A run of bad bytes counts
once, under the first failure found in it (`bad_frame`, `truncated`,
`bad_crc` or `unknown_msgid`); a well-formed frame whose id is unknown to the
dialect counts in `unknown_msgid`.

Signing (MAVLink 2 message signing, as in pymavlink's `MAVLinkSigning`): a
32-byte secret key; a 48-bit timestamp in units of 10 µs since
2015-01-01T00:00:00Z, 6-byte truncated SHA-256 of key + frame; replay
protection per (system id, component id, link id) stream: a timestamp must be
strictly greater than the last one accepted on its stream, and a new stream
is accepted only if at most one minute behind the local clock. Unlike
pymavlink's `check_signature`, a stream's timestamp is only advanced by a
packet whose signature verifies, so forged packets cannot lock a stream out.
With a key set, unsigned packets (MAVLink 1 included) are rejected (`unsigned`),
except the ids in `UNSIGNED_ACCEPTED` (RADIO_STATUS, as ArduPilot's
`accept_unsigned_callback`: a telemetry radio inserts it unsigned);
without a key, signed packets are accepted unverified. Outgoing timestamps are
max(caller's clock, last outgoing + 1, newest accepted incoming), so they
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable
from typing import Any

from fleettrack.core.types import Contribution, Estimate
from fleettrack.mavlink import framing, round_wire, signing
from fleettrack.mavlink.counters import COUNTER_NAMES, CodecCounters
from fleettrack.mavlink.enums import (
    FOLLOW_TARGET_CAP_ACCEL,
    FOLLOW_TARGET_CAP_POS,
    FOLLOW_TARGET_CAP_VEL,
    DropReason,
    EstimateFlags,
    FaultAction,
    FaultLabelState,
    FaultSource,
    LinksFlags,
)
from fleettrack.mavlink.frames import (
    ESTIMATE_LAYOUT,
    Decoded,
    EstimateFrame,
    LightFrame,
    RelayFrame,
    light_estimate,
    mark_signed,
)
from fleettrack.mavlink.framing import (
    CRC_LEN,
    HEADER_LEN_V2,
    IFLAG_SIGNED,
    MAGIC_V1,
    MAGIC_V2,
    MARKERS,
    SIGNATURE_LEN,
    frame_length,
    frame_msgid,
    next_marker,
)
from fleettrack.mavlink.generated import fleettrack as dialect
from fleettrack.mavlink.generated import light as generated_light
from fleettrack.mavlink.messages import (
    _CONTRIBUTION_SETTERS,
    ESTIMATE_WIRE,
    INFORMATION_FORM,
    Message,
    Packed,
    TargetTruth,
    VehiclePose,
    _trusted,
    detection_from_landing_target,
    estimate_flags,
    estimate_from_msg,
    estimate_to_msg,
    follow_target_msg,
    global_position_int_msg,
    landing_target_msg,
    message_from_msg,
    observation_from_follow_target,
    observation_from_global_position_int,
    pose_from_msgs,
    truth_from_msg,
    truth_msg,
    verdict_from_msg,
    verdict_to_msg,
    wire_arrays,
)
from fleettrack.mavlink.records import (
    counters_msg,
    drop_msg,
    fault_command_msg,
    fault_label_msg,
    links_from_msg,
    links_msg,
    scenario_digest_msg,
    scenario_digest_of,
    sync_msg,
)
from fleettrack.mavlink.signing import (
    KEY_LEN,
    SIGNING_EPOCH_UNIX_S,
    SIGNING_NEW_STREAM_WINDOW,
    SIGNING_TICKS_PER_S,
    UNSIGNED_ACCEPTED,
    signing_timestamp,
)
from fleettrack.mavlink.values import (
    FLT_MAX,
    SETPOINT_LIMITS,
    VALUE_CHECKS,
    SetpointLimits,
    s_to_usec,
    usec_to_s,
)
from fleettrack.rules.relay.wire import (
    RelayAssembler,
    batch,
    relay_from_parts,
    relay_payloads,
)

logger = logging.getLogger(__name__)
_SIGNED_TAIL = CRC_LEN + SIGNATURE_LEN

__all__ = [
    # this module's own
    "Codec", "CodecCounters", "Packed", "TICK_MESSAGES", "light_decoder",
    # re-exported: the dialect and the modules the codec is made of
    "dialect", "DropReason", "EstimateFlags", "FaultAction", "FaultLabelState", "FaultSource",
    "FOLLOW_TARGET_CAP_ACCEL", "FOLLOW_TARGET_CAP_POS", "FOLLOW_TARGET_CAP_VEL", "LinksFlags",
    "Decoded", "EstimateFrame",
    "LightFrame", "RelayFrame", "Message", "TargetTruth", "estimate_flags", "estimate_from_msg",
    "estimate_to_msg", "follow_target_msg", "global_position_int_msg", "message_from_msg",
    "observation_from_follow_target", "observation_from_global_position_int", "truth_from_msg",
    "truth_msg", "verdict_from_msg", "verdict_to_msg", "counters_msg", "drop_msg",
    "fault_command_msg", "fault_label_msg", "links_from_msg", "links_msg", "scenario_digest_msg",
    "scenario_digest_of", "sync_msg", "RelayAssembler", "batch", "relay_from_parts",
    "relay_payloads", "KEY_LEN", "SIGNING_EPOCH_UNIX_S", "SIGNING_NEW_STREAM_WINDOW",
    "SIGNING_TICKS_PER_S", "UNSIGNED_ACCEPTED", "signing_timestamp", "FLT_MAX", "SETPOINT_LIMITS",
    "SetpointLimits", "s_to_usec", "usec_to_s", "landing_target_msg",
    "detection_from_landing_target", "pose_from_msgs", "VehiclePose",
]
_TESTS_REACH = (_CONTRIBUTION_SETTERS, _trusted)
"""Private helpers tests reach through this module (the codec's own trusted builders)."""


_NullFile = signing.NullFile


# --- the codec ---


class Codec:
    """MAVLink 2 encoder/decoder of one endpoint (system_id, component_id), sans IO.

    `encode(msg, now_s=...)` gives the bytes of one packet (signed when a key is
    set; `now_s` is Unix time in seconds, used only for the signing timestamp);
    `decode(datagram, now_s=...)` gives the messages in one datagram and counts
    the rest in `counters`. Not thread-safe; one codec per process (or per link).
    With `light_estimates`, decode gives each FLEET_ESTIMATE as an `EstimateFrame`
    (its fields and frame, no pymavlink object): for the fleet's own hot paths; with
    `light_ids`, each message of those ids as a `LightFrame` (the same idea, any id).
    """

    def __init__(
        self,
        system_id: int,
        component_id: int,
        *,
        signing_key: bytes | None = None,
        link_id: int = 0,
        allowed_systems: frozenset[int] | None = None,
        light_estimates: bool = False,
        light_ids: frozenset[int] = frozenset(),
    ) -> None:
        if not 1 <= system_id <= 255:
            raise ValueError(f"system_id must be 1..255, got {system_id}")
        if not 0 <= component_id <= 255:
            raise ValueError(f"component_id must be 0..255, got {component_id}")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link_id must be 0..255, got {link_id}")
        if signing_key is not None and len(signing_key) != KEY_LEN:
            raise ValueError(f"signing_key must be {KEY_LEN} bytes, got {len(signing_key)}")
        self.system_id = system_id
        self.component_id = component_id
        self.link_id = link_id
        self.allowed_systems = allowed_systems
        self.counters = CodecCounters()
        self._key = bytes(signing_key) if signing_key is not None else None
        # Outgoing: the generated class packs and signs (its signing state holds
        # our key, link id and next timestamp).
        self._tx = dialect.MAVLink(_NullFile(), system_id, component_id)
        if self._key is not None:
            self._tx.signing.secret_key = self._key
            self._tx.signing.link_id = link_id
            self._tx.signing.sign_outgoing = True
        # Incoming: a key-less instance only unpacks and checks the CRC; the
        # signature and replay checks are ours.
        self._rx = dialect.MAVLink(_NullFile(), system_id, component_id)
        self._streams: dict[tuple[int, int, int], int] = {}
        # MAVLink 2 frame -> message, by id (the rest: pymavlink's decoder)
        self._decoders: dict[int, Callable[[bytes, bool], Any]] = dict(_DECODERS)
        if light_estimates:
            self._decoders[_ESTIMATE_ID] = light_estimate
            for wire in round_wire.forms():  # the rules' own round messages' parts
                self._decoders[wire.msgid] = wire.light
        for msgid in light_ids:  # ValueError: no light frame
            self._decoders[msgid] = light_decoder(msgid)
        self._stream_buf = b""
        self._stream_bad_run = False

    @property
    def mav(self) -> Any:
        """The generated `MAVLink` object, for its `<message>_encode(...)` constructors."""
        return self._tx

    @property
    def signing(self) -> bool:
        return self._key is not None

    @property
    def signing_timestamp(self) -> int:
        """Timestamp (10 µs ticks since 2015) the next signed packet will carry, at least."""
        return int(self._tx.signing.timestamp)

    # -- encode --

    def encode(self, msg: Message | Packed, *, now_s: float | None = None) -> bytes:
        """One MAVLink 2 packet. `now_s`: Unix time [s] for the signing timestamp.

        When signing, pass the shell's wall clock (`time.time()`) at least with the
        first packet: receivers refuse a new stream more than a minute behind their
        clock. Without `now_s` the timestamp just counts on from the last one.

        Raises ValueError for a message whose fields do not fit its wire types
        (our bug, not the network's).
        """
        tx = self._tx
        buf: bytes
        if isinstance(msg, Packed):  # a message by its arguments: packed, no object built
            try:
                payload = msg.layout.pack_args(msg.args)
            except (struct.error, OverflowError, TypeError) as exc:
                raise ValueError(f"cannot encode {msg.get_type()}: {exc}") from exc
            buf = framing.frame_payload(msg.layout, payload, tx.seq, self.system_id,
                                        self.component_id, self._signature(now_s))
            tx.seq = (tx.seq + 1) % 256
            return buf
        layout = framing.LAYOUTS.get(msg.id)
        try:
            if layout is None or layout.cls is not type(msg):  # not of this dialect
                if self._key is not None and now_s is not None:
                    tx.signing.timestamp = max(tx.signing.timestamp, signing_timestamp(now_s))
                buf = msg.pack(tx)  # pymavlink signs and counts the timestamp on
            else:
                buf = framing.frame(layout, msg, tx.seq, self.system_id, self.component_id,
                                    self._signature(now_s))
        except (struct.error, OverflowError, TypeError, AttributeError, IndexError) as exc:
            raise ValueError(f"cannot encode {msg.get_type()}: {exc}") from exc
        tx.seq = (tx.seq + 1) % 256
        return buf

    def _signature(self, now_s: float | None) -> tuple[bytes, int, int] | None:
        """(key, link id, timestamp) for the next outgoing packet; None without a key."""
        if self._key is None:
            return None
        signing = self._tx.signing
        if now_s is not None:
            signing.timestamp = max(signing.timestamp, signing_timestamp(now_s))
        timestamp = signing.timestamp
        signing.timestamp = timestamp + 1
        return self._key, self.link_id, timestamp

    # -- decode --

    def encode_estimate(self, est: Estimate | Contribution, flags: EstimateFlags | int = 0, *,
                        now_s: float | None = None) -> bytes:
        """`encode(estimate_to_msg(est, flags))` without building the message object:
        the fleet's most frequent packet, packed straight from the estimate's arrays
        (or a contribution's values, which are the wire's already)."""
        try:
            if type(est) is Contribution and est.dim == 4:  # 4 + 10 values: x and cov as sent
                payload = ESTIMATE_WIRE.pack(s_to_usec(est.t_s), *est.values, est.uav,
                                              est.stage, 4, int(flags) | INFORMATION_FORM)
            else:
                n, x, cov = wire_arrays(est)  # ValueError for a dimension the wire lacks
                payload = ESTIMATE_WIRE.pack(
                    s_to_usec(est.t_s), *x, *cov, est.uav, est.stage, n,
                    int(flags) | (INFORMATION_FORM if est.information else 0))
        except struct.error as exc:
            raise ValueError(f"cannot encode FLEET_ESTIMATE: {exc}") from exc
        tx = self._tx
        buf = framing.frame_payload(ESTIMATE_LAYOUT, payload, tx.seq, self.system_id,
                                    self.component_id, self._signature(now_s))
        tx.seq = (tx.seq + 1) % 256
        return buf

    def frames(self, layout: framing.Layout, payloads: list[bytes], *,
               now_s: float | None = None) -> list[bytes]:
        """The MAVLink 2 frames of a message's parts, in order (signed when keyed)."""
        seq = self._tx.seq
        out = [framing.frame_payload(layout, payload, (seq + i) % 256, self.system_id,
                                     self.component_id, self._signature(now_s))
               for i, payload in enumerate(payloads)]
        self._tx.seq = (seq + len(out)) % 256
        return out

    def encode_parts(self, msg: Any, dt_s: float, *, now_s: float | None = None
                     ) -> list[bytes]:
        """A rule's own round message as its parts' frames (`round_wire`), in order."""
        wire = round_wire.of_message(msg)
        if wire is None:
            raise ValueError(f"no wire form of parts for {type(msg).__name__}")
        return self.frames(wire.layout, wire.payloads(msg, dt_s), now_s=now_s)

    def encode_round(self, msg: Any, flags: int, dt_s: float, *, now_s: float | None = None,
                     budget: int = framing.DATAGRAM_BUDGET) -> list[bytes]:
        """A follower's message as datagrams: an Estimate or Contribution as one
        FLEET_ESTIMATE, a rule's own message as its parts (up to `budget` bytes each)."""
        wire = round_wire.of_message(msg)
        if wire is not None:
            return batch(self.frames(wire.layout, wire.payloads(msg, dt_s), now_s=now_s),
                         budget)
        return [self.encode_estimate(msg, flags, now_s=now_s)]

    def decode(self, datagram: bytes, *, now_s: float | None = None) -> list[Decoded]:
        """Every valid message in one datagram; everything else is counted and dropped.

        Each datagram is parsed from a clean state: a frame cut short by the end of
        the datagram is dropped (`truncated`). `now_s`: Unix time [s], used (when
        signing) to refuse new streams more than a minute old. Never raises.
        """
        self.counters.received += 1
        if not datagram:
            self.counters.bad_frame += 1  # an empty datagram: counted like any reject
            return []
        data = bytes(datagram)
        out: list[Decoded] = []
        # The fleet's datagrams: MAVLink 2 frames of known ids back to back. Anything
        # else (noise, a bad CRC, MAVLink 1, a string message) from there on: `_scan`.
        n = len(data)
        i = 0
        decoders = self._decoders
        counters = self.counters
        while n - i >= HEADER_LEN_V2 and data[i] == MAGIC_V2:
            iflags = data[i + 2]
            if iflags & ~IFLAG_SIGNED:
                break
            # framing.frame_length and frame_msgid, written out: the fleet's hottest loop
            end = i + HEADER_LEN_V2 + data[i + 1] + (_SIGNED_TAIL if iflags else CRC_LEN)
            msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            decoder = decoders.get(msgid)
            if end > n or decoder is None:
                break
            frame = data[i:end]
            try:
                msg = decoder(frame, iflags == IFLAG_SIGNED)
            except framing.FrameError:
                break
            i = end
            problem = self._admit(msg, msgid, frame[5], frame, iflags == IFLAG_SIGNED, now_s)
            if problem is not None:
                self._count(problem, f"{msg.get_type()} from {frame[5]}")
                continue
            counters.decoded += 1
            out.append(msg)
        if i < n:
            rest, _, _ = self._scan(data[i:], final=True, in_bad_run=False, now_s=now_s)
            out += rest
        return out

    def feed(self, chunk: bytes, *, now_s: float | None = None) -> list[Decoded]:
        """Stream mode (serial, TCP, a tlog's packet bytes): frames may span chunks.

        An incomplete frame at the end of the chunk is kept (at most one frame,
        280 bytes) until the next call completes it. Independent of `decode`.
        """
        self.counters.received += 1
        data = self._stream_buf + bytes(chunk)
        out, used, self._stream_bad_run = self._scan(
            data, final=False, in_bad_run=self._stream_bad_run, now_s=now_s
        )
        self._stream_buf = data[used:]
        return out

    def _scan(
        self, data: bytes, *, final: bool, in_bad_run: bool, now_s: float | None
    ) -> tuple[list[Decoded], int, bool]:
        """Parse `data`; return the messages, how many bytes were used, the bad-run state.

        With final=False, stop before an incomplete frame instead of dropping it.
        A run of bad bytes is counted once (in_bad_run).
        """
        n = len(data)
        out: list[Decoded] = []
        i = 0

        def fail(counter: str, detail: str) -> None:
            if not in_bad_run:
                self._count(counter, detail)

        while i < n:
            magic = data[i]
            if magic != MAGIC_V2 and magic != MAGIC_V1:
                j = next_marker(data, i + 1)
                fail("bad_frame", f"{j - i} bytes without a start marker")
                in_bad_run = True
                i = j
                continue
            if magic == MAGIC_V2:
                if n - i < 3:
                    if not final:
                        break
                    fail("truncated", "v2 header cut short")
                    in_bad_run = True
                    i += 1
                    continue
                iflags = data[i + 2]
                if iflags & ~IFLAG_SIGNED:
                    fail("bad_frame", f"unknown incompat flags 0x{iflags:02x}")
                    in_bad_run = True
                    i += 1
                    continue
                signed = bool(iflags & IFLAG_SIGNED)
                length = frame_length(magic, data[i + 1], iflags)
            else:
                if n - i < 2:
                    if not final:
                        break
                    fail("truncated", "v1 header cut short")
                    in_bad_run = True
                    i += 1
                    continue
                signed = False
                length = frame_length(magic, data[i + 1])
            end = i + length
            if end > n:
                if not final:
                    break
                fail("truncated", f"frame of {length} bytes, {n - i} left")
                in_bad_run = True
                i += 1
                continue
            frame = data[i:end]
            msgid = frame_msgid(frame)
            if msgid not in dialect.mavlink_map:
                # Well framed if it ends where the data or another frame starts:
                # then skip it whole; otherwise treat it as noise and resynchronise.
                if end == n or data[end] in MARKERS:
                    self._count("unknown_msgid", f"message id {msgid}")
                    in_bad_run = False
                    i = end
                else:
                    fail("unknown_msgid", f"message id {msgid}")
                    in_bad_run = True
                    i += 1
                continue
            msg, counter, detail = self._unpack(frame, magic, msgid, signed)
            if msg is None:
                fail(counter, detail)
                in_bad_run = True
                i += 1
                continue
            # A frame with a valid CRC: consume it whole.
            in_bad_run = False
            i = end
            problem = self._admit(msg, msg.get_msgId(), msg.get_srcSystem(), frame, signed, now_s)
            if problem is not None:
                self._count(problem, f"{msg.get_type()} from {msg.get_srcSystem()}")
                continue
            self.counters.decoded += 1
            out.append(msg)
        return out, i, in_bad_run

    def _unpack(self, frame: bytes, magic: int, msgid: int, signed: bool
                ) -> tuple[Any, str, str]:
        """(message, "", "") of one located frame, or (None, counter, detail) if it fails."""
        try:
            decoder = self._decoders.get(msgid) if magic == MAGIC_V2 else None
            if decoder is not None:
                return decoder(frame, signed), "", ""
            # MAVLink 1, strings: rare here, pymavlink's own decoder
            return self._rx.decode(bytearray(frame)), "", ""
        except framing.FrameError as exc:
            return None, "bad_crc", str(exc)
        except dialect.MAVError as exc:
            return None, "bad_crc", exc.message
        except Exception as exc:  # network input must never raise
            return None, "bad_frame", f"unpack failed: {exc!r}"

    def _admit(
        self, msg: Any, msgid: int, src_system: int, frame: bytes, signed: bool,
        now_s: float | None,
    ) -> str | None:
        """None if `msg` passes signing, sender and value checks, else the counter to bump."""
        if self._key is not None:
            if not signed:
                if msgid not in UNSIGNED_ACCEPTED:
                    return "unsigned"
            else:
                problem = self._check_signature(frame, src_system, msg.get_srcComponent(),
                                                now_s)
                if problem is not None:
                    return problem
                mark_signed(msg, frame)
        if self.allowed_systems is not None and src_system not in self.allowed_systems:
            return "foreign_system"
        check = VALUE_CHECKS.get(msgid)
        if check is not None and not check(msg):
            return "bad_value"
        return None

    def _check_signature(
        self, frame: bytes, src_system: int, src_component: int, now_s: float | None
    ) -> str | None:
        assert self._key is not None
        verified = signing.verify(self._key, frame)
        if verified is None:
            return "bad_signature"
        link_id, timestamp = verified
        stream = (src_system, src_component, link_id)
        last = self._streams.get(stream)
        if last is not None:
            if timestamp <= last:
                return "replayed"
        else:
            local = self._tx.signing.timestamp
            if now_s is not None:
                local = max(local, signing_timestamp(now_s))
            if timestamp + SIGNING_NEW_STREAM_WINDOW < local:
                return "replayed"
        self._streams[stream] = timestamp
        # MAVLink signing: our clock never runs behind a timestamp we accepted.
        self._tx.signing.timestamp = max(self._tx.signing.timestamp, timestamp)
        return None

    def _count(self, counter: str, detail: str) -> None:
        assert counter in COUNTER_NAMES
        value = getattr(self.counters, counter) + 1
        setattr(self.counters, counter, value)
        if value & (value - 1) == 0:  # 1st, 2nd, 4th, 8th, ... occurrence
            logger.warning("dropped input (%s #%d): %s", counter, value, detail)


TICK_MESSAGES = frozenset({dialect.MAVLINK_MSG_ID_FOLLOW_TARGET,
                           dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED})
"""What reaches a lockstep companion every step besides estimates: its observation and
its autopilot's clock tick (`Codec(light_ids=TICK_MESSAGES)`)."""


def light_decoder(msgid: int) -> Callable[[bytes, bool], LightFrame]:
    """`decode(frame, signed)`: the `LightFrame` of one whole MAVLink 2 frame of `msgid`
    (FrameError if its length or CRC is wrong), with the values pymavlink's message has.
    ValueError for an id with no generated light class (`regenerate.LIGHT_MESSAGES`)."""
    decoder = generated_light.DECODERS.get(msgid)
    if decoder is None:
        raise ValueError(f"message id {msgid} has no light frame: add its name to "
                         "fleettrack.mavlink.regenerate.LIGHT_MESSAGES and run `make dialect`")
    return decoder


_ESTIMATE_ID = dialect.MAVLINK_MSG_ID_FLEET_ESTIMATE
_DECODERS = {msgid: layout.message for msgid, layout in framing.LAYOUTS.items()}
