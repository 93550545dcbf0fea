"""Received messages without pymavlink's object: the light frames `Codec` gives for the
fleet's hot paths, and `Decoded`, what every decoded message answers.

A light frame holds a message's fields under their MAVLink names (arrays as tuples) and
its frame, and answers the `MAVLink_message` methods its readers call. `EstimateFrame`
(FLEET_ESTIMATE) and `RelayFrame` (FLEET_RELAY) are written here; the others, one class
per message id, are generated (`fleettrack.mavlink.generated.light`).
"""

from __future__ import annotations

from typing import Any, Protocol

from fleettrack.mavlink import framing
from fleettrack.mavlink.generated import fleettrack as dialect

ESTIMATE_LAYOUT = framing.LAYOUTS[dialect.MAVLINK_MSG_ID_FLEET_ESTIMATE]


class LightFrame:
    """A received message without pymavlink's object (`Codec(light_ids=...)`): its fields
    under their MAVLink names (arrays as tuples), its frame, and the `MAVLink_message`
    methods its readers call, as `EstimateFrame` has for FLEET_ESTIMATE. One subclass per
    message id (`codec.light_decoder`); for the messages a companion reads every step."""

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


def mark_signed(msg: Any, frame: bytes) -> None:
    """Record on a decoded message (a light frame, or pymavlink's object as its own decoder
    does) that its signature verified, and the link id it carries."""
    msg._signed = True
    msg._link_id = frame[len(frame) - framing.SIGNATURE_LEN]


def light_estimate(frame: bytes, signed: bool) -> EstimateFrame:
    return EstimateFrame(ESTIMATE_LAYOUT.unpack(frame, signed), frame)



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


def light_relay(frame: bytes, signed: bool) -> RelayFrame:
    head, data = framing.relay_unpack(frame, signed)
    return RelayFrame(head, data, frame)
