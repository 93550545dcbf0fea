"""The simulator's records and commands as MAVLink messages: fault labels, drops, the
lockstep barrier, scenario digests, links in force, counters and live fault commands."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from fleettrack.core.types import FaultKind
from fleettrack.mavlink import ids
from fleettrack.mavlink.enums import (
    DropReason,
    FaultAction,
    FaultLabelState,
    FaultSource,
    LinksFlags,
)
from fleettrack.mavlink.framing import LINKS_MAX
from fleettrack.mavlink.generated import fleettrack as dialect
from fleettrack.mavlink.messages import Message
from fleettrack.mavlink.values import f32, s_to_usec, uint, usec_to_s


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
        uint("fault_index", fault_index, 16),
        int(FaultKind(kind)),
        int(FaultLabelState(state)),
        uint("uav", uav, 8),
        uint("peer", peer, 8),
        int(FaultSource(source)),
        f32("magnitude", magnitude),
        raw,
    )


def drop_msg(t_s: float, src: int, dst: int, msgid: int, reason: DropReason,
             stage: int = 0) -> Message:
    """FLEET_DROP: the link emulator dropped message `msgid` (of `stage`) from `src` to `dst`."""
    return dialect.MAVLink_fleet_drop_message(
        s_to_usec(t_s),
        uint("src", src, 8),
        uint("dst", dst, 8),
        uint("msgid", msgid, 24),
        int(DropReason(reason)),
        uint("stage", stage, 8),
    )


def sync_msg(t_s: float, stage: int) -> Message:
    """FLEET_SYNC: (lockstep simulation) every message of `stage` at step `t_s` is routed."""
    return dialect.MAVLink_fleet_sync_message(s_to_usec(t_s), uint("stage", stage, 8))


def scenario_digest_msg(uav: int, digest: bytes) -> Message:
    """TUNNEL to follower `uav`'s companion: the digest of the scenario the fleet flies."""
    if len(digest) != 32:
        raise ValueError(f"a scenario digest is 32 bytes, got {len(digest)}")
    return dialect.MAVLink_tunnel_message(
        uint("uav", uav, 8), ids.COMPANION_COMPONENT, ids.SCENARIO_DIGEST_TUNNEL_TYPE, 32,
        list(digest) + [0] * 96)


def scenario_digest_of(msg: Any) -> bytes | None:
    """The digest a TUNNEL carries, None if it is no scenario digest."""
    if msg.payload_type != ids.SCENARIO_DIGEST_TUNNEL_TYPE or msg.payload_length != 32:
        return None
    return bytes(msg.payload[:32])


def links_msg(t_s: float, uav_id: int, degrees: Mapping[int, int],
              flags: LinksFlags = LinksFlags.NONE) -> Message:
    """FLEET_LINKS: follower `uav_id`'s links in force at step `t_s`, each neighbour in force
    with its own degree (`degrees`: neighbour -> degree, in the order to carry); `flags`:
    LOCKSTEP when the hub keeps a lockstep barrier."""
    if len(degrees) > LINKS_MAX:
        raise ValueError(f"FLEET_LINKS carries at most {LINKS_MAX} neighbours, got "
                         f"{len(degrees)}")
    pad = [0] * (LINKS_MAX - len(degrees))
    nbs = [uint("neighbour", j, 8) for j in degrees] + pad
    degs = [uint("degree", d, 8) for d in degrees.values()] + pad
    return dialect.MAVLink_fleet_links_message(s_to_usec(t_s), uint("uav_id", uav_id, 8),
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
        uint("uav_id", uav_id, 8),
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
        uint("uav", uav, 8),
        uint("peer", peer, 8),
        f32("value_x", value_x),
        f32("value_y", value_y),
    )
