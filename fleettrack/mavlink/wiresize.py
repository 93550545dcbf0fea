"""Bytes on the wire of the followers' messages, from the wire layout, without encoding each.

What the Monte Carlo engine's radio needs to know of a message: its MAVLink frames'
length. A FLEET_ESTIMATE (every round message of icf and ci, every final) is one frame
of the full payload, but for its last field, the flags, which MAVLink 2 trims when it is
zero: an icf round's carries the information-form bit (136 bytes), a ci round's none and
a final's only the follower's fault flags (isolated, LOC, CN), mostly none (135 bytes).
In a `fusion.encoding` other than float64 it is one FLEET_ESTIMATE_PACKED instead
(`estimate_bytes`: 81, 62 or 55 bytes for float32, quantized, float16), whatever its flags.
A relay round message is `relay_frames_bytes`: its parts (`framing.relay_payloads`),
each a frame with its payload's zero tail trimmed. tests/test_radio.py holds both to the
codec's frames, tests/test_radio_live.py to a live fleet's.
"""

from __future__ import annotations

import functools

import numpy as np

from fleettrack.core.encoding import Encoding
from fleettrack.mavlink import encoding as packed
from fleettrack.mavlink import framing

SIGNATURE_BYTES = framing.SIGNATURE_LEN
"""What signing adds to every frame (a signed fleet: `--signing-key`)."""

_FRAME = framing.HEADER_LEN_V2 + framing.CRC_LEN
_RELAY_HEAD = framing.RELAY_HEADER.size
_RECORD = framing.RELAY_RECORD.size


@functools.cache
def estimate_frame_bytes(signed: bool = False, flagged: bool = True) -> int:
    """Length of one FLEET_ESTIMATE frame as a follower sends it (any state dimension:
    the wire pads x and P to the largest). `flagged`: a flag set (its last byte); a message
    without (a consensus round of ci, a final of a follower with no fault flag up) is a
    byte shorter, as MAVLink 2 trims the zero."""
    layout = framing.LAYOUTS[framing.MSG_FLEET_ESTIMATE]
    return _FRAME + layout.size - (0 if flagged else 1) + (SIGNATURE_BYTES if signed else 0)


def estimate_bytes(encoding: Encoding, dim: int, signed: bool = False,
                   flagged: bool = True) -> int:
    """One estimate message's frame in `fusion.encoding`: FLEET_ESTIMATE for "float64"
    (`estimate_frame_bytes`), else FLEET_ESTIMATE_PACKED, whose length does not depend on
    its flags (its data is last) but on the state's dimension."""
    if encoding == "float64":
        return estimate_frame_bytes(signed, flagged)
    return packed.frame_bytes(encoding, dim, signed)


def relay_frames_bytes(n_known: int, records: np.ndarray | int, signed: bool = False
                       ) -> np.ndarray:
    """Total length of the FLEET_RELAY frames of relay round messages with `n_known`
    known lags (the fleet's size) and `records` observations each (any shape)."""
    r = np.asarray(records, dtype=np.int64)
    first = (framing.RELAY_DATA_LEN - n_known) // _RECORD
    rest = np.maximum(0, r - first)
    parts = 1 + -(-rest // framing.RELAY_PER_PART)
    data = n_known + _RECORD * r  # the lags and every record, in the parts' data fields
    extra = SIGNATURE_BYTES if signed else 0
    return parts * (_FRAME + _RELAY_HEAD + extra) + data


def relay_part_bytes(n_known: int, n_obs: int, signed: bool = False) -> int:
    """Length of one FLEET_RELAY part's frame from its header's counts."""
    return (_FRAME + _RELAY_HEAD + n_known + _RECORD * n_obs
            + (SIGNATURE_BYTES if signed else 0))
