"""The wire of the relay of scans (fusion rule "relay" with a `[targets]` section):
FLEET_SCAN_RELAY parts.

A follower's round message (`core.multitarget.scanrelay.ScanMessage`) is its scans, each
cut into parts of `SCANS_PER_PART` detections, sent back to back (`scan_message_msgs`);
`scan_message_from_parts` gives it back once all its parts are in (joined by
`RelayAssembler`, as FLEET_TRACK's are). A scan's detection probability and clutter
density are the receiver's to know: the scenario's for the scan's origin
(`scan_of`). Detections travel as float32.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from fleettrack.core.limits import POSITION_MAX_M
from fleettrack.core.multitarget.scanrelay import RelayedScan, ScanMessage
from fleettrack.core.multitarget.types import Scan
from fleettrack.core.types import FINAL_STAGE, FloatArray
from fleettrack.mavlink.generated import fleettrack as dialect
from fleettrack.mavlink.values import (
    FLT_MAX,
    SCANS_PER_PART,
    check_scan_relay,
    s_to_usec,
    usec_to_s,
)

MAX_FOLLOWER = 64
"""The followers the `isolated` bitmask can name."""


def _mask(isolated: Sequence[int]) -> int:
    out = 0
    for u in isolated:
        if not 1 <= u <= MAX_FOLLOWER:
            raise ValueError(f"follower {u}: the wire names followers 1..{MAX_FOLLOWER}")
        out |= 1 << (u - 1)
    return out


def _scan_parts(r: RelayedScan) -> list[tuple[int, FloatArray, float]]:
    z = np.asarray(r.scan.z, dtype=np.float64).reshape(-1, 2)
    var = float(r.scan.R[0, 0])
    if not (math.isfinite(var) and 0.0 < var <= FLT_MAX):
        raise ValueError(f"a scan's variance must be > 0 and finite, got {var!r}")
    if not np.all(np.isfinite(z)) or np.any(np.abs(z) > POSITION_MAX_M):
        raise ValueError(f"a detection must be finite and within {POSITION_MAX_M:g} m")
    n = max(1, -(-len(z) // SCANS_PER_PART))
    return [(r.origin, z[p * SCANS_PER_PART:(p + 1) * SCANS_PER_PART], var) for p in range(n)]


def scan_message_msgs(m: ScanMessage) -> list[Any]:
    """The FLEET_SCAN_RELAY parts of a round message (a message of no scan: one part)."""
    if not 0 <= m.stage < FINAL_STAGE:
        raise ValueError(f"a round's stage is 0..{FINAL_STAGE - 1}, got {m.stage}")
    t_us, mask = s_to_usec(m.t_s), _mask(m.isolated)
    chunks = [(s_to_usec(r.t_s), *c) for r in m.scans for c in _scan_parts(r)]
    if not chunks:
        chunks = [(t_us, 0, np.zeros((0, 2)), 1.0)]
    if len(chunks) > 65535:
        raise ValueError("a round message of more than 65535 parts")
    out = []
    for k, (scan_us, origin, z, var) in enumerate(chunks):
        east = [0.0] * SCANS_PER_PART
        north = [0.0] * SCANS_PER_PART
        east[:len(z)] = z[:, 0].tolist()
        north[:len(z)] = z[:, 1].tolist()
        out.append(dialect.MAVLink_fleet_scan_relay_message(
            t_us, scan_us, mask, k, len(chunks), m.uav, m.stage, origin, len(z), var,
            east, north))
    return out


ScanOf = Callable[[int, float, FloatArray, float], Scan]
"""(origin, t_s, z, variance) -> the scan as the receiver's tracker takes it."""


def scan_message_from_parts(parts: Sequence[Any], n_uavs: int, scan_of: ScanOf
                            ) -> ScanMessage:
    """The round message of its whole set of parts; ValueError naming what is wrong."""
    head = parts[0]
    if any(p.time_usec != head.time_usec or p.stage != head.stage or p.uav_id != head.uav_id
           or p.isolated != head.isolated or p.part != i or p.parts != len(parts)
           for i, p in enumerate(parts)):
        raise ValueError("FLEET_SCAN_RELAY: parts that disagree on their message")
    if any(not check_scan_relay(p) for p in parts):
        raise ValueError("FLEET_SCAN_RELAY: a part with a bad count or value")
    if not 1 <= head.uav_id <= n_uavs:
        raise ValueError(f"FLEET_SCAN_RELAY: from follower {head.uav_id}, not in the fleet")
    if head.isolated >> n_uavs:
        raise ValueError("FLEET_SCAN_RELAY: a faulty follower the fleet has not")
    scans: list[RelayedScan] = []
    run: list[Any] = []
    for p in [*parts, None]:
        if run and (p is None or (p.origin, p.scan_usec) != (run[0].origin, run[0].scan_usec)):
            first = run[0]
            if not 1 <= first.origin <= n_uavs:
                raise ValueError(f"FLEET_SCAN_RELAY: a scan of follower {first.origin}, "
                                 "not in the fleet")
            if any(q.variance != first.variance for q in run):
                raise ValueError("FLEET_SCAN_RELAY: a scan's parts disagree on its variance")
            e = [v for q in run for v in q.east[:q.count]]
            n = [v for q in run for v in q.north[:q.count]]
            z = np.array([e, n], dtype=np.float64).T.reshape(-1, 2)
            scans.append(RelayedScan(int(first.origin), scan_of(
                int(first.origin), usec_to_s(first.scan_usec), z, float(first.variance))))
            run = []
        if p is not None and p.origin != 0:
            run.append(p)
    isolated = tuple(u for u in range(1, n_uavs + 1) if head.isolated >> (u - 1) & 1)
    return ScanMessage(int(head.uav_id), usec_to_s(head.time_usec), int(head.stage),
                       tuple(scans), isolated)
