"""A recorded run, read back from its tlog alone, and its score.

The simulator's tlog holds a run header (chunked STATUSTEXT id 4242 with the
scenario text and seed), the truth (FLEET_TRUTH), every observation delivered
(FOLLOW_TARGET from each follower's sensor), every estimate published
(FLEET_ESTIMATE, all stages), FDI verdicts, fault labels, link drops and the
autopilots' positions. `load_run` turns that into arrays on the step grid;
`score_run` scores them with the same code as the Monte Carlo evaluator.
"""

from __future__ import annotations

import json
import math
import mmap
import tomllib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fleettrack.core.fusion import unpack_information
from fleettrack.core.types import FINAL_STAGE, Contribution, FaultKind, VerdictState
from fleettrack.evaluation import metrics
from fleettrack.evaluation.batch import centralized_err2
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import encoding as packed_estimate
from fleettrack.mavlink import framing, ids, round_wire, wiresize
from fleettrack.mavlink.geo import Home
from fleettrack.scenario import Scenario, parse_scenario
from fleettrack.scenario.world import FaultLabel
from fleettrack.tlog.reader import (
    NotClean,
    TlogCounters,
    fast_else_robust,
    iter_tlog,
    mapped,
)

DIALECT = framing.DIALECT_MODULE
FORMATION_FROM_S = 30.0


class RunLogError(ValueError):
    """The tlog is not a fleettrack run (or is missing what scoring needs)."""


@dataclass(slots=True)
class NeighbourMessage:
    """One FLEET_ESTIMATE as the hub received it, with the destinations it was dropped for."""

    k: int
    src: int
    stage: int
    x: np.ndarray
    P: np.ndarray
    dropped_for: set[int] = field(default_factory=set)
    information: bool = False  # x, P hold the information vector and matrix


@dataclass
class RunRecord:
    info: dict
    scenario: Scenario
    home: Home
    t_s: np.ndarray  # (K,)
    truth: np.ndarray  # (K, 4) NaN where missing
    z: np.ndarray  # (K, N, 2) NaN where not delivered
    est_x: np.ndarray  # (K, N, n) published (final) estimates, NaN where missing
    est_P: np.ndarray  # (K, N, n, n)
    uav_pos: np.ndarray  # (K, N, 2) autopilot positions (ENU), NaN where missing
    setpoints: np.ndarray  # (K, N, 2) commanded positions, NaN where missing
    verdicts: list[tuple[float, int, FaultKind, VerdictState, int, int]]
    labels: list[FaultLabel]
    messages: list[NeighbourMessage]
    first_estimate_s: dict[int, float]
    counters: TlogCounters
    # what each follower sent its neighbours (FLEET_ESTIMATE, FLEET_RELAY and FLEET_LAGSUM
    # frames, as the hub received them, unsigned lengths), and the drops by reason
    # (FLEET_DROP)
    sent_bytes: dict[int, int] = field(default_factory=dict)
    drop_reasons: dict[str, int] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return self.scenario.n_uavs

    @property
    def delivered(self) -> np.ndarray:
        return ~np.isnan(self.z[..., 0])


def scenario_from_header(info: dict) -> Scenario:
    """The scenario a run flew, from its header's copy of the scenario file."""
    try:
        return parse_scenario(tomllib.loads(info["scenario_toml"]),
                              name=info.get("scenario", "run"))
    except (KeyError, tomllib.TOMLDecodeError, ValueError) as exc:
        raise RunLogError(f"run header holds no usable scenario: {exc}") from None


def run_header(chunks: dict[int, bytes]) -> dict:
    if not chunks:
        raise RunLogError(
            "no fleettrack run header (STATUSTEXT id 4242): not a fleettrack run tlog")
    text = b"".join(chunks[i] for i in sorted(chunks)).decode("utf-8", "replace")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise RunLogError(f"run header is not valid JSON ({exc}); the tlog may be cut") from None


WANTED = frozenset({
    framing.MSG_STATUSTEXT, framing.MSG_FOLLOW_TARGET, framing.MSG_LOCAL_POSITION_NED,
    framing.MSG_SET_POSITION_TARGET_LOCAL_NED, framing.MSG_FLEET_ESTIMATE,
    framing.MSG_FLEET_VERDICT, framing.MSG_FLEET_TRUTH, framing.MSG_FLEET_FAULT_LABEL,
    framing.MSG_FLEET_DROP, *round_wire.by_id(), packed_estimate.MSG_FLEET_ESTIMATE_PACKED,
})
"""The message ids scoring reads; the rest (heartbeats, GPS, counters) is not decoded."""


_ESTIMATE_IDS = (framing.MSG_FLEET_ESTIMATE, packed_estimate.MSG_FLEET_ESTIMATE_PACKED)


def recorded_estimate(mid: int, m: Any) -> tuple[np.ndarray, np.ndarray, int]:
    """A recorded FLEET_ESTIMATE's or FLEET_ESTIMATE_PACKED's (x, P) and its bytes on the
    wire. As recorded: CRC checked, values not checked again (NaN reads as no estimate); a
    packed one as its neighbours read it (`mavlink.encoding.unpack`: rounded, inflated)."""
    if mid == framing.MSG_FLEET_ESTIMATE:
        recorded = mc.estimate_from_msg(m, decoded=True)
        # (MAVLink 2 trims a zero last byte: the flags of a final with none set)
        return recorded.x, recorded.P, wiresize.estimate_frame_bytes() - (int(m.flags) == 0)
    n = int(m.dim)
    try:
        got = packed_estimate.unpack(m)
        nbytes = packed_estimate.frame_bytes(packed_estimate.encoding_of(m), n)
    except ValueError:
        return np.full(n, np.nan), np.full((n, n), np.nan), 0
    x, P = unpack_information(got.values, n) if isinstance(got, Contribution) else (got.x, got.P)
    return x, P, nbytes


Message = tuple[int, int, int, Any]
"""(message id, system id, component id, the message's fields), one record of a run."""


def _fast_messages(source: str | Path | bytes | mmap.mmap, counters: TlogCounters
                   ) -> Iterator[Message]:
    """Walk a fleettrack recorder's tlog (its bytes, or a path: memory-mapped, nothing kept)
    and decode only the wanted messages, one record at a time: per record, memory a few
    times its size.

    Checks every wanted packet's CRC; raises `NotClean` on anything but clean framing
    (a cut last record excepted), so that `fast_else_robust` falls back on the robust
    reader, which resynchronises over garbage.
    """
    if isinstance(source, str | Path):
        with mapped(source) as data:
            yield from _fast_messages(data, counters)
        return
    data = source
    readers = {mid: framing.field_reader(mid) for mid in WANTED}
    tail = [0]
    try:
        for start, end, mid, system, component in framing.iter_tlog_frames(data, tail):
            counters.records += 1
            reader = readers.get(mid)
            if reader is None:
                continue
            try:
                fields = reader.read(data[start:end])
            except framing.FrameError as exc:
                if "CRC" not in str(exc):
                    raise NotClean("undecodable payload") from None
                counters.bad_crc += 1
                continue
            counters.decoded += 1
            yield mid, system, component, fields
    except framing.FrameError:
        raise NotClean("framing is not clean") from None
    if tail[0]:
        counters.truncated_tail = True
        counters.tail_bytes = tail[0]


def _robust_messages(path: str | Path, counters: TlogCounters) -> Iterator[Message]:
    for rec in iter_tlog(path, dialect=DIALECT, counters=counters):
        if rec.msg is not None and rec.msgid in WANTED:
            yield rec.msgid, rec.sysid, rec.compid, rec.msg


def _recorded_steps(truth: Mapping[int, Any], est_steps: list[int], sc: Scenario) -> int:
    """How many steps the run's arrays hold: through the last step with the truth (the
    simulator's own record), else with an estimate. A step far beyond both the truth and
    the scenario's length (a forged or broken time stamp: one FLEET_ESTIMATE at t = 1e6 s
    asked for 10^7 steps of arrays) sizes nothing; its records are left out."""
    bound = max(truth) + 2 if truth else 2 * sc.steps + 1
    steps = [k for k in (*truth, *est_steps) if k < bound]
    return max([*steps, -1]) + 1


def load_run(path: str | Path, scenario: Scenario | None = None) -> RunRecord:
    """A run's arrays from its tlog, read as a stream: the fast reader's, or, when the
    framing is not clean, the robust reader's from the start again."""
    fast_counters, robust_counters = TlogCounters(), TlogCounters()
    return fast_else_robust(
        path,
        lambda data: _load(path, scenario, _fast_messages(data, fast_counters), fast_counters),
        lambda: _load(path, scenario, _robust_messages(path, robust_counters), robust_counters))


def _load(path: str | Path, scenario: Scenario | None, stream: Iterator[Message],
          counters: TlogCounters) -> RunRecord:
    chunks: dict[int, bytes] = {}
    truth: dict[int, list[float]] = {}
    obs: list[tuple[int, int, int, int]] = []  # (k, uav, lat_e7, lon_e7)
    est: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    messages: dict[tuple[int, int, int], NeighbourMessage] = {}
    drops: list[tuple[int, int, int, int]] = []  # (k, src, dst, stage)
    pos: list[tuple[int, int, float, float]] = []
    sps: list[tuple[int, int, float, float]] = []
    verdicts = []
    label_events: list[tuple[float, Any]] = []
    first_est: dict[int, float] = {}
    sent_bytes: dict[int, int] = {}
    reasons: dict[str, int] = {}
    parts = round_wire.by_id()  # the rules' own round messages' parts (FLEET_RELAY, ...)
    dt = None
    for mid, src, comp, m in stream:
        if mid == framing.MSG_STATUSTEXT:
            if getattr(m, "id", 0) == ids.RUN_INFO_STATUSTEXT_ID and src == ids.GROUND_SYSTEM:
                text = m.text if isinstance(m.text, bytes) else str(m.text).encode()
                chunks[m.chunk_seq] = text.rstrip(b"\0")
            continue
        if dt is None and chunks and mid in (framing.MSG_FLEET_ESTIMATE, framing.MSG_FLEET_TRUTH):
            if scenario is None:
                scenario = scenario_from_header(run_header(chunks))
            dt = scenario.dt_s
        if dt is None:
            continue
        if mid == framing.MSG_FLEET_TRUTH:
            tt = mc.truth_from_msg(m)
            truth[round(tt.t_s / dt) - 1] = list(tt.x)
        elif mid == framing.MSG_FOLLOW_TARGET and comp == ids.SENSOR_COMPONENT:
            obs.append((round(m.timestamp / 1e3 / dt) - 1, src, m.lat, m.lon))
        elif mid in _ESTIMATE_IDS and comp == ids.COMPANION_COMPONENT:
            k = round(m.time_usec / 1e6 / dt) - 1
            x, P, nbytes = recorded_estimate(mid, m)
            sent_bytes[src] = sent_bytes.get(src, 0) + nbytes
            if m.stage == FINAL_STAGE:
                est[(k, m.uav_id)] = (x, P)
                first_est.setdefault(m.uav_id, m.time_usec / 1e6)
            messages[(k, m.uav_id, m.stage)] = NeighbourMessage(
                k, m.uav_id, m.stage, x, P,
                information=bool(m.flags & mc.EstimateFlags.INFORMATION_FORM))
        elif mid in parts and comp == ids.COMPANION_COMPONENT:  # a rule's own message
            sent_bytes[src] = sent_bytes.get(src, 0) + parts[mid].part_bytes(m)
        elif mid == framing.MSG_FLEET_DROP:
            why = _REASONS.get(int(m.reason), "other")
            reasons[why] = reasons.get(why, 0) + 1
            drops.append((round(m.time_usec / 1e6 / dt) - 1, m.src, m.dst,
                          getattr(m, "stage", 0)))
        elif (mid == framing.MSG_LOCAL_POSITION_NED and comp == ids.AUTOPILOT_COMPONENT
              and src <= ids.MAX_UAV):
            pos.append((round(m.time_boot_ms / 1e3 / dt) - 1, src, m.y, m.x))
        elif mid == framing.MSG_SET_POSITION_TARGET_LOCAL_NED and src <= ids.MAX_UAV:
            sps.append((round(m.time_boot_ms / 1e3 / dt) - 1, src, m.y, m.x))
        elif mid == framing.MSG_FLEET_VERDICT:
            v = mc.verdict_from_msg(m)
            verdicts.append((v.t_s, v.reporter, v.kind, v.state, v.subject, v.peer))
        elif mid == framing.MSG_FLEET_FAULT_LABEL:
            label_events.append((m.time_usec / 1e6, m))
    if scenario is None:
        raise RunLogError(f"{path}: no fleettrack run header found")
    info = run_header(chunks)
    sc = scenario
    home = sc.home
    K = _recorded_steps(truth, [k for k, _ in est], sc)
    if K <= 0:
        raise RunLogError(f"{path}: the run recorded no step")
    N = sc.n_uavs
    n_state = 2 * sc.model().order
    t_s = sc.dt_s * np.arange(1, K + 1)
    T = np.full((K, 4), np.nan)
    for k, x4 in truth.items():
        if 0 <= k < K:
            T[k] = x4
    Z = np.full((K, N, 2), np.nan)
    for k, u, lat, lon in obs:
        if 0 <= k < K and 1 <= u <= N:
            e, nn, _ = home.to_enu(lat / 1e7, lon / 1e7, sc.home.alt_m)
            Z[k, u - 1] = (e, nn)
    kept = [(k, u, x, P) for (k, u), (x, P) in est.items() if x.shape[0] == n_state]
    EX = _on_grid((K, N, n_state), ((k, u, x) for k, u, x, _ in kept))
    EP = _on_grid((K, N, n_state, n_state), ((k, u, P) for k, u, _, P in kept))
    UP = _on_grid((K, N, 2), ((k, u, (e, nn)) for k, u, e, nn in pos))
    SP = _on_grid((K, N, 2), ((k, u, (e, nn)) for k, u, e, nn in sps))
    for k, src, dst, stage in drops:
        m = messages.get((k, src, stage))
        if m is not None:
            m.dropped_for.add(dst)
    return RunRecord(info, sc, home, t_s, T, Z, EX, EP, UP, SP, verdicts,
                     _labels(label_events, sc, float(t_s[-1])),
                     sorted(messages.values(), key=lambda m: (m.k, m.stage, m.src)),
                     first_est, counters, sent_bytes, reasons)


def _on_grid(shape: tuple[int, ...], items: Iterable[tuple[int, int, Any]]) -> np.ndarray:
    """An array of `shape` (steps, followers, ...), NaN but for each (step k, follower u,
    value) of `items` whose k and u are in range, at [k, u - 1]."""
    out = np.full(shape, np.nan)
    for k, u, value in items:
        if 0 <= k < shape[0] and 1 <= u <= shape[1]:
            out[k, u - 1] = value
    return out


_REASONS = {int(r): r.name.lower() for r in mc.DropReason}


def _bytes(run: RunRecord, K: int) -> dict:
    """What the followers sent each other, from the tlog: bytes/s per follower and the
    fleet's (over the steps recorded; every link of a follower carries its messages), and
    the drops by reason (with a radio: "queue" counts its queue's drops and late ones)."""
    span = K * run.scenario.dt_s
    per = {str(i): run.sent_bytes.get(i, 0) / span for i in range(1, run.n + 1)}
    values = list(per.values())
    return {"bytes_per_s_per_follower": per,
            "bytes_per_s_mean": float(np.mean(values)), "bytes_per_s_max": max(values),
            "bytes_per_follower_per_step": sum(run.sent_bytes.values()) / (K * run.n),
            "drops": dict(sorted(run.drop_reasons.items()))}


def _labels(events: list[tuple[float, Any]], sc: Scenario, t_end: float) -> list[FaultLabel]:
    from fleettrack.faults import SCHEDULED_TYPES as FAULT_TYPES

    starts: dict[tuple[int, int], tuple[float, Any]] = {}
    labels = []
    for t, m in events:
        key = (m.fault_index, m.source)
        if m.state == 1:
            starts[key] = (t, m)
        elif key in starts:
            t0, m0 = starts.pop(key)
            labels.append(_label(t0, t, m0, sc, FAULT_TYPES))
    for t0, m0 in starts.values():
        labels.append(_label(t0, math.inf, m0, sc, FAULT_TYPES))
    return sorted(labels, key=lambda lb: (lb.onset_s, lb.index))


def _label(t0: float, t1: float, m: Any, sc: Scenario, types: dict) -> FaultLabel:
    detail = m.detail if isinstance(m.detail, str) else m.detail.decode("utf-8", "replace")
    detail = detail.rstrip("\0")
    ftype, _, rest = detail.partition(":")
    if ftype not in types:
        ftype = {1: "loc", 2: "cn", 3: "bias", 4: "intermittent"}.get(m.kind, "loc")
    direction = "both"
    if ftype == "cn":
        uavs: tuple[int, ...] = (m.uav, m.peer)
        direction = rest or "both"
    elif rest:
        uavs = tuple(int(u) for u in rest.split(",") if u)
    else:
        uavs = (m.uav,)
    index = m.fault_index + (1000 if m.source == 2 else 0)
    return FaultLabel(index, ftype, FaultKind(m.kind), uavs, t0, t1, direction)


def truth_gaps_of(info: dict) -> tuple[tuple[float, float], ...]:
    """The target capture's fix gaps the simulator put in the run header (none if absent)."""
    raw = info.get("truth_gaps_s") or ()
    out = []
    for g in raw if isinstance(raw, list) else ():
        if isinstance(g, list) and len(g) == 2 and all(isinstance(v, int | float) for v in g):
            out.append((float(g[0]), float(g[1])))
    return tuple(out)


def unscored(run: RunRecord) -> np.ndarray:
    """(K,) steps left out of the score, as montecarlo leaves them out: the scenario's
    observation gaps and the target capture's fix gaps (truth interpolated, not known)."""
    return metrics.in_intervals(run.t_s, (*run.scenario.sensor.gaps_s,
                                          *truth_gaps_of(run.info)))


def score_run(run: RunRecord) -> dict:
    sc = run.scenario
    K, N = run.est_x.shape[0], sc.n_uavs
    truth = run.truth[:, :2]
    err = run.est_x[:, :, :2] - truth[:, None, :]
    err2 = (err**2).sum(axis=-1)[:, None, :]  # (K, 1, N)
    pvar = np.stack([run.est_P[:, :, 0, 0], run.est_P[:, :, 1, 1]], axis=-1)
    nees = ((err**2) / pvar).sum(axis=-1)[:, None, :] / 2.0
    meas = ((run.z - truth[:, None, :]) ** 2).sum(axis=-1)[:, None, :]
    delivered = run.delivered
    zs = np.nan_to_num(run.z).transpose(0, 2, 1)[:, :, None, :]  # (K, A, 1, N)
    var = np.full((2, 1, N), sc.sensor.sigma_m**2)
    has_truth = ~np.isnan(truth[:, 0])
    truths = np.nan_to_num(truth)[:, :, None]
    cerr2 = centralized_err2(sc, run.t_s, zs, delivered[:, None, :], truths, var)
    cerr2[~has_truth] = np.nan
    skip = unscored(run)
    window = (run.t_s >= sc.score_from_s - 1e-9) & has_truth & ~skip
    out = metrics.score_tracking(err2, nees, meas, cerr2, window)
    out["tracking"] = metrics.score_target(err2, run.t_s, has_truth & ~skip,
                                           sc.sensor.sigma_m, sc.dt_s)
    onsets = [(t, r, int(kd), p) for t, r, kd, st, _subj, p in run.verdicts
              if st is VerdictState.DETECTED]
    ons = metrics.Onsets(
        np.zeros(len(onsets), dtype=np.int64),
        np.array([o[0] for o in onsets], dtype=float),
        np.array([o[1] for o in onsets], dtype=np.int64),
        np.array([o[2] for o in onsets], dtype=np.int64),
        np.array([o[3] for o in onsets], dtype=np.int64),
    )
    grace = metrics.grace_s(sc.dt_s, sc.fdi.loc_timeout_s, sc.fdi.cn_timeout_s, sc.fdi.window)
    out["fdi"] = metrics.score_fdi(ons, run.labels, 1, N, K, grace)
    # formation: distance of each autopilot from its true slot around the target
    # after 30 s (the goal's window); a short run is judged from its scored window on
    form_from = FORMATION_FROM_S if run.t_s[-1] >= 2 * FORMATION_FROM_S else sc.score_from_s
    form = run.t_s >= form_from - 1e-9
    for i, u in enumerate(out["uavs"]):
        angle = 2.0 * math.pi * i / N
        slot = truth + sc.radius_m * np.array([math.cos(angle), math.sin(angle)])
        d = np.linalg.norm(run.uav_pos[:, i] - slot, axis=-1)
        d = d[form & ~np.isnan(d)]
        u["formation_median_m"] = float(np.median(d)) if d.size else None
        u["formation_p95_m"] = float(np.percentile(d, 95)) if d.size else None
        u["first_estimate_s"] = run.first_estimate_s.get(i + 1)
        u["estimates_published"] = int(np.sum(~np.isnan(run.est_x[:, i, 0])))
    out.update({
        "scenario": sc.name,
        "runs": 1,
        "seed": run.info.get("seed"),
        "run": run.info.get("run"),
        "speed": run.info.get("speed"),
        "steps": K,
        "dt_s": sc.dt_s,
        "score_window_s": [sc.score_from_s, float(run.t_s[-1])],
        "formation_from_s": form_from,
        "joined": {str(k): v for k, v in sorted(run.first_estimate_s.items())},
        "missing": [i for i in range(1, N + 1) if i not in run.first_estimate_s],
        "tlog": run.counters.as_dict(),
    })
    neighbours = {i: sc.graph.neighbours(i) for i in range(1, N + 1)}
    out["links"] = {"neighbours": {str(k): list(v) for k, v in neighbours.items()}}
    out["bytes"] = _bytes(run, K)
    return out
