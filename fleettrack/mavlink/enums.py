"""The dialect's enums as Python enums (tests check they match fleettrack.xml), and the
FOLLOW_TARGET capability bits the fleet sets."""

from __future__ import annotations

import enum

FOLLOW_TARGET_CAP_POS = 1 << 0
FOLLOW_TARGET_CAP_VEL = 1 << 1
FOLLOW_TARGET_CAP_ACCEL = 1 << 2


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


class LinksFlags(enum.IntFlag):
    NONE = 0
    LOCKSTEP = 1
