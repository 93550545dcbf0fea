"""A flown multi-target run scored from its tlog: GOSPA, id switches, the fleet's agreement.

`load_targets_run(path)` reads what the simulator recorded (each present target's
FLEET_TARGET_TRUTH, with its id) and what each follower published (its stage-255
FLEET_TRACK set: the fused confirmed tracks under their fleet ids, parts joined), and
the scenario from the run header. `score_targets_run(run)` scores it with the Monte
Carlo's functions (`multitarget.gospa`, `trackids.id_switches`, `trackids.id_agreement`):
per follower, RMS GOSPA over the steps (c, p of `[targets]`, alpha = 2) and each part's
mean per step, in m^p, as `evaluation.mtt` reports them; a step a follower published
nothing for counts every present target missed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fleettrack.core.multitarget.types import Track
from fleettrack.core.types import FINAL_STAGE
from fleettrack.evaluation.multitarget import gospa
from fleettrack.evaluation.runlog import DIALECT, RunLogError, run_header, scenario_from_header
from fleettrack.evaluation.trackids import Labelled, id_agreement, id_switches
from fleettrack.mavlink import ids, tracks_wire
from fleettrack.scenario import Scenario
from fleettrack.tlog.reader import iter_tlog


@dataclass(frozen=True, eq=False)
class TargetsRun:
    """`truth[k]`: {target id: state (4,)} at step index k (t = (k + 1) dt);
    `tracks[(k, uav)]`: that follower's published tracks; `bytes_sent[uav]`: the
    FLEET_TRACK bytes it sent (rounds and published sets, frames as recorded)."""

    scenario: Scenario
    truth: dict[int, dict[int, Any]]
    tracks: dict[tuple[int, int], list[Track]]
    bytes_sent: dict[int, int]
    malformed: int


def _header_chunk(m: Any, chunks: dict[int, bytes]) -> None:
    if m.id == ids.RUN_INFO_STATUSTEXT_ID and m.get_srcSystem() == ids.GROUND_SYSTEM:
        text = m.text if isinstance(m.text, bytes) else str(m.text).encode()
        chunks[m.chunk_seq] = text.rstrip(b"\0")


def recorded_scenario(path: str | Path) -> Scenario:
    """The scenario of a run, from its header (written before the first step's truth)."""
    chunks: dict[int, bytes] = {}
    for rec in iter_tlog(path, dialect=DIALECT):
        m = rec.msg
        if m is None:
            continue
        if m.get_type() == "STATUSTEXT":
            _header_chunk(m, chunks)
        elif m.get_type() in ("FLEET_TRUTH", "FLEET_TARGET_TRUTH"):
            break
    return scenario_from_header(run_header(chunks))


def load_targets_run(path: str | Path, scenario: Scenario | None = None) -> TargetsRun:
    chunks: dict[int, bytes] = {}
    truth_at: dict[int, dict[int, Any]] = {}
    parts: dict[tuple[int, int], dict[int, Any]] = {}
    sent: dict[int, int] = {}
    for rec in iter_tlog(path, dialect=DIALECT):
        m = rec.msg
        if m is None:
            continue
        name = m.get_type()
        if name == "STATUSTEXT":
            _header_chunk(m, chunks)
        elif name == "FLEET_TARGET_TRUTH":
            t_s, tid, x = tracks_wire.target_truth_of(m)
            truth_at.setdefault(m.time_usec, {})[tid] = x
        elif name == "FLEET_TRACK" and m.get_srcComponent() == ids.COMPANION_COMPONENT:
            sent[m.uav_id] = sent.get(m.uav_id, 0) + len(rec.raw)
            if m.stage == FINAL_STAGE:
                parts.setdefault((m.time_usec, m.uav_id), {})[m.part] = m
    if scenario is None:
        scenario = scenario_from_header(run_header(chunks))
    if scenario.targets is None:
        raise RunLogError(f"{path}: the run's scenario has no [targets] section")
    dt = scenario.dt_s
    truth = {round(t_us / 1e6 / dt) - 1: v for t_us, v in truth_at.items()}
    tracks: dict[tuple[int, int], list[Track]] = {}
    malformed = 0
    for (_, uav), got in parts.items():
        whole = [got[i] for i in sorted(got)]
        try:
            if len(whole) != whole[0].parts:
                raise ValueError("parts missing")
            _, t_s, tr = tracks_wire.published_from_parts(whole)
        except ValueError:
            malformed += 1
            continue
        tracks[(round(t_s / dt) - 1, uav)] = tr
    return TargetsRun(scenario, truth, tracks, sent, malformed)


def score_targets_run(run: TargetsRun) -> dict[str, Any]:
    spec = run.scenario.targets
    assert spec is not None
    c, p = spec.gospa_c, spec.gospa_p
    steps = sorted(run.truth)
    N = run.scenario.n_uavs
    truths = [Labelled(np.array([x[:2] for x in run.truth[k].values()]).reshape(-1, 2),
                       list(run.truth[k])) for k in steps]
    fleet: list[list[Labelled]] = []
    per: list[dict[str, Any]] = []
    d2_all: list[float] = []
    for uav in range(1, N + 1):
        est = []
        d2, loc, miss, false = [], [], [], []
        for k, truth in zip(steps, truths, strict=True):
            tr = run.tracks.get((k, uav), [])
            Y = np.array([t.position for t in tr]).reshape(-1, 2)
            est.append(Labelled(Y, [t.track_id for t in tr]))
            g = gospa(np.asarray(truth.positions), Y, c, p)
            d2.append(g.distance**2)
            loc.append(g.localisation)
            miss.append(g.missed)
            false.append(g.false)
        fleet.append(est)
        d2_all += d2
        published = sum((k, uav) in run.tracks for k in steps)
        per.append({
            "uav": uav, "steps_published": published,
            "rms_gospa": math.sqrt(float(np.mean(d2))) if d2 else math.nan,
            "localisation": float(np.mean(loc)) if loc else math.nan,
            "missed": float(np.mean(miss)) if miss else math.nan,
            "false": float(np.mean(false)) if false else math.nan,
            "id_switches": id_switches(truths, est, c),
            "bytes_sent": run.bytes_sent.get(uav, 0),
        })
    return {
        "scenario": run.scenario.name, "targets": spec.count, "steps": len(steps),
        "gospa_c": c, "gospa_p": p,
        "rms_gospa": math.sqrt(float(np.mean(d2_all))) if d2_all else math.nan,
        "worst_rms_gospa": max((f["rms_gospa"] for f in per), default=math.nan),
        "id_agreement": id_agreement(truths, fleet, c),
        "malformed_sets": run.malformed,
        "per_follower": per,
    }
