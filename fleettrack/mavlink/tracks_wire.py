"""The wire of multi-target scenarios: scans without identity, the targets' truth, track sets.

- FLEET_DETECTIONS: one follower's scan, cut into parts of `DETECTIONS_PER_PART`
  detections (`detection_msgs`); `scan_from_parts` gives (t_s, z, var) back once the scan
  is whole (the parts are joined by `RelayAssembler`, as relay's are).
- FLEET_TARGET_TRUTH: one message per target present at a step, for the record
  (`target_truth_msgs`, `target_truth_of`).
- FLEET_TRACK: a follower's `TrackSetMessage` of a round, one track per part
  (`track_set_msgs`, `track_set_from_parts`), and at stage 255 its published picture, the
  fused confirmed tracks under their fleet ids (`published_msgs`, `published_from_parts`).
  The consensus values travel as float64 (what the rounds average is exact); the estimate
  a track is associated by, and a detection, as float32 (positions to well under a
  millimetre in a region of kilometres).

Every `*_from_parts` raises ValueError naming what is wrong (a non-finite number, a count
that does not fit, a follower the fleet has not): the receiver counts it and drops it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from fleettrack.core.fusion import symmetrize
from fleettrack.core.limits import POSITION_MAX_M
from fleettrack.core.multitarget.fleetfusion import TrackEntry, TrackSetMessage
from fleettrack.core.multitarget.types import Track, TrackStatus
from fleettrack.core.types import FINAL_STAGE, FloatArray, symmetric_index, upper_triangle
from fleettrack.mavlink.generated import fleettrack as dialect
from fleettrack.mavlink.values import (
    DETECTIONS_PER_PART,
    FLT_MAX,
    check_detections,
    check_track,
    finite,
    s_to_usec,
    usec_to_s,
)

MAX_DETECTION_PARTS = 255
"""A scan holds at most this many parts (7140 detections)."""
DIM = 4
"""The state of a track on the wire: the constant-velocity layout [e, n, ve, vn]."""
_PACKED = DIM + DIM * (DIM + 1) // 2
_UPPER = upper_triangle(DIM)
_SYM = symmetric_index(DIM)
CONFIRMED, DETECTION = (dialect.FLEETTRACK_TRACK_FLAGS_CONFIRMED,
                        dialect.FLEETTRACK_TRACK_FLAGS_DETECTION)


# --- scans -------------------------------------------------------------------


def detection_msgs(t_s: float, z: FloatArray, var_m2: float) -> list[Any]:
    """The FLEET_DETECTIONS parts of one scan: z is (m, 2) east/north metres, m >= 0."""
    z = np.asarray(z, dtype=np.float64).reshape(-1, 2)
    if not np.all(np.isfinite(z)) or np.any(np.abs(z) > POSITION_MAX_M):
        raise ValueError(f"a detection must be finite and within {POSITION_MAX_M:g} m")
    if not (math.isfinite(var_m2) and 0.0 < var_m2 <= FLT_MAX):
        raise ValueError(f"a scan's variance must be > 0 and finite, got {var_m2!r}")
    parts = max(1, -(-len(z) // DETECTIONS_PER_PART))
    if parts > MAX_DETECTION_PARTS:
        raise ValueError(f"a scan of {len(z)} detections needs more than "
                         f"{MAX_DETECTION_PARTS} parts")
    t_us = s_to_usec(t_s)
    out = []
    for p in range(parts):
        chunk = z[p * DETECTIONS_PER_PART:(p + 1) * DETECTIONS_PER_PART]
        east = [0.0] * DETECTIONS_PER_PART
        north = [0.0] * DETECTIONS_PER_PART
        east[:len(chunk)] = chunk[:, 0].tolist()
        north[:len(chunk)] = chunk[:, 1].tolist()
        out.append(dialect.MAVLink_fleet_detections_message(
            t_us, p, parts, len(chunk), float(var_m2), east, north))
    return out


def scan_from_parts(parts: Sequence[Any]) -> tuple[float, FloatArray, float]:
    """(t_s, z (m, 2), var) of a whole scan; ValueError if its parts disagree."""
    head = parts[0]
    if any(p.time_usec != head.time_usec or p.variance != head.variance or p.part != i
           or p.parts != len(parts) for i, p in enumerate(parts)):
        raise ValueError("a scan's parts disagree on its time, variance or order")
    if any(not check_detections(p) for p in parts):
        raise ValueError("a scan part holds a bad count or value")
    e = [v for p in parts for v in p.east[:p.count]]
    n = [v for p in parts for v in p.north[:p.count]]
    return usec_to_s(head.time_usec), np.array([e, n], dtype=np.float64).T.reshape(-1, 2), \
        float(head.variance)


# --- the targets' truth (the record) -------------------------------------------


def target_truth_msgs(t_s: float, ids: Sequence[int], x: FloatArray) -> list[Any]:
    """One FLEET_TARGET_TRUTH per present target: `ids` and their (n, 4) states."""
    t_us = s_to_usec(t_s)
    return [dialect.MAVLink_fleet_target_truth_message(t_us, [float(v) for v in row], int(j))
            for j, row in zip(ids, np.asarray(x, dtype=np.float64).reshape(-1, 4),
                              strict=True)]


def target_truth_of(m: Any) -> tuple[float, int, FloatArray]:
    """(t_s, target id, state) of a FLEET_TARGET_TRUTH; ValueError if not finite."""
    if not finite(*m.x):
        raise ValueError("FLEET_TARGET_TRUTH: a non-finite state")
    return usec_to_s(m.time_usec), int(m.target_id), np.array(m.x, dtype=np.float64)


# --- track sets ----------------------------------------------------------------


def _cov_of(P: FloatArray) -> list[float]:
    return [float(v) for v in np.asarray(P)[_UPPER]]


def _track_msg(t_us: int, uav: int, stage: int, part: int, parts: int,
               e: TrackEntry | None) -> Any:
    if e is None:
        return dialect.MAVLink_fleet_track_message(
            t_us, part, parts, uav, stage, 0, 0, 0, 0, 0, 0.0, 0.0, 0.0, [0.0] * _PACKED,
            [0.0] * DIM, [0.0] * 10, [0.0] * 5)
    if e.x.shape != (DIM,):
        raise ValueError(f"a track on the wire has {DIM} states, got {e.x.shape}")
    flags = (CONFIRMED if e.confirmed else 0) | (DETECTION if e.detection is not None else 0)
    values = list(e.values) if e.values else [0.0] * _PACKED
    if len(values) != _PACKED:
        raise ValueError(f"a track's information packs {_PACKED} values, got {len(values)}")
    since = -1.0 if math.isinf(e.since_s) else float(e.since_s)
    return dialect.MAVLink_fleet_track_message(
        t_us, part, parts, uav, stage, 1, e.label[0], e.label[1], e.fleet_id, flags, since,
        float(e.weight), float(e.support), [float(v) for v in values],
        [float(v) for v in e.x], _cov_of(e.P),
        [0.0] * 5 if e.detection is None else [float(v) for v in e.detection])


def track_set_msgs(m: TrackSetMessage) -> list[Any]:
    """The FLEET_TRACK parts of a round message (one track each; an empty set: one part)."""
    if not 0 <= m.stage < FINAL_STAGE:
        raise ValueError(f"a round's stage is 0..{FINAL_STAGE - 1}, got {m.stage}")
    t_us = s_to_usec(m.t_s)
    if not m.entries:
        return [_track_msg(t_us, m.uav, m.stage, 0, 1, None)]
    return [_track_msg(t_us, m.uav, m.stage, k, len(m.entries), e)
            for k, e in enumerate(m.entries)]


def _entry_of(p: Any, n_uavs: int) -> TrackEntry:
    if not finite(p.since_s, p.weight, p.support, *p.info, *p.x, *p.cov, *p.detection):
        raise ValueError("FLEET_TRACK: a non-finite number")
    if not 1 <= p.label_uav <= n_uavs:
        raise ValueError(f"FLEET_TRACK: label of follower {p.label_uav}, not in the fleet")
    if not (0.0 <= p.weight <= 1.0 + 1e-9 and -1e-9 <= p.support <= 1.0 + 1e-9):
        raise ValueError("FLEET_TRACK: a weight or support outside [0, 1]")
    P = symmetrize(np.array(p.cov, dtype=np.float64)[_SYM])
    if np.any(np.linalg.eigvalsh(P) <= 0.0):
        raise ValueError("FLEET_TRACK: a covariance that is not positive definite")
    det = tuple(float(v) for v in p.detection) if p.flags & DETECTION else None
    return TrackEntry((int(p.label_uav), int(p.label_index)), int(p.fleet_id),
                      bool(p.flags & CONFIRMED), np.array(p.x, dtype=np.float64), P,
                      tuple(float(v) for v in p.info), float(p.weight), float(p.support),
                      det,  # type: ignore[arg-type]
                      math.inf if p.since_s < 0 else float(p.since_s))


def _same_message(parts: Sequence[Any]) -> Any:
    head = parts[0]
    if any(p.time_usec != head.time_usec or p.stage != head.stage or p.uav_id != head.uav_id
           or p.part != i or p.parts != len(parts) for i, p in enumerate(parts)):
        raise ValueError("FLEET_TRACK: parts that disagree on their message")
    if any(not check_track(p) for p in parts):
        raise ValueError("FLEET_TRACK: a part with a bad count")
    return head


def track_set_from_parts(parts: Sequence[Any], n_uavs: int) -> TrackSetMessage:
    """The round message of its whole set of FLEET_TRACK parts (stage < 255)."""
    head = _same_message(parts)
    if head.stage == FINAL_STAGE:
        raise ValueError("FLEET_TRACK: a published set is not a round message")
    if not 1 <= head.uav_id <= n_uavs:
        raise ValueError(f"FLEET_TRACK: from follower {head.uav_id}, not in the fleet")
    entries = tuple(_entry_of(p, n_uavs) for p in parts if p.n_entries)
    return TrackSetMessage(int(head.uav_id), usec_to_s(head.time_usec), int(head.stage),
                           entries)


def published_msgs(uav: int, t_s: float, tracks: Sequence[Track]) -> list[Any]:
    """The stage-255 FLEET_TRACK parts: the fused confirmed tracks under their fleet ids."""
    t_us = s_to_usec(t_s)
    if not tracks:
        return [_track_msg(t_us, uav, FINAL_STAGE, 0, 1, None)]
    out = []
    for k, t in enumerate(tracks):
        e = TrackEntry((uav, k), t.track_id, t.status == TrackStatus.CONFIRMED, t.x, t.P,
                       (), 0.0, 0.0)
        out.append(_track_msg(t_us, uav, FINAL_STAGE, k, len(tracks), e))
    return out


def published_from_parts(parts: Sequence[Any]) -> tuple[int, float, list[Track]]:
    """(uav, t_s, tracks) of a whole stage-255 set."""
    head = _same_message(parts)
    if head.stage != FINAL_STAGE:
        raise ValueError("FLEET_TRACK: a round message is not a published set")
    t_s = usec_to_s(head.time_usec)
    out = []
    for p in parts:
        if not p.n_entries:
            continue
        if not finite(*p.x, *p.cov):
            raise ValueError("FLEET_TRACK: a non-finite number")
        P = symmetrize(np.array(p.cov, dtype=np.float64)[_SYM])
        out.append(Track(int(p.fleet_id), t_s, np.array(p.x, dtype=np.float64), P,
                         TrackStatus.CONFIRMED if p.flags & CONFIRMED else
                         TrackStatus.TENTATIVE))
    return int(head.uav_id), t_s, out
