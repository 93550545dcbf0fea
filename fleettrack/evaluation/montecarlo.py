"""Monte Carlo evaluation of a scenario: N seeded runs through the vectorized core."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from fleettrack.core.types import FaultKind
from fleettrack.evaluation import metrics
from fleettrack.evaluation.batch import (
    RADIO_COUNTS,
    BatchResult,
    empty_result,
    run_batch,
    unsupported,
)
from fleettrack.evaluation.batch_rules import BATCH_RULES
from fleettrack.scenario import Scenario
from fleettrack.scenario.world import World, generate

CHUNK_NODE_STEPS = 4_000_000
"""Runs are simulated in chunks of about this many follower-steps (runs x followers x
steps), and only the per-step scores are kept: the memory stays bounded (a World and the
engine's working arrays for one chunk) whatever the number of runs (a rule's mirror may
ask for larger chunks: `BatchRule.chunk_scale`). Each run is drawn
from its own seed (`generate(first_run=...)`), so chunking changes no figure (the relay
rule's only by rounding, about 1e-15, where its runs' links differ: `RelayBatch._known`)."""


@dataclass(frozen=True)
class Runs:
    """What scoring reads of a World: its scenario, step times, fault labels and size."""

    scenario: Scenario
    t_s: np.ndarray
    labels: tuple
    runs: int
    steps: int


def chunked(scenario: Scenario, runs: int, seed: int, truth: np.ndarray | None,
            progress: Callable[[int], None] | None) -> tuple[Runs, BatchResult]:
    """All runs through the batch engine chunk by chunk (`CHUNK_NODE_STEPS`), results
    joined along the run axis; `progress(steps done)` counts all chunks as one pass."""
    per_run = max(1, scenario.n_uavs * scenario.steps)
    budget = CHUNK_NODE_STEPS * BATCH_RULES[scenario.fusion.rule].chunk_scale
    size = max(1, min(runs, budget // per_run))
    # every chunk writes its scores straight into its runs' slice of the whole
    full = empty_result(scenario.steps, runs, scenario.n_uavs, scenario.graph.degree(),
                        radio=scenario.radio is not None)
    world: World | None = None
    for first in range(0, runs, size):
        n = min(size, runs - first)
        world = generate(scenario, n, seed, first_run=first, truth=truth)
        K = scenario.steps

        def cb(steps: int, first: int = first, n: int = n, K: int = K) -> None:
            if progress is not None:  # all chunks as one pass of K steps
                progress((first * K + steps * n) // runs)

        view = replace(full, **{f.name: getattr(full, f.name)[:, first:first + n]
                                for f in fields(BatchResult)
                                if getattr(full, f.name) is not None})
        run_batch(world, progress=cb if progress is not None else None, out=view)
    assert world is not None
    return Runs(scenario, world.t_s, world.labels, runs, world.steps), full


def onsets_of(result: BatchResult, world: World | Runs) -> metrics.Onsets:
    t = world.t_s
    peers = metrics.side_peers(world.scenario.n_uavs, world.scenario.graph)
    return metrics.Onsets.concat([
        metrics.onsets_from_states(result.loc, t, FaultKind.LOC),
        metrics.onsets_from_states(result.cn, t, FaultKind.CN, peers),
        metrics.onsets_from_states(result.sensor, t, FaultKind.SENSOR),
    ])


def unscored(world: World | Runs, truth_gaps_s: tuple[tuple[float, float], ...] = ()) -> np.ndarray:
    """(K,) steps left out of every score: observation gaps (no follower sees the target)
    and a capture's fix gaps (its truth there is interpolated, not known)."""
    gaps = tuple(world.scenario.sensor.gaps_s) + tuple(truth_gaps_s)
    return metrics.in_intervals(world.t_s, gaps)


def score_world(world: World | Runs, result: BatchResult,
                truth_gaps_s: tuple[tuple[float, float], ...] = ()) -> dict:
    sc = world.scenario
    skip = unscored(world, truth_gaps_s)
    window = (world.t_s >= sc.score_from_s - 1e-9) & ~skip
    out = metrics.score_tracking(result.err2, result.nees, result.meas_err2,
                                 result.central_err2, window)
    out["tracking"] = metrics.score_target(result.err2, world.t_s, ~skip, sc.sensor.sigma_m,
                                           sc.dt_s, result.reinit)
    grace = metrics.grace_s(sc.dt_s, sc.fdi.loc_timeout_s, sc.fdi.cn_timeout_s, sc.fdi.window)
    out["fdi"] = metrics.score_fdi(onsets_of(result, world), world.labels, world.runs,
                                   sc.n_uavs, world.steps, grace)
    return out


def radio_summary(scenario: Scenario, counts: np.ndarray) -> dict:
    """The radio's figures over all runs (`batch.RADIO_COUNTS`): bytes/s each follower
    sent (mean over runs, then its mean and largest over the fleet), per link, and every
    message dropped or late."""
    assert scenario.radio is not None
    c = dict(zip(RADIO_COUNTS, counts, strict=True))
    runs = counts.shape[1]
    duration = scenario.steps * scenario.dt_s
    per_follower = c["bytes"].mean(axis=0) / duration  # (N,) bytes/s
    degrees = np.array([len(scenario.graph.neighbours(i))
                        for i in range(1, scenario.n_uavs + 1)])
    # every link carries each message of its sender (link: a copy each; shared: one
    # broadcast, heard on each); on the air, a copy per link or one broadcast
    on_air = per_follower * (degrees if scenario.radio.channel == "link" else 1)
    steps = scenario.steps
    total = {k: int(v.sum()) for k, v in c.items() if k != "bytes"}
    return {
        "spec": asdict(scenario.radio),
        "bytes_per_follower_per_step": float(c["bytes"].sum() / (runs * steps
                                                                  * scenario.n_uavs)),
        "bytes_per_s_per_follower": {"mean": float(per_follower.mean()),
                                     "max": float(per_follower.max())},
        "bytes_per_s_per_link": {"mean": float(per_follower.mean()),
                                 "max": float(per_follower.max())},
        "bytes_per_s_on_air": float(on_air.sum()),
        "messages": total["messages"],
        "queue_drops": total["queue"],
        "late": total["late"],
        "link_lost": total["lost"],
        "dropped_or_late_fraction": float((total["queue"] + total["late"])
                                          / max(1, total["messages"])),
    }


def evaluate(scenario: Scenario, runs: int, seed: int,
             progress: Callable[[str, int, int], None] | None = None,
             truth: np.ndarray | None = None,
             truth_gaps_s: tuple[tuple[float, float], ...] = ()) -> dict:
    """Simulate `runs` runs and score them; returns the JSON-ready summary. `truth` replaces
    the target path (a capture's), `truth_gaps_s` are its fix gaps (left out of the score)."""
    why = unsupported(scenario)
    if why is not None:
        raise ValueError(why)
    started = time.perf_counter()
    steps = scenario.steps
    sensor_faults = [f for f in scenario.faults if f.kind is FaultKind.SENSOR]
    phases = 2 if sensor_faults else 1
    total = phases * steps

    def step_cb(offset: int) -> Callable[[int], None] | None:
        if progress is None:
            return None
        return lambda done: progress("simulating", offset + done, total)

    world, result = chunked(scenario, runs, seed, truth, step_cb(0))
    summary = {
        "scenario": scenario.name,
        "scenario_file": scenario.path,
        "runs": runs,
        "seed": seed,
        "steps": steps,
        "dt_s": scenario.dt_s,
        "score_window_s": [scenario.score_from_s, scenario.duration_s],
        "fusion": {"rule": scenario.fusion.rule, "iterations": scenario.fusion.iterations,
                   "rounds": scenario.fusion.rounds, "encoding": scenario.fusion.encoding,
                   "budget": None if scenario.budget is None else asdict(scenario.budget),
                   **({"lags": scenario.fusion.lags} if scenario.fusion.lags else {})},
        "fdi_config": asdict(scenario.fdi),
        **score_world(world, result, truth_gaps_s),
    }
    if result.radio is not None:
        summary["radio"] = radio_summary(scenario, result.radio)
    if sensor_faults:
        # Same seeds without the faults: the yardstick for "RMSE after isolation".
        _, clean = chunked(scenario.without_faults(), runs, seed, truth, step_cb(steps))
        for entry, fault in zip(summary["fdi"]["faults"][:len(scenario.faults)], scenario.faults,
                                strict=True):
            if fault.kind is not FaultKind.SENSOR:
                continue
            after = ((world.t_s >= fault.start_s + 1.0) & (world.t_s < fault.end_s)
                     & ~unscored(world, truth_gaps_s))
            entry["rmse_after_isolation_m"] = float(metrics.rmse(result.err2[after]))
            entry["fault_free_rmse_m"] = float(metrics.rmse(clean.err2[after]))
            entry["after_isolation_ratio_to_fault_free"] = (
                entry["rmse_after_isolation_m"] / entry["fault_free_rmse_m"]
            )
    summary["seconds"] = time.perf_counter() - started
    return summary
