"""Monte Carlo of a `[targets]` scenario: local, centralized and fleet trackers, GOSPA.

For each run of the world (`mtworld`), every follower runs its own tracker on its own
scans (local), one tracker runs on all N followers' scans of each step (centralized: the
same tracker, its step holding N scans of one instant), and, given a `rule`, the fleet's
fusion of tracks runs on the followers' trackers after each step. After each step the
confirmed tracks' positions are scored against the present targets with GOSPA (c, p,
alpha = 2; `evaluation.multitarget.gospa`), its localisation, missed and false parts
kept. The figures: RMS GOSPA, sqrt(mean over runs and steps of GOSPA^2), per follower
and for the centralized tracker, and each part's mean per step. Track-id switches are
counted too: a target whose GOSPA-assigned track id differs from the id last assigned
to it (its last step with an assigned track) is one switch.

`rule` is the hook of the fleet fusion: a callable that, given the scenario and the
run's N trackers (follower 1 first), returns a `TrackFusion`, whose `step(t_s)` runs
after the trackers' step and returns each follower's fused tracks (a sequence of
`Track`s per follower: their positions are scored, as "fleet").
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from fleettrack.core.multitarget.tracker import Tracker
from fleettrack.core.multitarget.types import Scan, Track, TrackStatus
from fleettrack.evaluation.mtworld import Truth, generate, truth
from fleettrack.evaluation.multitarget import GOSPA, gospa
from fleettrack.scenario import Scenario
from fleettrack.scenario.mtlive import FOLLOWER_ID_SPAN

PARTS = ("distance2", "localisation", "missed", "false")
"""What is kept of each GOSPA: its square and its three parts (distance^p)."""
CHUNK_RUNS = 20
"""Runs drawn at a time (a world holds every scan of its runs)."""


class TrackFusion(Protocol):
    """The fleet's fusion of tracks over one run (the `rule` hook's product)."""

    def step(self, t_s: float, scans: Sequence[Scan]) -> Sequence[Sequence[Track]]:
        """The step of `t_s`, `scans` each follower's scan (follower 1 first; the fusion
        steps its trackers on them): each follower's tracks, in that order."""
        ...


FleetRule = Callable[[Scenario, Sequence[Tracker]], TrackFusion]


class _Scorer:
    """GOSPA of one tracker's steps, and its id switches (`last`: per target, the id last
    assigned to it, -1 for none yet)."""

    def __init__(self, targets: int, c: float, p: float):
        self.last = np.full(targets, -1, dtype=np.int64)
        self.switches = 0
        self.c, self.p = c, p

    def __call__(self, target_ids: np.ndarray, X: np.ndarray, track_ids: np.ndarray,
                 Y: np.ndarray | None, g: GOSPA | None = None) -> tuple[float, ...]:
        """Score estimates Y (or their GOSPA `g` against X, computed already)."""
        if g is None:
            assert Y is not None
            g = gospa(X, Y, self.c, self.p)
        t, j = target_ids[g.truth_index], track_ids[g.estimate_index]
        was = self.last[t]
        self.switches += int(np.count_nonzero((was >= 0) & (was != j)))
        self.last[t] = j
        return g.distance**2, g.localisation, g.missed, g.false


def _confirmed(tracks: Sequence[Track]) -> tuple[np.ndarray, np.ndarray]:
    kept = [t for t in tracks if t.status is TrackStatus.CONFIRMED]
    ids = np.array([t.track_id for t in kept], dtype=np.int64)
    return ids, (np.array([t.position for t in kept]) if kept else np.zeros((0, 2)))


def simulate(scenario: Scenario, runs: int, seed: int, rule: FleetRule | None = None,
             central: bool = True, progress: Callable[[int, int], None] | None = None
             ) -> dict[str, np.ndarray]:
    """Per run, step and follower, GOSPA^2 and its parts: "local" (runs, K, N, 4),
    "central" (runs, K, 4), "fleet" (runs, K, N, 4) with a rule; and the id switches
    per run (and follower): "local_switches" (runs, N), "central_switches" (runs,),
    "fleet_switches" (runs, N). `progress(runs done, runs)`."""
    spec = scenario.targets
    if spec is None:
        raise ValueError(f"{scenario.name}: no [targets] section")
    paths: Truth = truth(scenario)
    K, N = scenario.steps, scenario.n_uavs
    c, p = spec.gospa_c, spec.gospa_p
    out = {"local": np.zeros((runs, K, N, 4)), "local_switches": np.zeros((runs, N))}
    if central:
        out["central"] = np.zeros((runs, K, 4))
        out["central_switches"] = np.zeros(runs)
    if rule is not None:
        out["fleet"] = np.zeros((runs, K, N, 4))
        out["fleet_switches"] = np.zeros((runs, N))
    truths = [paths.at(k) for k in range(K)]
    n_targets = paths.present.shape[1]
    for first in range(0, runs, CHUNK_RUNS):
        n_runs = min(CHUNK_RUNS, runs - first)
        world = generate(scenario, n_runs, seed, first_run=first, paths=paths)
        for r in range(n_runs):
            trackers = [Tracker(spec.tracker_config(first_id=(i + 1) * FOLLOWER_ID_SPAN))
                        for i in range(N)]
            centre = Tracker(spec.tracker_config(first_id=0)) if central else None
            # The fleet's own trackers: a fusion that feeds its result back must not
            # change the local figures.
            fleet_trackers = [Tracker(spec.tracker_config(first_id=(i + 1) * FOLLOWER_ID_SPAN))
                              for i in range(N)] if rule is not None else []
            fusion = rule(scenario, fleet_trackers) if rule is not None else None
            local = [_Scorer(n_targets, c, p) for _ in range(N)]
            central_score = _Scorer(n_targets, c, p)
            fleet = [_Scorer(n_targets, c, p) for _ in range(N)]
            for k in range(K):
                scans = world.scans(r, k)
                ids, X = truths[k]
                for i, tr in enumerate(trackers):
                    tr.step([scans[i]])
                    out["local"][first + r, k, i] = local[i](
                        ids, X, tr.ids[tr.confirmed], tr.confirmed_positions())
                if centre is not None:
                    centre.step(scans)
                    out["central"][first + r, k] = central_score(
                        ids, X, centre.ids[centre.confirmed], centre.confirmed_positions())
                if fusion is not None:
                    fused = fusion.step(float(paths.t_s[k]), scans)
                    # followers that share a picture (one tuple) share its GOSPA
                    scored: dict[int, tuple[np.ndarray, GOSPA]] = {}
                    for i in range(N):
                        key = id(fused[i])
                        if key not in scored:
                            track_ids, Y = _confirmed(fused[i])
                            scored[key] = (track_ids, gospa(X, Y, c, p))
                        track_ids, g = scored[key]
                        out["fleet"][first + r, k, i] = fleet[i](ids, X, track_ids, None, g)
            out["local_switches"][first + r] = [s.switches for s in local]
            if centre is not None:
                out["central_switches"][first + r] = central_score.switches
            if fusion is not None:
                out["fleet_switches"][first + r] = [s.switches for s in fleet]
            if progress is not None:
                progress(first + r + 1, runs)
    return out


def summarize(parts: np.ndarray, switches: np.ndarray) -> dict[str, Any]:
    """RMS GOSPA and the parts' means per step of (runs, K, [N,] 4) scores, and the id
    switches per run (runs, [N]): overall, and per follower where there are followers."""
    d2 = parts[..., 0]
    out: dict[str, Any] = {"rms_gospa": float(np.sqrt(d2.mean())),
                           "id_switches_per_run": float(switches.mean())}
    for j, name in enumerate(PARTS[1:], start=1):
        out[f"mean_{name}"] = float(parts[..., j].mean())
    if parts.ndim == 4:
        per = np.sqrt(d2.mean(axis=(0, 1)))
        out["rms_gospa_per_follower"] = [float(v) for v in per]
        out["rms_gospa_worst_follower"] = float(per.max())
    return out


def evaluate(scenario: Scenario, runs: int, seed: int, rule: FleetRule | None = None,
             progress: Callable[[str, int, int], None] | None = None) -> dict[str, Any]:
    """Simulate and score `runs` runs; the JSON-ready summary."""
    started = time.perf_counter()
    spec = scenario.targets
    if spec is None:
        raise ValueError(f"{scenario.name}: no [targets] section")

    def cb(done: int, total: int) -> None:
        if progress is not None:
            progress("tracking", done, total)

    scores = simulate(scenario, runs, seed, rule=rule, progress=cb)
    summary: dict[str, Any] = {
        "scenario": scenario.name, "scenario_file": scenario.path, "runs": runs,
        "seed": seed, "steps": scenario.steps, "dt_s": scenario.dt_s,
        "followers": scenario.n_uavs, "targets": spec.count, "layout": spec.layout,
        "tracker": spec.tracker, "p_detect": spec.p_detect,
        "clutter_rate": spec.clutter_rate,
        "gospa": {"c": spec.gospa_c, "p": spec.gospa_p, "alpha": 2.0},
        "local": summarize(scores["local"], scores["local_switches"]),
        "central": summarize(scores["central"], scores["central_switches"]),
    }
    local, centre = summary["local"]["rms_gospa"], summary["central"]["rms_gospa"]
    summary["local_over_central"] = local / centre if centre > 0 else float("inf")
    if "fleet" in scores:
        summary["fleet"] = summarize(scores["fleet"], scores["fleet_switches"])
        fleet = summary["fleet"]["rms_gospa_worst_follower"]
        summary["fleet_worst_over_central"] = fleet / centre if centre > 0 else float("inf")
    summary["seconds"] = time.perf_counter() - started
    return summary
