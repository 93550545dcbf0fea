"""The relay rule's wire form: a relay round message cut into FLEET_RELAY parts, batched
into datagrams, and put together again by the receiver (`RelayAssembler`,
`relay_from_parts`). The part layout itself is `framing`'s (`relay_payloads`,
`relay_records`)."""

from __future__ import annotations

import itertools
import math
import struct
from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np

from fleettrack.mavlink import framing
from fleettrack.mavlink.frames import RelayFrame, light_relay
from fleettrack.mavlink.round_wire import RoundWire
from fleettrack.mavlink.values import finite, s_to_usec, uint, usec_to_s
from fleettrack.mavlink.wiresize import relay_frames_bytes, relay_part_bytes
from fleettrack.rules.relay.core import RelayMessage, max_delay
from fleettrack.rules.relay.core import step_index as relay_step_index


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
        return framing.relay_payloads(s_to_usec(msg.t_s), uint("uav", msg.uav, 8),
                                      uint("stage", msg.stage, 8), bytes(lags), records)
    except (struct.error, OverflowError) as exc:  # a source > 255, a value beyond float32
        raise ValueError(f"cannot encode FLEET_RELAY: {exc}") from exc



class RelayAssembler:
    """Parts of relay round messages in, whole messages out: pure, one per receiver.

    A message is (sender, time_usec, stage); its parts may come in any order, in any
    datagrams. `add` gives the parts' items in order once the last one is in. Only the
    sender's newest step is kept open: a part of an older step, a duplicate or a part
    count that disagrees with the message's is counted in `counters` and dropped, and a
    message still missing parts when its sender moves on to a newer step is counted
    `relay_incomplete` (it is lost, as the link emulator loses a whole message). The
    counters' names begin with `prefix` ("relay"; a lagsum receiver's: "lagsum")."""

    def __init__(self, counters: Counter[str] | None = None, prefix: str = "relay"):
        self.counters: Counter[str] = counters if counters is not None else Counter()
        self._stale, self._incomplete, self._malformed, self._duplicate = (
            f"{prefix}_{what}" for what in ("stale_part", "incomplete", "malformed",
                                            "duplicate_part"))
        self._newest: dict[int, int] = {}
        self._open: dict[tuple[int, int, int], tuple[int, dict[int, Any]]] = {}

    def add(self, src: int, time_usec: int, stage: int, part: int, parts: int, item: Any
            ) -> list[Any] | None:
        newest = self._newest.get(src)
        if newest is not None and time_usec < newest:
            self.counters[self._stale] += 1
            return None
        if newest is None or time_usec > newest:
            self._newest[src] = time_usec
            for key in [k for k in self._open if k[0] == src]:
                del self._open[key]
                self.counters[self._incomplete] += 1
        if parts == 1:
            if part == 0:
                return [item]
            self.counters[self._malformed] += 1
            return None
        key = (src, time_usec, stage)
        entry = self._open.get(key)
        if entry is None:
            entry = self._open[key] = (parts, {})
        if entry[0] != parts or part >= parts:
            del self._open[key]
            self.counters[self._malformed] += 1
            return None
        got = entry[1]
        if part in got:
            self.counters[self._duplicate] += 1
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
    if records and not finite(*(x for r in records for x in r[2:])):
        raise ValueError("relay: an observation is not finite")
    obs = tuple(((r[1], k - r[0]), r[2:]) for r in records)
    return RelayMessage(int(head.uav_id), t_s, int(head.stage), known, obs)


def _records_of(p: Any) -> tuple[bytes, list[tuple[int, int, float, float, float, float]]]:
    if isinstance(p, RelayFrame):
        return p.records()
    return framing.relay_records(bytes(p.data), p.n_known, p.n_obs)


def largest_round_bytes(n: int, hops: np.ndarray, rounds: int, lags: int) -> int:
    """The largest relay round message at `rounds` rounds per step: every observation of
    its window, N (D + 1), D the delay at `rounds` (`fusion.budget` fits to it)."""
    return int(relay_frames_bytes(n, n * (max_delay(hops, rounds) + 1)))


WIRE = RoundWire(
    rule="relay", msgid=framing.MSG_FLEET_RELAY, message=RelayMessage,
    payloads=relay_payloads, from_parts=relay_from_parts, light=light_relay,
    part_bytes=lambda m: relay_part_bytes(int(m.n_known), int(m.n_obs)),
    largest_round_bytes=largest_round_bytes)
"""The relay rule's wire form, as `mavlink.round_wire` registers it."""
