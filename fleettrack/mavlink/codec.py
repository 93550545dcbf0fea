"""Sans-IO MAVLink 2 codec of the fleet, and conversions to and from the core's value types.

The one module that imports the generated dialect (`fleettrack.mavlink.generated`):
other code builds messages with the helpers below or with `Codec.mav.<name>_encode(...)`,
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
increase strictly even when `now_s` does not.

Precision. Times travel as integer microseconds (`time_usec`: the core's
`t_s` is quantised to 1 µs) or milliseconds (FOLLOW_TARGET.timestamp,
GLOBAL_POSITION_INT.time_boot_ms). Geodetic positions travel in degE7:
1e-7 degree is 1.1 cm of latitude (and 1.1 cm × cos(lat) of longitude), so a
position round trip through FOLLOW_TARGET is within ~0.6 cm per axis. FLEET_ESTIMATE
and FLEET_TRUTH carry doubles: exact. Float fields (variances, statistics) are float32.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import itertools
import logging
import math
import struct
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any, Protocol, TypeVar

import numpy as np

from fleettrack.core.limits import (
    ACCEL_MAX_MPS2,
    ALTITUDE_MAX_M,
    LIMITS,
    POSITION_MAX_M,
    SPEED_MAX_MPS,
)
from fleettrack.core.rules.relay import RelayMessage
from fleettrack.core.rules.relay import step_index as relay_step_index
from fleettrack.core.types import (
    FINAL_STAGE,
    Contribution,
    Estimate,
    FaultKind,
    FloatArray,
    Observation,
    Verdict,
    VerdictState,
    symmetric_index,
    upper_triangle,
)
from fleettrack.mavlink import framing, ids
from fleettrack.mavlink.framing import (
    CRC_LEN,
    HEADER_LEN_V2,
    IFLAG_SIGNED,
    LINKS_MAX,
    MAGIC_V1,
    MAGIC_V2,
    MARKERS,
    SIGNATURE_LEN,
    frame_length,
    frame_msgid,
    next_marker,
)
from fleettrack.mavlink.generated import fleettrack as dialect
from fleettrack.mavlink.geo import Home

logger = logging.getLogger(__name__)
_T = TypeVar("_T")
_SIGNED_TAIL = CRC_LEN + SIGNATURE_LEN

__all__ = [
    "Codec",
    "CodecCounters",
    "Decoded",
    "DropReason",
    "LinksFlags",
    "EstimateFlags",
    "EstimateFrame",
    "LightFrame",
    "RelayAssembler",
    "RelayFrame",
    "FaultAction",
    "FaultLabelState",
    "FaultSource",
    "Message",
    "Packed",
    "SETPOINT_LIMITS",
    "SetpointLimits",
    "TargetTruth",
    "UNSIGNED_ACCEPTED",
    "counters_msg",
    "dialect",
    "drop_msg",
    "estimate_flags",
    "estimate_from_msg",
    "estimate_to_msg",
    "fault_command_msg",
    "fault_label_msg",
    "follow_target_msg",
    "global_position_int_msg",
    "links_from_msg",
    "links_msg",
    "observation_from_follow_target",
    "observation_from_global_position_int",
    "relay_from_parts",
    "relay_payloads",
    "s_to_usec",
    "signing_timestamp",
    "truth_from_msg",
    "truth_msg",
    "usec_to_s",
    "verdict_from_msg",
    "verdict_to_msg",
]

Message = dialect.MAVLink_message
"""A decoded or built MAVLink message (pymavlink's generated message class)."""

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

FLT_MAX = float(np.finfo(np.float32).max)

FOLLOW_TARGET_CAP_POS = 1 << 0
FOLLOW_TARGET_CAP_VEL = 1 << 1


# --- enums of the dialect, as Python enums (tests check they match the XML) ---


class EstimateFlags(enum.IntFlag):
    """FLEETTRACK_ESTIMATE_FLAGS: state of the filter when it published an estimate."""

    NONE = 0
    OBSERVATION_USED = 1
    OBSERVATION_ISOLATED = 2
    LOC_ACTIVE = 4
    CN_ACTIVE = 8
    NEIGHBOUR_ISOLATED = 16
    PREDICTION_ONLY = 32
    INFORMATION_FORM = 64


class FaultLabelState(enum.IntEnum):
    START = 1
    END = 2


class FaultSource(enum.IntEnum):
    SCHEDULED = 1
    LIVE = 2


class DropReason(enum.IntEnum):
    CN = 1
    LOSS = 2
    LOC = 3
    BURST = 4
    QUEUE = 5


class FaultAction(enum.IntEnum):
    INJECT = 1
    CLEAR = 2


# --- counters ---


@dataclass(slots=True)
class CodecCounters:
    """What `Codec.decode` saw. Every frame that is not returned is counted exactly once."""

    received: int = 0  # datagrams passed to decode() (or chunks to feed())
    decoded: int = 0  # messages returned
    bad_frame: int = 0  # bytes that are no MAVLink frame (no start marker, unknown incompat flags)
    truncated: int = 0  # frame cut short by the end of the datagram
    bad_crc: int = 0  # checksum mismatch (or a payload pymavlink cannot unpack)
    unknown_msgid: int = 0  # message id not in the dialect
    bad_signature: int = 0  # signing on: signature does not verify (wrong key, tampering)
    unsigned: int = 0  # signing on: packet not signed
    replayed: int = 0  # signing on: timestamp not newer than the stream's last, or stale
    foreign_system: int = 0  # sender not in allowed_systems
    bad_value: int = 0  # NaN/inf or out-of-range values in a field the project consumes

    @property
    def malformed(self) -> int:
        """Frames that could not be parsed."""
        return self.bad_frame + self.truncated + self.bad_crc + self.unknown_msgid

    @property
    def rejected(self) -> int:
        """Well-formed frames refused by policy (signing, sender, values)."""
        return (
            self.bad_signature
            + self.unsigned
            + self.replayed
            + self.foreign_system
            + self.bad_value
        )

    @property
    def dropped(self) -> int:
        return self.malformed + self.rejected

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


_COUNTER_NAMES = frozenset(f.name for f in fields(CodecCounters)) - {"received", "decoded"}


class _NullFile:
    """The generated MAVLink class wants a file; the codec never writes to it."""

    def write(self, data: bytes) -> None:  # pragma: no cover - never called by the codec
        pass


# --- time ---


def s_to_usec(t_s: float) -> int:
    """Simulation seconds -> integer microseconds (rounded)."""
    if not math.isfinite(t_s) or t_s < 0:
        raise ValueError(f"time must be finite and >= 0, got {t_s!r}")
    return round(t_s * 1_000_000)


def usec_to_s(t_usec: int) -> float:
    return t_usec / 1_000_000


def _s_to_ms(t_s: float) -> int:
    if not math.isfinite(t_s) or t_s < 0:
        raise ValueError(f"time must be finite and >= 0, got {t_s!r}")
    return round(t_s * 1000)


def signing_timestamp(now_s: float) -> int:
    """Unix time in seconds -> MAVLink signing timestamp (10 µs ticks since 2015-01-01 UTC)."""
    if not math.isfinite(now_s):
        raise ValueError(f"now_s must be finite, got {now_s!r}")
    ticks = math.floor((now_s - SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S)
    return min(max(ticks, 0), _SIGNING_TS_MAX)


# --- value checks applied by decode ---


def _finite(*values: float) -> bool:
    try:
        # any NaN or infinity makes the sum non-finite; fsum raises on inf - inf
        if math.isfinite(math.fsum(values)):
            return True
    except (OverflowError, ValueError):
        pass
    return all(math.isfinite(v) for v in values)


def _lat_lon_ok(lat_e7: int, lon_e7: int) -> bool:
    return abs(lat_e7) <= 900_000_000 and abs(lon_e7) <= 1_800_000_000


_ALTITUDE = LIMITS["altitude_m"]
_VARIANCE_MAX = LIMITS["variance_m2"].hi


def _check_follow_target(m: Any) -> bool:
    """Position on the globe, a physical altitude, variances (<= 0: unknown) in range."""
    return (_lat_lon_ok(m.lat, m.lon) and _finite(m.alt, *m.position_cov)
            and _ALTITUDE.contains(m.alt) and max(m.position_cov) <= _VARIANCE_MAX)


def _check_global_position_int(m: Any) -> bool:
    return _lat_lon_ok(m.lat, m.lon)


def _check_estimate(m: Any) -> bool:
    return m.dim in (2, 4) and _finite(*m.x, *m.cov)


_FAULT_KINDS = frozenset(k.value for k in FaultKind)
_VERDICT_STATES = frozenset(s.value for s in VerdictState)
_FAULT_ACTIONS = frozenset(a.value for a in FaultAction)


def _check_verdict(m: Any) -> bool:
    return (
        m.kind in _FAULT_KINDS
        and m.state in _VERDICT_STATES
        and _finite(m.statistic)
    )


def _check_truth(m: Any) -> bool:
    return _finite(*m.x, m.home_alt) and _lat_lon_ok(m.home_lat, m.home_lon)


def _check_fault_command(m: Any) -> bool:
    return (
        m.action in _FAULT_ACTIONS
        and m.kind in _FAULT_KINDS
        and _finite(m.value_x, m.value_y)
    )


@dataclass(frozen=True, slots=True)
class SetpointLimits:
    """What a position target may ask of a simulated or real multicopter, per axis.

    Far beyond any flight (a fleet flies within a few km of home at tens of m/s), well
    inside what the vehicle model computes with: a setpoint outside is refused
    (`bad_value`), never flown. NaN or infinity is outside every range."""

    local_xy_m: float = POSITION_MAX_M  # SET_POSITION_TARGET_LOCAL_NED x, y
    alt_m: float = ALTITUDE_MAX_M  # local z and global alt, either sign
    speed_mps: float = SPEED_MAX_MPS  # each of vx, vy, vz
    accel_mps2: float = ACCEL_MAX_MPS2  # each of afx, afy, afz
    yaw_rad: float = 1e3  # yaw and yaw_rate (rad/s), when the type mask uses them


SETPOINT_LIMITS = SetpointLimits()

_IGNORE_YAW = 0x400  # POSITION_TARGET_TYPEMASK_YAW_IGNORE
_IGNORE_YAW_RATE = 0x800  # POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


def _within(limit: float, *values: float) -> bool:
    # `not abs(v) <= limit` is true for NaN too
    return all(abs(v) <= limit for v in values)


def _setpoint_motion_ok(m: Any) -> bool:
    """Velocity, acceleration and (if used) yaw of a SET_POSITION_TARGET_*: within limits.

    Position, velocity and acceleration are checked whatever the type mask says (ground
    stations send 0 in the fields they ignore; a model that read a NaN there would die);
    yaw and yaw rate, which stations do leave NaN, only when the mask uses them."""
    lim = SETPOINT_LIMITS
    mask = m.type_mask
    return (_within(lim.speed_mps, m.vx, m.vy, m.vz)
            and _within(lim.accel_mps2, m.afx, m.afy, m.afz)
            and (mask & _IGNORE_YAW or _within(lim.yaw_rad, m.yaw))
            and (mask & _IGNORE_YAW_RATE or _within(lim.yaw_rad, m.yaw_rate)))


def _check_setpoint_local(m: Any) -> bool:
    lim = SETPOINT_LIMITS
    return (_within(lim.local_xy_m, m.x, m.y) and _within(lim.alt_m, m.z)
            and _setpoint_motion_ok(m))


def _check_setpoint_global(m: Any) -> bool:
    return (_lat_lon_ok(m.lat_int, m.lon_int) and _within(SETPOINT_LIMITS.alt_m, m.alt)
            and _setpoint_motion_ok(m))


_VALUE_CHECKS: dict[int, Callable[[Any], bool]] = {
    dialect.MAVLINK_MSG_ID_FOLLOW_TARGET: _check_follow_target,
    dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _check_global_position_int,
    dialect.MAVLINK_MSG_ID_FLEET_ESTIMATE: _check_estimate,
    dialect.MAVLINK_MSG_ID_FLEET_VERDICT: _check_verdict,
    dialect.MAVLINK_MSG_ID_FLEET_TRUTH: _check_truth,
    dialect.MAVLINK_MSG_ID_FLEET_FAULT_COMMAND: _check_fault_command,
    dialect.MAVLINK_MSG_ID_FLEET_RELAY: lambda m: _check_relay(m),
    dialect.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: _check_setpoint_local,
    dialect.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: _check_setpoint_global,
}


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
            self._decoders[_ESTIMATE_ID] = _light_estimate
            self._decoders[_RELAY_ID] = _light_relay
        for msgid in light_ids:  # KeyError: not a message of the dialect without char fields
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
                payload = _ESTIMATE_WIRE.pack(s_to_usec(est.t_s), *est.values, est.uav,
                                              est.stage, 4, int(flags) | _INFORMATION_FORM)
            else:
                n, x, cov = _wire_arrays(est)  # ValueError for a dimension the wire lacks
                payload = _ESTIMATE_WIRE.pack(
                    s_to_usec(est.t_s), *x, *cov, est.uav, est.stage, n,
                    int(flags) | (_INFORMATION_FORM if est.information else 0))
        except struct.error as exc:
            raise ValueError(f"cannot encode FLEET_ESTIMATE: {exc}") from exc
        tx = self._tx
        buf = framing.frame_payload(_ESTIMATE_LAYOUT, payload, tx.seq, self.system_id,
                                    self.component_id, self._signature(now_s))
        tx.seq = (tx.seq + 1) % 256
        return buf

    def encode_relay(self, msg: RelayMessage, dt_s: float, *, now_s: float | None = None
                     ) -> list[bytes]:
        """The FLEET_RELAY frames of one relay round message, one per part, in order
        (`relay_payloads`; dt_s: the run's step, to write steps as lags)."""
        tx = self._tx
        out = []
        for payload in relay_payloads(msg, dt_s):
            out.append(framing.relay_frame(payload, tx.seq, self.system_id, self.component_id,
                                           self._signature(now_s)))
            tx.seq = (tx.seq + 1) % 256
        return out

    def encode_round(self, msg: Estimate | Contribution | RelayMessage, flags: int, dt_s: float,
                     *, now_s: float | None = None, budget: int = framing.DATAGRAM_BUDGET
                     ) -> list[bytes]:
        """A follower's message as datagrams: one FLEET_ESTIMATE, or a relay message's
        parts batched into datagrams of at most `budget` bytes (one, but for a large fleet)."""
        if isinstance(msg, RelayMessage):
            return batch(self.encode_relay(msg, dt_s, now_s=now_s), budget)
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
            try:
                decoder = self._decoders.get(msgid) if magic == MAGIC_V2 else None
                if decoder is not None:
                    msg = decoder(frame, signed)
                else:  # MAVLink 1, strings: rare here, pymavlink's own decoder
                    msg = self._rx.decode(bytearray(frame))
            except framing.FrameError as exc:
                fail("bad_crc", str(exc))
                in_bad_run = True
                i += 1
                continue
            except dialect.MAVError as exc:
                fail("bad_crc", exc.message)
                in_bad_run = True
                i += 1
                continue
            except Exception as exc:  # network input must never raise
                fail("bad_frame", f"unpack failed: {exc!r}")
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
                msg._signed = True
                msg._link_id = frame[-SIGNATURE_LEN]
        if self.allowed_systems is not None and src_system not in self.allowed_systems:
            return "foreign_system"
        check = _VALUE_CHECKS.get(msgid)
        if check is not None and not check(msg):
            return "bad_value"
        return None

    def _check_signature(
        self, frame: bytes, src_system: int, src_component: int, now_s: float | None
    ) -> str | None:
        assert self._key is not None
        link_id = frame[-SIGNATURE_LEN]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        expected = hashlib.sha256(self._key + bytes(frame[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(frame[-6:])):
            return "bad_signature"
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
        assert counter in _COUNTER_NAMES
        value = getattr(self.counters, counter) + 1
        setattr(self.counters, counter, value)
        if value & (value - 1) == 0:  # 1st, 2nd, 4th, 8th, ... occurrence
            logger.warning("dropped input (%s #%d): %s", counter, value, detail)


class Packed:
    """A message of the dialect (no array or char field) given by its generated class and
    constructor arguments, in the constructor's order, for `Codec.encode` to pack straight
    into the frame that message object would give (same bytes): for a message sent every
    step (a companion's setpoint), without building and framing pymavlink's object."""

    __slots__ = ("layout", "args")

    def __init__(self, cls: Any, *args: Any):
        self.layout = framing.LAYOUTS[cls.id]
        self.args = args

    def get_type(self) -> str:
        return str(self.layout.cls.msgname)

    def message(self) -> Message:
        """The pymavlink message object these arguments make."""
        return self.layout.cls(*self.args)


# --- conversions: helpers ---


def _uint(name: str, value: int, bits: int) -> int:
    if not isinstance(value, int | np.integer) or not 0 <= value < (1 << bits):
        raise ValueError(f"{name} must be an integer 0..{(1 << bits) - 1}, got {value!r}")
    return int(value)


def _f32(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or abs(value) > FLT_MAX:
        raise ValueError(f"{name} must be finite and fit a float32, got {value!r}")
    return value


def _deg_e7(name: str, deg: float, limit: float) -> int:
    if not math.isfinite(deg) or abs(deg) > limit:
        raise ValueError(f"{name} must be within ±{limit} degrees, got {deg!r}")
    return round(deg * 1e7)


_UPPER_LEN = {n: n * (n + 1) // 2 for n in (2, 4)}
"""The state sizes FLEET_ESTIMATE carries, and how many entries their covariance's upper
triangle has (row by row, `core.types.upper_triangle`, as a Contribution packs it)."""
_UPPER_INDEX = {n: upper_triangle(n) for n in _UPPER_LEN}
_SYMMETRIC_INDEX = {n: symmetric_index(n) for n in _UPPER_LEN}
_ZEROS = {k: [0.0] * k for k in range(11)}
_INFORMATION_FORM = int(EstimateFlags.INFORMATION_FORM)
_ESTIMATE_LAYOUT = framing.LAYOUTS[dialect.MAVLINK_MSG_ID_FLEET_ESTIMATE]
_ESTIMATE_WIRE = _ESTIMATE_LAYOUT.wire
assert dialect.MAVLink_fleet_estimate_message.ordered_fieldnames == [
    "time_usec", "x", "cov", "uav_id", "stage", "dim", "flags"]  # the order encode_estimate packs


# --- FLEET_ESTIMATE ---


def _slot_setters(cls: type) -> tuple[Any, ...]:
    """A frozen slots dataclass's own slot setters, in field order."""
    return tuple(getattr(cls, f.name).__set__ for f in fields(cls))


_ESTIMATE_SETTERS = _slot_setters(Estimate)
_CONTRIBUTION_SETTERS = _slot_setters(Contribution)


def _trusted(cls: type[_T], setters: tuple[Any, ...], *values: Any) -> _T:
    """What the frozen dataclass's __init__ does, without its __post_init__ checks: only
    for values this codec's value checks have passed (`decoded=True`), never exported."""
    obj = object.__new__(cls)
    for set_field, value in zip(setters, values, strict=True):
        set_field(obj, value)
    return obj


def _trusted_contribution(uav: int, t_s: float, stage: int, dim: int,
                          values: tuple[float, ...]) -> Contribution:
    """`_trusted(Contribution, ...)` written out: a companion reads six a step."""
    obj = object.__new__(Contribution)
    s_uav, s_t, s_stage, s_dim, s_values = _CONTRIBUTION_SETTERS
    s_uav(obj, uav)
    s_t(obj, t_s)
    s_stage(obj, stage)
    s_dim(obj, dim)
    s_values(obj, values)
    return obj


def _wire_arrays(est: Estimate | Contribution) -> tuple[int, list[float], list[float]]:
    """(dim, x padded to 4, P's upper triangle padded to 10) as FLEET_ESTIMATE carries them."""
    n = est.dim if isinstance(est, Contribution) else est.x.shape[0]
    if n not in _UPPER_LEN:
        raise ValueError(f"FLEET_ESTIMATE carries states of dimension 2 or 4, got {n}")
    if isinstance(est, Contribution):
        x, cov = list(est.values[:n]), list(est.values[n:])
    else:
        x, cov = est.x.tolist(), est.P[_UPPER_INDEX[n]].tolist()
    return n, x + _ZEROS[4 - n], cov + _ZEROS[10 - len(cov)]


def estimate_to_msg(est: Estimate | Contribution,
                    flags: EstimateFlags | int = EstimateFlags.NONE) -> Message:
    """FLEET_ESTIMATE from an Estimate or a Contribution (dim 2 or 4). P's upper triangle
    is sent, exactly; information form carries the INFORMATION_FORM flag."""
    n, x, cov = _wire_arrays(est)
    flags = int(flags) | (_INFORMATION_FORM if est.information else 0)
    return dialect.MAVLink_fleet_estimate_message(
        s_to_usec(est.t_s),
        _uint("uav", est.uav, 8),
        _uint("stage", est.stage, 8),
        n,
        _uint("flags", flags, 8),
        x,
        cov,
    )


def estimate_from_msg(msg: Any, *, decoded: bool = False) -> Estimate:
    """Estimate from a FLEET_ESTIMATE; P is rebuilt symmetric from its upper triangle.

    `decoded=True`: `msg` came out of `Codec.decode`, whose value checks it passed
    (dim 2 or 4, finite x and cov), so the Estimate is not checked again.
    """
    n = msg.dim
    if n not in _UPPER_LEN:
        raise ValueError(f"FLEET_ESTIMATE.dim must be 2 or 4, got {n}")
    values = np.array(msg.x[:n] + msg.cov[: _UPPER_LEN[n]], dtype=np.float64)
    x: FloatArray = values[:n]
    P: FloatArray = values[n:][_SYMMETRIC_INDEX[n]]
    args = (int(msg.uav_id), usec_to_s(msg.time_usec), int(msg.stage), x, P,
            bool(msg.flags & _INFORMATION_FORM))
    return _trusted(Estimate, _ESTIMATE_SETTERS, *args) if decoded else Estimate(*args)


def message_from_msg(msg: Any, *, decoded: bool = False) -> Estimate | Contribution:
    """What a FLEET_ESTIMATE says to a follower: a consensus round in information form as
    the Contribution it is (its values as they came, no arrays), anything else as
    `estimate_from_msg` reads it. `decoded`: as there (the codec checked the values)."""
    n = msg.dim
    if msg.flags & _INFORMATION_FORM and msg.stage != FINAL_STAGE and n in _UPPER_LEN:
        values = (*msg.x[:n], *msg.cov[: _UPPER_LEN[n]])
        args = (int(msg.uav_id), usec_to_s(msg.time_usec), int(msg.stage), n, values)
        if decoded:
            return _trusted_contribution(*args)
        return Contribution(*args)
    return estimate_from_msg(msg, decoded=decoded)


class LightFrame:
    """A received message without pymavlink's object (`Codec(light_ids=...)`): its fields
    under their MAVLink names (arrays as tuples), its frame, and the `MAVLink_message`
    methods its readers call, as `EstimateFrame` has for FLEET_ESTIMATE. One subclass per
    message id (`light_decoder`); for the messages a companion reads every step."""

    __slots__ = ("_frame", "_signed", "_link_id")
    _frame: bytes
    _signed: bool
    _link_id: int | None
    msgname: str = ""
    msgid: int = -1

    def get_type(self) -> str:
        return self.msgname

    def get_msgId(self) -> int:  # noqa: N802 - pymavlink's name
        return self.msgid

    def get_srcSystem(self) -> int:  # noqa: N802
        return self._frame[5]

    def get_srcComponent(self) -> int:  # noqa: N802
        return self._frame[6]

    def get_seq(self) -> int:
        return self._frame[4]

    def get_signed(self) -> bool:
        return self._signed

    def get_msgbuf(self) -> bytes:
        return self._frame

    def __repr__(self) -> str:
        return f"Light({self.msgname} from {self._frame[5]}/{self._frame[6]})"


class EstimateFrame(LightFrame):
    """A received FLEET_ESTIMATE without pymavlink's message object (`light_estimates`).

    The fleet's most frequent packet, decoded to what its readers use: the
    message's fields under their MAVLink names (`x` and `cov` as tuples), its
    sender and the frame itself, to record and forward. It answers the
    `MAVLink_message` methods those readers call, so `estimate_from_msg` and a
    loop dispatching on `get_type()` take it as they take the message.
    """

    __slots__ = ("time_usec", "x", "cov", "uav_id", "stage", "dim", "flags")
    msgname, msgid = "FLEET_ESTIMATE", dialect.MAVLINK_MSG_ID_FLEET_ESTIMATE

    def __init__(self, items: tuple[Any, ...], frame: bytes):
        self.time_usec = items[0]
        self.x = items[1:5]
        self.cov = items[5:15]
        self.uav_id, self.stage, self.dim, self.flags = items[15:]
        self._frame = frame
        self._signed = False
        self._link_id = None

    def __repr__(self) -> str:
        return (f"EstimateFrame(uav_id={self.uav_id}, time_usec={self.time_usec}, "
                f"stage={self.stage}, dim={self.dim}, flags={self.flags})")


class Decoded(Protocol):
    """What `Codec.decode` and `Codec.feed` return: pymavlink's message object, or, for a
    FLEET_ESTIMATE when the codec was made with `light_estimates`, an `EstimateFrame`.
    Both answer these `MAVLink_message` methods and carry the message's fields under
    their MAVLink names (typed by the dialect, not here: hence `__getattr__`)."""

    def get_type(self) -> str: ...
    def get_msgId(self) -> int: ...  # noqa: N802 - pymavlink's names
    def get_srcSystem(self) -> int: ...  # noqa: N802
    def get_srcComponent(self) -> int: ...  # noqa: N802
    def get_seq(self) -> int: ...
    def get_signed(self) -> bool: ...
    def get_msgbuf(self) -> bytes | bytearray: ...
    def __getattr__(self, name: str) -> Any: ...


def _light_estimate(frame: bytes, signed: bool) -> EstimateFrame:
    return EstimateFrame(_ESTIMATE_LAYOUT.unpack(frame, signed), frame)


def light_decoder(msgid: int) -> Callable[[bytes, bool], LightFrame]:
    """`decode(frame, signed)`: the `LightFrame` of one whole MAVLink 2 frame of `msgid`
    (FrameError if its length or CRC is wrong), with the values pymavlink's message has."""
    layout = framing.LAYOUTS[msgid]
    names = layout.names
    cls = type(f"Light_{layout.cls.msgname}", (LightFrame,),
               {"__slots__": names, "msgname": layout.cls.msgname, "msgid": msgid})
    sets = "\n".join(f"    m.{name} = items[{start}]" if n == 1
                     else f"    m.{name} = items[{start}:{start + n}]"
                     for name, (start, n) in zip(names, layout.arrange, strict=True))
    source = f"""
def decode(frame, signed):
    items = unpack(frame, signed)
    m = new(cls)
{sets}
    m._frame = frame
    m._signed = False
    m._link_id = None
    return m
"""
    env: dict[str, Any] = {"unpack": layout.unpack, "new": object.__new__, "cls": cls}
    exec(source, env)  # noqa: S102 - our own text, from the generated tables
    return env["decode"]  # type: ignore[no-any-return]


TICK_MESSAGES = frozenset({dialect.MAVLINK_MSG_ID_FOLLOW_TARGET,
                           dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED})
"""What reaches a lockstep companion every step besides estimates: its observation and
its autopilot's clock tick (`Codec(light_ids=TICK_MESSAGES)`)."""


_ESTIMATE_ID = dialect.MAVLINK_MSG_ID_FLEET_ESTIMATE
_DECODERS = {msgid: layout.message for msgid, layout in framing.LAYOUTS.items()}


# --- FLEET_RELAY ---

def batch(frames: Sequence[bytes], budget: int = framing.DATAGRAM_BUDGET) -> list[bytes]:
    """Frames joined into datagrams of at most `budget` bytes (a frame is never cut)."""
    out: list[bytes] = []
    chunk: list[bytes] = []
    size = 0
    for raw in frames:
        if size + len(raw) > budget and chunk:
            out.append(b"".join(chunk))
            chunk, size = [], 0
        chunk.append(raw)
        size += len(raw)
    if chunk:
        out.append(b"".join(chunk))
    return out


def relay_payloads(msg: RelayMessage, dt_s: float) -> list[bytes]:
    """A relay round message's parts (`framing.relay_payloads`): steps as lags from the
    message's step (known older than 254 steps, or none: `RELAY_NO_STEP`), sources as
    uint8, z and variances as float32 (to 2^-24 relative: 60 µm at 1 km, far inside the
    degE7 of the observation's own FOLLOW_TARGET). ValueError for what does not fit."""
    k = relay_step_index(msg.t_s, dt_s)
    none = framing.RELAY_NO_STEP
    if msg.known and max(msg.known) > k:
        raise ValueError(f"relay: known {max(msg.known)} is after the message's step {k}")
    lags = [none if s < 0 or k - s >= none else k - s for s in msg.known]
    records = [(k - step, src, *v) for (src, step), v in msg.obs]
    if records:
        steps = [r[0] for r in records]
        if min(steps) < 0 or max(steps) >= none:
            raise ValueError(f"relay: an observation is not within 254 steps before the "
                             f"message's step {k}")
        # any NaN or infinity makes the sum non-finite (and a sum that overflows does not
        # fit float32 either)
        if not math.isfinite(sum(itertools.chain.from_iterable(v for _, v in msg.obs))):
            raise ValueError("relay: an observation is not finite")
    try:
        return framing.relay_payloads(s_to_usec(msg.t_s), _uint("uav", msg.uav, 8),
                                      _uint("stage", msg.stage, 8), bytes(lags), records)
    except (struct.error, OverflowError) as exc:  # a source > 255, a value beyond float32
        raise ValueError(f"cannot encode FLEET_RELAY: {exc}") from exc


class RelayFrame(LightFrame):
    """A received FLEET_RELAY part (the codec's light form): its header fields under their
    MAVLink names, its data bytes and the frame (to record and forward)."""

    __slots__ = ("time_usec", "part", "parts", "uav_id", "stage", "n_known", "n_obs",
                 "data", "_records")
    msgname, msgid = "FLEET_RELAY", dialect.MAVLINK_MSG_ID_FLEET_RELAY

    def __init__(self, head: tuple[int, ...], data: bytes, frame: bytes):
        (self.time_usec, self.part, self.parts, self.uav_id, self.stage, self.n_known,
         self.n_obs) = head
        self.data = data
        self._frame = frame
        self._signed = False
        self._link_id = None
        self._records: tuple[bytes, list[tuple[int, int, float, float, float, float]]] | None
        self._records = None

    def records(self) -> tuple[bytes, list[tuple[int, int, float, float, float, float]]]:
        """(known lags, observation records) of this part (ValueError if they overrun)."""
        if self._records is None:
            self._records = framing.relay_records(self.data, self.n_known, self.n_obs)
        return self._records

    def __repr__(self) -> str:
        return (f"RelayFrame(uav_id={self.uav_id}, time_usec={self.time_usec}, "
                f"stage={self.stage}, part={self.part}/{self.parts})")


def _light_relay(frame: bytes, signed: bool) -> RelayFrame:
    head, data = framing.relay_unpack(frame, signed)
    return RelayFrame(head, data, frame)


def _check_relay(m: Any) -> bool:
    """A part whose counts are coherent (they fit its data, known lags in part 0 only).
    Its numbers are checked when its message is whole (`relay_from_parts`), by the
    follower that fuses it: the hub, which only forwards parts, does not read them."""
    return (m.part < m.parts and m.stage != FINAL_STAGE and (m.part == 0 or m.n_known == 0)
            and m.n_known + m.n_obs * framing.RELAY_RECORD.size <= framing.RELAY_DATA_LEN)


class RelayAssembler:
    """Parts of relay round messages in, whole messages out: pure, one per receiver.

    A message is (sender, time_usec, stage); its parts may come in any order, in any
    datagrams. `add` gives the parts' items in order once the last one is in. Only the
    sender's newest step is kept open: a part of an older step, a duplicate or a part
    count that disagrees with the message's is counted in `counters` and dropped, and a
    message still missing parts when its sender moves on to a newer step is counted
    `relay_incomplete` (it is lost, as the link emulator loses a whole message)."""

    def __init__(self, counters: Counter[str] | None = None):
        self.counters: Counter[str] = counters if counters is not None else Counter()
        self._newest: dict[int, int] = {}
        self._open: dict[tuple[int, int, int], tuple[int, dict[int, Any]]] = {}

    def add(self, src: int, time_usec: int, stage: int, part: int, parts: int, item: Any
            ) -> list[Any] | None:
        newest = self._newest.get(src)
        if newest is not None and time_usec < newest:
            self.counters["relay_stale_part"] += 1
            return None
        if newest is None or time_usec > newest:
            self._newest[src] = time_usec
            for key in [k for k in self._open if k[0] == src]:
                del self._open[key]
                self.counters["relay_incomplete"] += 1
        if parts == 1:
            if part == 0:
                return [item]
            self.counters["relay_malformed"] += 1
            return None
        key = (src, time_usec, stage)
        entry = self._open.get(key)
        if entry is None:
            entry = self._open[key] = (parts, {})
        if entry[0] != parts or part >= parts:
            del self._open[key]
            self.counters["relay_malformed"] += 1
            return None
        got = entry[1]
        if part in got:
            self.counters["relay_duplicate_part"] += 1
            return None
        got[part] = item
        if len(got) < parts:
            return None
        del self._open[key]
        return [got[i] for i in range(parts)]


def relay_from_parts(parts: Sequence[Any], n: int, dt_s: float) -> RelayMessage:
    """The relay round message of its whole set of parts (`RelayAssembler`), in a fleet of
    `n`: ValueError if they disagree, or name a follower or a step the fleet has not."""
    head = parts[0]
    t_s = usec_to_s(head.time_usec)
    k = relay_step_index(t_s, dt_s)
    lags, _ = _records_of(head)
    if len(lags) != n:
        raise ValueError(f"relay: {len(lags)} known lags in a fleet of {n}")
    none = framing.RELAY_NO_STEP
    known = tuple(-1 if lag == none else k - lag for lag in lags)
    if min(known, default=0) < -1:
        raise ValueError("relay: a known lag reaches before the run's first step")
    records = []
    for p in parts:
        if (p.uav_id, p.time_usec, p.stage) != (head.uav_id, head.time_usec, head.stage):
            raise ValueError("relay: parts of different messages")
        records += _records_of(p)[1]
    for lag, src, _ze, _zn, ve, vn in records:
        if not (1 <= src <= n and lag <= k and ve > 0 and vn > 0):  # (NaN fails too)
            raise ValueError(f"relay: observation of follower {src}, step {k - lag}, "
                             f"variances {ve}, {vn}")
    if records and not _finite(*(x for r in records for x in r[2:])):
        raise ValueError("relay: an observation is not finite")
    obs = tuple(((r[1], k - r[0]), r[2:]) for r in records)
    return RelayMessage(int(head.uav_id), t_s, int(head.stage), known, obs)


def _records_of(p: Any) -> tuple[bytes, list[tuple[int, int, float, float, float, float]]]:
    if isinstance(p, RelayFrame):
        return p.records()
    return framing.relay_records(bytes(p.data), p.n_known, p.n_obs)


_RELAY_ID = dialect.MAVLINK_MSG_ID_FLEET_RELAY


def estimate_flags(msg: Any) -> EstimateFlags:
    """The flags of a FLEET_ESTIMATE (unknown bits kept)."""
    return EstimateFlags(int(msg.flags))


# --- FLEET_VERDICT ---


def verdict_to_msg(v: Verdict) -> Message:
    """FLEET_VERDICT from a Verdict. The statistic travels as float32 (±inf clipped)."""
    stat = float(v.statistic)
    if math.isnan(stat):
        raise ValueError("Verdict.statistic is NaN")
    stat = max(-FLT_MAX, min(FLT_MAX, stat))
    return dialect.MAVLink_fleet_verdict_message(
        s_to_usec(v.t_s),
        _uint("reporter", v.reporter, 8),
        int(FaultKind(v.kind)),
        int(VerdictState(v.state)),
        _uint("subject", v.subject, 8),
        _uint("peer", v.peer, 8),
        stat,
    )


def verdict_from_msg(msg: Any) -> Verdict:
    return Verdict(
        t_s=usec_to_s(msg.time_usec),
        reporter=int(msg.reporter),
        kind=FaultKind(msg.kind),
        state=VerdictState(msg.state),
        subject=int(msg.subject),
        peer=int(msg.peer),
        statistic=float(msg.statistic),
    )


# --- FOLLOW_TARGET and GLOBAL_POSITION_INT (standard messages) ---


def follow_target_msg(
    t_s: float,
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
    var_m2: tuple[float, float],
    *,
    var_up_m2: float | None = None,
    vel_ned_mps: tuple[float, float, float] | None = None,
) -> Message:
    """A standard FOLLOW_TARGET carrying one target-position observation.

    - `timestamp` = t_s in milliseconds (simulation clock).
    - `est_capabilities`: bit 0 (POS) set; bit 1 (VEL) when `vel_ned_mps` is given.
    - `position_cov`: common.xml only says "eph epv". We fill it with the per-axis
      position variances in m², in NED order like the message's `vel` (as ArduPilot
      and PX4 read `vel`): [var_north, var_east, var_down]. `var_m2` is
      (east, north), as in Observation; `var_up_m2` defaults to the larger
      horizontal variance.
    - attitude_q (1, 0, 0, 0), rates and acc 0: unknown, as the spec asks.
    """
    var_e, var_n = (_f32("var_m2", v) for v in var_m2)
    if var_e <= 0 or var_n <= 0:
        raise ValueError(f"var_m2 must be positive, got {var_m2}")
    var_d = max(var_e, var_n) if var_up_m2 is None else _f32("var_up_m2", var_up_m2)
    caps = FOLLOW_TARGET_CAP_POS
    vel = [0.0, 0.0, 0.0]
    if vel_ned_mps is not None:
        caps |= FOLLOW_TARGET_CAP_VEL
        vel = [_f32("vel_ned_mps", v) for v in vel_ned_mps]
    return dialect.MAVLink_follow_target_message(
        _s_to_ms(t_s),
        caps,
        _deg_e7("lat_deg", lat_deg, 90.0),
        _deg_e7("lon_deg", lon_deg, 180.0),
        _f32("alt_m", alt_m),
        vel,
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0],
        [var_n, var_e, var_d],
        0,
    )


def observation_from_follow_target(
    msg: Any, home: Home, *, default_var_m2: tuple[float, float] | None = None
) -> Observation:
    """Observation (local ENU around `home`) from a FOLLOW_TARGET.

    Position to ~0.6 cm per axis (degE7), time to 1 ms. The variance is read as
    `follow_target_msg` writes it (position_cov = [var_north, var_east, var_down]);
    if the sender left it non-positive (unknown), `default_var_m2` (east, north)
    is used, else ValueError. ValueError also if the POS capability bit is clear.
    """
    if not msg.est_capabilities & FOLLOW_TARGET_CAP_POS:
        raise ValueError("FOLLOW_TARGET without the position capability bit")
    east, north, _ = home.to_enu(msg.lat / 1e7, msg.lon / 1e7, float(msg.alt))
    _near_home(east, north)
    var = (float(msg.position_cov[1]), float(msg.position_cov[0]))
    if not (var[0] > 0 and var[1] > 0):
        if default_var_m2 is None:
            raise ValueError(f"FOLLOW_TARGET position_cov {list(msg.position_cov)} not positive")
        var = default_var_m2
    return Observation(t_s=msg.timestamp / 1000, z_m=(east, north), var_m2=var)


def global_position_int_msg(
    t_s: float,
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
    *,
    relative_alt_m: float = 0.0,
    vel_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0),
    hdg_deg: float | None = None,
) -> Message:
    """A standard GLOBAL_POSITION_INT (time_boot_ms = t_s in ms; alt in mm; vel in cm/s).

    `hdg_deg` None sends UINT16_MAX (unknown). Velocities are clipped to int16.
    """
    vel_cm = [max(-32768, min(32767, round(_f32("vel_ned_mps", v) * 100))) for v in vel_ned_mps]
    hdg = 65535 if hdg_deg is None else round(_f32("hdg_deg", hdg_deg) % 360.0 * 100) % 36000
    return dialect.MAVLink_global_position_int_message(
        _s_to_ms(t_s) & 0xFFFFFFFF,
        _deg_e7("lat_deg", lat_deg, 90.0),
        _deg_e7("lon_deg", lon_deg, 180.0),
        round(_f32("alt_m", alt_m) * 1000),
        round(_f32("relative_alt_m", relative_alt_m) * 1000),
        vel_cm[0],
        vel_cm[1],
        vel_cm[2],
        hdg,
    )


def observation_from_global_position_int(
    msg: Any, home: Home, var_m2: tuple[float, float]
) -> Observation:
    """Observation from a GLOBAL_POSITION_INT (which has no covariance: `var_m2` given)."""
    east, north, _ = home.to_enu(msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000)
    _near_home(east, north)
    return Observation(t_s=msg.time_boot_ms / 1000, z_m=(east, north), var_m2=var_m2)


_POSITION = LIMITS["position_m"]


def _near_home(east: float, north: float) -> None:
    """ValueError unless an observed position lies in `limits`' position row around home
    (beyond it the local ENU frame, and every follower's estimate, mean nothing)."""
    if not (_POSITION.contains(east) and _POSITION.contains(north)):
        raise ValueError(f"observation ({east:.0f}, {north:.0f}) m from home is outside "
                         f"{_POSITION.describe()}")


# --- FLEET_TRUTH ---


@dataclass(frozen=True, slots=True)
class TargetTruth:
    """The target's true state at `t_s`: local ENU (east, north, v_east, v_north)."""

    t_s: float
    x: tuple[float, float, float, float]
    home: Home

    def __post_init__(self) -> None:
        if len(self.x) != 4 or not _finite(self.t_s, *self.x):
            raise ValueError(f"TargetTruth needs finite t_s and 4 finite states, got {self.x}")


def truth_msg(t_s: float, x: Sequence[float], home: Home) -> Message:
    """FLEET_TRUTH. x: (east, north, v_east, v_north); a 2-vector is padded with zero velocity."""
    xs = [float(v) for v in x]
    if len(xs) == 2:
        xs += [0.0, 0.0]
    if len(xs) != 4 or not _finite(*xs):
        raise ValueError(f"truth state must be 2 or 4 finite values, got {x}")
    return dialect.MAVLink_fleet_truth_message(
        s_to_usec(t_s),
        xs,
        _deg_e7("home.lat_deg", home.lat_deg, 90.0),
        _deg_e7("home.lon_deg", home.lon_deg, 180.0),
        _f32("home.alt_m", home.alt_m),
    )


def truth_from_msg(msg: Any) -> TargetTruth:
    """TargetTruth from FLEET_TRUTH (home point quantised to degE7 and float32 altitude)."""
    home = Home(msg.home_lat / 1e7, msg.home_lon / 1e7, float(msg.home_alt))
    x0, x1, x2, x3 = (float(v) for v in msg.x)
    return TargetTruth(t_s=usec_to_s(msg.time_usec), x=(x0, x1, x2, x3), home=home)


# --- the simulator's records: fault labels, drops, counters, fault commands ---


def fault_label_msg(
    t_s: float,
    fault_index: int,
    kind: FaultKind,
    state: FaultLabelState,
    uav: int,
    *,
    peer: int = 0,
    source: FaultSource = FaultSource.SCHEDULED,
    magnitude: float = 0.0,
    detail: str = "",
) -> Message:
    """FLEET_FAULT_LABEL. `detail` is ASCII, at most 24 characters."""
    raw = detail.encode("ascii")
    if len(raw) > 24:
        raise ValueError(f"detail is at most 24 ASCII characters, got {detail!r}")
    return dialect.MAVLink_fleet_fault_label_message(
        s_to_usec(t_s),
        _uint("fault_index", fault_index, 16),
        int(FaultKind(kind)),
        int(FaultLabelState(state)),
        _uint("uav", uav, 8),
        _uint("peer", peer, 8),
        int(FaultSource(source)),
        _f32("magnitude", magnitude),
        raw,
    )


def drop_msg(t_s: float, src: int, dst: int, msgid: int, reason: DropReason,
             stage: int = 0) -> Message:
    """FLEET_DROP: the link emulator dropped message `msgid` (of `stage`) from `src` to `dst`."""
    return dialect.MAVLink_fleet_drop_message(
        s_to_usec(t_s),
        _uint("src", src, 8),
        _uint("dst", dst, 8),
        _uint("msgid", msgid, 24),
        int(DropReason(reason)),
        _uint("stage", stage, 8),
    )


def sync_msg(t_s: float, stage: int) -> Message:
    """FLEET_SYNC: (lockstep simulation) every message of `stage` at step `t_s` is routed."""
    return dialect.MAVLink_fleet_sync_message(s_to_usec(t_s), _uint("stage", stage, 8))


def scenario_digest_msg(uav: int, digest: bytes) -> Message:
    """TUNNEL to follower `uav`'s companion: the digest of the scenario the fleet flies."""
    if len(digest) != 32:
        raise ValueError(f"a scenario digest is 32 bytes, got {len(digest)}")
    return dialect.MAVLink_tunnel_message(
        _uint("uav", uav, 8), ids.COMPANION_COMPONENT, ids.SCENARIO_DIGEST_TUNNEL_TYPE, 32,
        list(digest) + [0] * 96)


def scenario_digest_of(msg: Any) -> bytes | None:
    """The digest a TUNNEL carries, None if it is no scenario digest."""
    if msg.payload_type != ids.SCENARIO_DIGEST_TUNNEL_TYPE or msg.payload_length != 32:
        return None
    return bytes(msg.payload[:32])


class LinksFlags(enum.IntFlag):
    NONE = 0
    LOCKSTEP = 1


def links_msg(t_s: float, uav_id: int, degrees: Mapping[int, int],
              flags: LinksFlags = LinksFlags.NONE) -> Message:
    """FLEET_LINKS: follower `uav_id`'s links in force at step `t_s`, each neighbour in force
    with its own degree (`degrees`: neighbour -> degree, in the order to carry); `flags`:
    LOCKSTEP when the hub keeps a lockstep barrier."""
    if len(degrees) > LINKS_MAX:
        raise ValueError(f"FLEET_LINKS carries at most {LINKS_MAX} neighbours, got "
                         f"{len(degrees)}")
    pad = [0] * (LINKS_MAX - len(degrees))
    nbs = [_uint("neighbour", j, 8) for j in degrees] + pad
    degs = [_uint("degree", d, 8) for d in degrees.values()] + pad
    return dialect.MAVLink_fleet_links_message(s_to_usec(t_s), _uint("uav_id", uav_id, 8),
                                               int(flags), len(degrees), nbs, degs)


def links_from_msg(msg: Any) -> tuple[float, int, dict[int, int]]:
    """A FLEET_LINKS as (step time, follower, {neighbour: degree}) (its flags: `msg.flags`);
    ValueError if malformed (a count beyond the arrays, a neighbour 0 or listed twice, or
    one of degree 0)."""
    count = int(msg.count)
    if count > LINKS_MAX:
        raise ValueError(f"FLEET_LINKS count {count} > {LINKS_MAX}")
    nbs, degs = list(msg.neighbours[:count]), list(msg.degrees[:count])
    if 0 in nbs or 0 in degs or len(set(nbs)) != count:
        raise ValueError(f"FLEET_LINKS neighbours {nbs} / degrees {degs}: malformed")
    return usec_to_s(msg.time_usec), int(msg.uav_id), dict(zip(nbs, degs, strict=True))


def counters_msg(
    t_s: float,
    uav_id: int,
    *,
    received: int,
    dropped: int,
    rejected: int,
    bad_crc: int,
    unknown: int,
    published: int,
) -> Message:
    """FLEET_COUNTERS (each counter wraps at 2**32)."""
    m = 0xFFFFFFFF
    return dialect.MAVLink_fleet_counters_message(
        s_to_usec(t_s),
        _uint("uav_id", uav_id, 8),
        received & m,
        dropped & m,
        rejected & m,
        bad_crc & m,
        unknown & m,
        published & m,
    )


def fault_command_msg(
    t_s: float,
    action: FaultAction,
    kind: FaultKind,
    uav: int,
    *,
    peer: int = 0,
    value_x: float = 0.0,
    value_y: float = 0.0,
) -> Message:
    """FLEET_FAULT_COMMAND: a live fault command to the simulator."""
    return dialect.MAVLink_fleet_fault_command_message(
        s_to_usec(t_s),
        int(FaultAction(action)),
        int(FaultKind(kind)),
        _uint("uav", uav, 8),
        _uint("peer", peer, 8),
        _f32("value_x", value_x),
        _f32("value_y", value_y),
    )
