"""FLEET_ESTIMATE_PACKED: an estimate message in a number encoding other than doubles
(`fusion.encoding`, `fleettrack.core.encoding`), to and from the wire.

A new dialect message rather than FLEET_ESTIMATE's double arrays reused: MAVLink 2
trims only a payload's zero tail, so a float32 or float16 value in a double field saves
nothing; one message with an `encoding` byte and a packed `data` array (standard
uint8_t[56]) holds every encoding, and its zero tail is trimmed as FLEET_ESTIMATE's is.
`encode_round` sends a follower's message in its encoding. The rounding is the core's
(`core.encoding.round_vector`, `round_matrix`), so a live receiver decodes exactly what
the Monte Carlo engine's receivers read, and inflates it the same way
(`core.encoding.received`).
"""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING, Any

import numpy as np

from fleettrack.core import encoding as enc
from fleettrack.core.encoding import Encoding
from fleettrack.core.types import Contribution, Estimate
from fleettrack.mavlink import framing
from fleettrack.mavlink.enums import EstimateFlags
from fleettrack.mavlink.generated import fleettrack as dialect
from fleettrack.mavlink.values import s_to_usec, uint, usec_to_s

if TYPE_CHECKING:  # the codec's relay wire sizes its frames here (`wiresize`)
    from fleettrack.mavlink.codec import Codec

MSG_FLEET_ESTIMATE_PACKED = dialect.MAVLINK_MSG_ID_FLEET_ESTIMATE_PACKED
WIRE_CODES: dict[Encoding, int] = {"float32": 1, "float16": 2, "quantized": 3}
"""FLEET_ESTIMATE_PACKED.encoding of each packed encoding (float64 is FLEET_ESTIMATE)."""
_BY_CODE = {v: k for k, v in WIRE_CODES.items()}
DATA_LEN = 56
_INFORMATION_FORM = int(EstimateFlags.INFORMATION_FORM)


def _format(encoding: Encoding, n: int) -> struct.Struct:
    m = n * (n + 1) // 2
    if encoding == "float32":
        return struct.Struct(f"<{n + m}f")
    if encoding == "float16":
        return struct.Struct(f"<bb{n + m}e")
    return struct.Struct(f"<b{n}i{m}h")


def data_len(encoding: Encoding, dim: int) -> int:
    """Bytes of data a message of a state of `dim` fills in `encoding`."""
    return _format(encoding, dim).size


def _exponent(scale: np.ndarray | float) -> int:
    _, e = np.frexp(float(np.asarray(scale).ravel()[0]))
    e = int(e) - 1  # scale = 2^(e)
    if not -128 <= e <= 127:
        raise ValueError(f"fusion.encoding: an estimate's block exponent {e} is beyond int8")
    return e


def pack(message: Estimate | Contribution, encoding: Encoding, flags: int = 0) -> Any:
    """FLEET_ESTIMATE_PACKED of `message` rounded to `encoding` (not "float64")."""
    n, info, x, upper = enc.sent(message)
    xr, _ = enc.round_vector(x, encoding, (0,))
    mr, _ = enc.round_matrix(upper, encoding, (0,))
    fmt = _format(encoding, n)
    if encoding == "float32":
        data = fmt.pack(*xr.tolist(), *mr.tolist())
    elif encoding == "float16":
        sx, sm = enc.block_scale(x, (0,)), enc.block_scale(upper, (0,))
        data = fmt.pack(_exponent(sx), _exponent(sm), *(xr / sx).tolist(), *(mr / sm).tolist())
    else:
        sm = enc.block_scale(upper, (0,))
        data = fmt.pack(_exponent(sm), *np.round(xr / enc.QUANTUM_X).astype(int).tolist(),
                        *np.round(mr / sm).astype(int).tolist())
    flags = int(flags) | (_INFORMATION_FORM if info else 0)
    return dialect.MAVLink_fleet_estimate_packed_message(
        s_to_usec(message.t_s), uint("uav", message.uav, 8), uint("stage", message.stage, 8),
        n, uint("flags", flags, 8), WIRE_CODES[encoding], list(data.ljust(DATA_LEN, b"\0")))


def encode_round(codec: Codec, msg: Any, flags: int, dt_s: float, encoding: Encoding,
                 *, now_s: float | None = None) -> list[bytes]:
    """`codec.encode_round` with an estimate in `encoding` (`fusion.encoding`): other than
    float64, one FLEET_ESTIMATE_PACKED; a relay or lagsum message as the codec sends it."""
    if encoding == "float64" or not isinstance(msg, Estimate | Contribution):
        return codec.encode_round(msg, flags, dt_s, now_s=now_s)
    return [codec.encode(pack(msg, encoding, flags), now_s=now_s)]


def encoding_of(msg: Any) -> Encoding:
    code = int(msg.encoding)
    if code not in _BY_CODE:
        raise ValueError(f"FLEET_ESTIMATE_PACKED.encoding {code} is not one of "
                         f"{', '.join(map(str, _BY_CODE))}")
    return _BY_CODE[code]


def unpack(msg: Any) -> Estimate | Contribution:
    """The message a receiver takes from a FLEET_ESTIMATE_PACKED: rounded values as they
    came, the covariance inflated to cover their rounding (`core.encoding.received`)."""
    encoding = encoding_of(msg)
    n = int(msg.dim)
    if n not in (2, 4):
        raise ValueError(f"FLEET_ESTIMATE_PACKED.dim must be 2 or 4, got {n}")
    fmt = _format(encoding, n)
    raw = bytes(msg.data)[:fmt.size]
    vals = fmt.unpack(raw)
    if encoding == "float32":
        xr, mr = np.array(vals[:n]), np.array(vals[n:])
        sx = sm = 1.0
    elif encoding == "float16":
        sx, sm = 2.0 ** vals[0], 2.0 ** vals[1]
        xr, mr = np.array(vals[2:2 + n]) * sx, np.array(vals[2 + n:]) * sm
    else:
        sx, sm = 1.0, 2.0 ** vals[0]
        xr, mr = np.array(vals[1:1 + n]) * enc.QUANTUM_X, np.array(vals[1 + n:]) * sm
    if not (np.all(np.isfinite(xr)) and np.all(np.isfinite(mr))):
        raise ValueError("FLEET_ESTIMATE_PACKED holds a non-finite value")
    hx = enc.vector_half_steps(xr, encoding, sx)
    hm = enc.matrix_half_steps(mr, encoding, sm)
    info = bool(msg.flags & _INFORMATION_FORM)
    t_s, stage, uav = usec_to_s(msg.time_usec), int(msg.stage), int(msg.uav_id)
    like: Estimate | Contribution
    if info and stage != 255:
        like = Contribution(uav, t_s, stage, n, (0.0,) * (n + len(mr)))
    else:
        like = Estimate(uav, t_s, stage, np.zeros(n), np.eye(n), info)
    return enc.received(like, info, xr, hx, mr, hm, encoding)


def frame_bytes(encoding: Encoding, dim: int, signed: bool = False) -> int:
    """One FLEET_ESTIMATE_PACKED frame's length (its data's zero tail trimmed: a message
    whose last data byte is 0, one in 256, is a byte shorter)."""
    head = 8 + 5  # time_usec, then uav_id, stage, dim, flags, encoding
    return (framing.HEADER_LEN_V2 + framing.CRC_LEN + head + data_len(encoding, dim)
            + (framing.SIGNATURE_LEN if signed else 0))
