"""Scoring: RMSE, NEES, the centralized bound, FDI delays and false alarms.

Input is engine-neutral: per-step squared errors and the FDI verdict onsets,
so Monte Carlo results and a live run read back from its tlog are scored by
the same code.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fleettrack.core.topology import Graph, TopologySpec, build
from fleettrack.core.types import FaultKind
from fleettrack.evaluation.consistency import NeesCheck, check_nees
from fleettrack.scenario.world import FaultLabel

ISOLATION_HORIZON_S = 1.0
"""A fault counts as isolated when no other follower is blamed up to this long after detection."""

# A verdict of kind V can be the answer to a fault labelled with any kind in COMPATIBLE[V].
COMPATIBLE: dict[FaultKind, frozenset[FaultKind]] = {
    FaultKind.LOC: frozenset({FaultKind.LOC, FaultKind.INTERMITTENT, FaultKind.PROCESS}),
    FaultKind.CN: frozenset({FaultKind.CN, FaultKind.PROCESS}),
    FaultKind.SENSOR: frozenset({FaultKind.SENSOR}),
}


@dataclass(frozen=True)
class Onsets:
    """DETECTED verdicts: one entry per onset, parallel arrays."""

    run: np.ndarray
    t_s: np.ndarray
    reporter: np.ndarray
    kind: np.ndarray  # FaultKind values
    peer: np.ndarray

    @staticmethod
    def empty() -> Onsets:
        z = np.zeros(0, dtype=np.int64)
        return Onsets(z, np.zeros(0), z, z, z)

    @staticmethod
    def concat(parts: Sequence[Onsets]) -> Onsets:
        if not parts:
            return Onsets.empty()
        return Onsets(*(np.concatenate([getattr(p, f) for p in parts])
                        for f in ("run", "t_s", "reporter", "kind", "peer")))

    def __len__(self) -> int:
        return int(self.run.shape[0])


def onsets_from_states(states: np.ndarray, t_s: np.ndarray, kind: FaultKind,
                       peers: np.ndarray | None = None) -> Onsets:
    """Flag states (K, R, N[, S]) -> onsets where a flag goes from off to on."""
    prev = np.zeros_like(states[:1])
    rising = states & ~np.concatenate([prev, states[:-1]], axis=0)
    idx = np.nonzero(rising)
    k, r, n = idx[0], idx[1], idx[2]
    peer = peers[n, idx[3]] if peers is not None else np.zeros_like(n)
    return Onsets(r.astype(np.int64), t_s[k], (n + 1).astype(np.int64),
                  np.full(k.shape, int(kind)), peer.astype(np.int64))


def side_peers(n: int, graph: Graph | None = None) -> np.ndarray:
    """(N, D) ids of each follower's neighbours in slot order (the ring's: left, right);
    0 in a slot a follower of a smaller degree does not use."""
    g = graph if graph is not None else build(TopologySpec(), n)
    out = np.zeros((n, g.degree()), dtype=np.int64)
    for i in range(n):
        nb = g.neighbours(i + 1)
        out[i, :len(nb)] = nb
    return out


def grace_s(dt_s: float, loc_timeout_s: float, cn_timeout_s: float, window: int) -> float:
    """How long after a fault ends a flag still counts as its answer."""
    return max(loc_timeout_s, cn_timeout_s) + window * dt_s + dt_s


def _matching(label: FaultLabel, onsets: Onsets, grace: float) -> np.ndarray:
    """Which onsets answer this fault: compatible kind, right reporter (and peer), in time."""
    kinds = [int(v) for v, labels in COMPATIBLE.items() if label.kind in labels]
    mask = np.isin(onsets.kind, kinds)
    mask &= (onsets.t_s >= label.onset_s - 1e-9) & (onsets.t_s <= label.end_s + grace)
    if label.type == "cn":
        pair = np.zeros_like(mask)
        for reporter, peer in label.reporters(0):
            pair |= (onsets.reporter == reporter) & (onsets.peer == peer)
        return mask & pair
    return mask & np.isin(onsets.reporter, label.uavs)


def score_fdi(onsets: Onsets, labels: Sequence[FaultLabel], runs: int, n: int, steps: int,
              grace: float) -> dict:
    """Per fault: detection, delay and isolation over runs; false alarms per 10k node-steps."""
    matched = np.zeros(len(onsets), dtype=bool)
    for label in labels:
        matched |= _matching(label, onsets, grace)
    faults = []
    for label in labels:
        faults.append(_score_label(label, onsets, runs, n, grace))
    # TRACK verdicts (lost track, re-initialised) answer no fault label: scored under tracking
    false = ~matched & np.isin(onsets.kind, [int(k) for k in COMPATIBLE])
    by_kind = {
        k.name: float(np.sum(false & (onsets.kind == int(k))) / (runs * n * steps) * 1e4)
        for k in (FaultKind.LOC, FaultKind.CN, FaultKind.SENSOR)
    }
    return {
        "false_alarms_per_10k_steps": float(false.sum() / (runs * n * steps) * 1e4),
        "false_alarms_by_kind_per_10k_steps": by_kind,
        "faults": faults,
    }


def _verdict_kind_for(label: FaultLabel) -> FaultKind:
    return FaultKind.LOC if label.kind is FaultKind.INTERMITTENT else label.kind


def _score_label(label: FaultLabel, onsets: Onsets, runs: int, n: int, grace: float) -> dict:
    vkind = int(_verdict_kind_for(label))
    pairs = label.reporters(n)
    delays = np.full(runs, np.nan)
    isolated = np.zeros(runs, dtype=bool)
    window = (onsets.t_s >= label.onset_s - 1e-9) & (onsets.t_s <= label.end_s + grace)
    sel = window & (onsets.kind == vkind)
    for r in range(runs):
        mine = sel & (onsets.run == r)
        worst = 0.0
        ok = True
        for reporter, peer in pairs:
            hit = mine & (onsets.reporter == reporter)
            if label.type == "cn":
                hit &= onsets.peer == peer
            if not hit.any():
                ok = False
                break
            worst = max(worst, float(onsets.t_s[hit].min()) - label.onset_s)
        if ok:
            delays[r] = max(worst, 0.0)
            # Isolated: nobody else blamed for the same kind from onset to 1 s past detection.
            until = label.onset_s + delays[r] + ISOLATION_HORIZON_S
            others = mine & ~np.isin(onsets.reporter, [p[0] for p in pairs])
            isolated[r] = not (others & (onsets.t_s <= until + 1e-9)).any()
    detected = ~np.isnan(delays)
    return {
        "uav": label.uavs[0] if len(label.uavs) == 1 else list(label.uavs),
        "type": label.type,
        "kind": label.kind.name,
        "onset_s": label.onset_s,
        "end_s": None if math.isinf(label.end_s) else label.end_s,
        "reporters": [list(p) for p in pairs],
        "detected_fraction": float(detected.mean()) if runs else 0.0,
        "detected_within_1s_fraction": float(np.mean(detected & (np.nan_to_num(delays, nan=9e9)
                                                                  <= 1.0 + 1e-9))),
        "median_delay_s": float(np.median(delays[detected])) if detected.any() else None,
        "p95_delay_s": float(np.percentile(delays[detected], 95)) if detected.any() else None,
        "isolated_fraction": float(isolated.mean()) if runs else 0.0,
    }


def nanmean(a: np.ndarray, axis: int | tuple[int, ...] | None = None) -> np.ndarray:
    """Mean over the samples present; NaN (without a warning) where there are none."""
    present = np.sum(~np.isnan(a), axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(present > 0, np.nansum(a, axis=axis) / np.maximum(present, 1), np.nan)


def rmse(err2: np.ndarray, axis: int | tuple[int, ...] | None = None) -> np.ndarray:
    """Root of the mean over the samples present (NaN marks a missing one)."""
    return np.sqrt(nanmean(err2, axis=axis))


def score_tracking(err2: np.ndarray, nees: np.ndarray, meas_err2: np.ndarray,
                   central_err2: np.ndarray, window: np.ndarray) -> dict:
    """err2, nees, meas_err2: (K, R, N); central_err2: (K, R); window: (K,) bool."""
    e = err2[window]
    n_uav = e.shape[-1]
    per_est = rmse(e, axis=(0, 1))
    per_meas = rmse(meas_err2[window], axis=(0, 1))
    w_nees = nees[window]
    per_nees = nanmean(w_nees, axis=(0, 1))
    central = float(rmse(central_err2[window]))
    checks = [check_nees(w_nees[:, :, i]) for i in range(n_uav)]
    uavs = [
        {
            "id": i + 1,
            "rmse_measurement_m": _finite_or_none(per_meas[i]),
            "rmse_estimate_m": _finite_or_none(per_est[i]),
            "nees": _finite_or_none(per_nees[i]),
            **_nees_fields(checks[i]),
            "ratio_to_centralized": (float(per_est[i] / central)
                                     if central > 0 and np.isfinite(per_est[i]) else None),
        }
        for i in range(n_uav)
    ]
    mean_rmse = float(np.nanmean(per_est)) if np.isfinite(per_est).any() else math.nan
    return {
        "uavs": uavs,
        "mean": {
            "rmse_estimate_m": mean_rmse,
            "rmse_measurement_m": _finite_or_none(np.nanmean(per_meas)),
            "nees": _finite_or_none(float(np.nanmean(per_nees)) if np.isfinite(per_nees).any()
                                    else math.nan),
            "ratio_to_centralized": mean_rmse / central if central > 0 else None,
            "nees_inconsistent_uavs": [u["id"] for u in uavs if u["nees_consistent"] is False],
            "worst_ratio_to_centralized": (float(np.nanmax(per_est) / central)
                                           if central > 0 and np.isfinite(per_est).any()
                                           else None),
        },
        "centralized": {"rmse_m": central},
    }


def _nees_fields(check: NeesCheck | None) -> dict:
    """A follower's NEES against its 99 % interval (fleettrack.evaluation.consistency);
    nulls when it has no NEES sample in the window."""
    if check is None:
        return {"nees_interval": None, "nees_consistent": None, "nees_effective_samples": None}
    return {"nees_interval": [check.lo, check.hi], "nees_consistent": check.consistent,
            "nees_effective_samples": check.effective_samples}


def _finite_or_none(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


LOST_TRACK_SIGMAS = 5.0
"""A follower has lost the target when its error exceeds this many sensor sigmas ..."""
LOST_TRACK_S = 2.0
"""... for longer than this."""
TRACKING_FROM_S = 5.0
"""The first seconds of a run (the fleet converging from its prior) are not judged."""


def score_target(err2: np.ndarray, t_s: np.ndarray, scored: np.ndarray, sigma_m: float,
                 dt_s: float, reinit: np.ndarray | None = None) -> dict:
    """Error against the target itself, run by run: did any follower lose it?

    err2 (K, R, N) squared 2-D errors of the published estimates against the truth
    (NaN: no estimate); scored (K,) steps that count (the truth is known there: not in
    an observation or fix gap). Judged from `TRACKING_FROM_S` on. A lost-track episode
    is a stretch of judged steps with error > `LOST_TRACK_SIGMAS` sigma; a run lost the
    target when any follower's episode lasted longer than `LOST_TRACK_S`.
    """
    judged = scored & (t_s >= TRACKING_FROM_S - 1e-9)
    limit = LOST_TRACK_SIGMAS * sigma_m
    K, R, N = err2.shape
    out: dict = {"threshold_m": limit, "judged_from_s": TRACKING_FROM_S,
                 "lost_after_s": LOST_TRACK_S}
    e2 = err2[judged]
    present = ~np.isnan(e2)
    out["max_error_m"] = float(np.sqrt(np.max(e2[present]))) if present.any() else None
    bad = np.zeros((K, R, N), dtype=bool)
    with np.errstate(invalid="ignore"):
        bad[judged] = e2 > limit * limit
    n_judged = int(present.sum())
    out["lost_track_fraction"] = float(bad.sum() / n_judged) if n_judged else 0.0
    # episodes: rising and falling edges along time, per (run, follower)
    pad = np.zeros((1, R, N), dtype=bool)
    edges = np.diff(np.concatenate([pad, bad, pad]).astype(np.int8), axis=0)
    starts = np.argwhere(edges == 1)  # (k, r, n)
    ends = np.argwhere(edges == -1)
    order_s = np.lexsort((starts[:, 0], starts[:, 2], starts[:, 1]))
    order_e = np.lexsort((ends[:, 0], ends[:, 2], ends[:, 1]))
    starts, ends = starts[order_s], ends[order_e]
    lengths_s = (ends[:, 0] - starts[:, 0]) * dt_s
    lost = lengths_s > LOST_TRACK_S + 1e-9
    out["lost_track_runs"] = int(np.unique(starts[lost, 1]).size)
    out["lost_track_episodes"] = int(starts.shape[0])
    out["recovery_s"] = float(np.median(lengths_s)) if lengths_s.size else None
    in_window = t_s >= TRACKING_FROM_S - 1e-9
    out["unscored_s"] = float(np.sum(in_window & ~scored) * dt_s)
    out["unscored_fraction"] = (float(np.sum(in_window & ~scored) / np.sum(in_window))
                                if in_window.any() else 0.0)
    if reinit is not None:  # (K, R, N) a follower re-initialised its track this step
        out["reinitialisations"] = int(reinit.sum())
        out["reinitialisations_per_10k_steps"] = float(reinit.sum() / reinit.size * 1e4)
        out["reinitialised_runs"] = int(reinit.any(axis=(0, 2)).sum())
    out["good"] = bool(out["lost_track_runs"] == 0 and out["max_error_m"] is not None
                       and out["max_error_m"] < limit)
    return out


def in_intervals(t_s: np.ndarray, intervals: Sequence[tuple[float, float]]) -> np.ndarray:
    """(K,) bool: t inside any [start, end)."""
    out = np.zeros(t_s.shape, dtype=bool)
    for a, b in intervals:
        out |= (t_s >= a - 1e-9) & (t_s < b - 1e-9)
    return out
