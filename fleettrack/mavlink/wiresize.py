"""Bytes on the wire of the followers' messages, from the wire layout, without encoding each.

What the Monte Carlo engine's radio needs to know of a message: its MAVLink frames'
length. A FLEET_ESTIMATE (every round message of icf and ci, every final) is one frame
of the full payload: its last field, the flags, is set on a round message (the
information-form bit) and on nearly every final (a state bit); a final with no flag set
is a byte shorter (MAVLink 2 trims the zero; a few in a thousand), which the model does
not know of: its bytes are at most that much above the wire's. A relay round message is `relay_frames_bytes`: its
parts (`framing.relay_payloads`), each a frame with its payload's zero tail trimmed.
tests/test_radio.py holds both to the codec's frames.
"""

from __future__ import annotations

import functools

import numpy as np

from fleettrack.mavlink import framing

SIGNATURE_BYTES = framing.SIGNATURE_LEN
"""What signing adds to every frame (a signed fleet: `--signing-key`)."""

_FRAME = framing.HEADER_LEN_V2 + framing.CRC_LEN
_RELAY_HEAD = framing.RELAY_HEADER.size
_RECORD = framing.RELAY_RECORD.size


@functools.cache
def estimate_frame_bytes(signed: bool = False) -> int:
    """Length of one FLEET_ESTIMATE frame as a follower sends it (any state dimension:
    the wire pads x and P to the largest)."""
    layout = framing.LAYOUTS[framing.MSG_FLEET_ESTIMATE]
    return _FRAME + layout.size + (SIGNATURE_BYTES if signed else 0)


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
