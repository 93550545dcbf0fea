"""Which cells go into which task: guided chunks of whole cells.

A task is a group of whole cells. A cell runs as one `evaluate(scenario, runs,
seed)` call, exactly what `fleettrack montecarlo` does, so its figures are those
of montecarlo to the last bit whichever worker runs it. (The runs of one cell
could be split too: each run draws from its own child of SeedSequence(seed),
and the batch engine is elementwise across runs; but the scores average over
all runs at once, so the parts would have to ship their per-step arrays back
to be scored together. Cells are what sweeps have many of, so tasks stay
whole cells.)

Chunks follow guided self-scheduling: each task takes about the remaining
work divided by `2 * workers`, never more than `total / (tasks_per_worker *
workers)`, and at least one cell. Early tasks are big (little overhead),
the last ones single cells (no worker idles long at the end), and a killed
worker loses at most one task's worth of compute, which runs again elsewhere.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from fleettrack.scenario import Scenario


def fusion_stages(scenario: Scenario) -> int:
    """Filter-sized stages of the fusion rule per follower and step: the rule's
    `filter_stages` (icf, relay, lagsum), else an update and a fusion (ci, local)."""
    stages = getattr(scenario.fusion.kind, "filter_stages", None)
    if stages is None:
        return 2
    return int(stages(scenario.graph.hops(), scenario.fusion.rounds, scenario.fusion.lags))


def cell_cost(scenario: Scenario, runs: int) -> float:
    """Relative compute of one cell: runs x steps x followers x fusion stages x passes."""
    passes = 2 if any(f.kind.name == "SENSOR" for f in scenario.faults) else 1
    stages = fusion_stages(scenario)
    return float(runs * scenario.steps * scenario.n_uavs * stages * passes)


def chunk(costs: Sequence[float], workers: int, tasks_per_worker: int = 8) -> list[range]:
    """Split cells 0..len(costs)-1 into contiguous ranges (tasks), guided by their costs."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if tasks_per_worker < 1:
        raise ValueError(f"tasks_per_worker must be >= 1, got {tasks_per_worker}")
    n = len(costs)
    if any(c < 0 or not math.isfinite(c) for c in costs):
        raise ValueError("cell costs must be finite and >= 0")
    total = float(sum(costs))
    cap = total / (tasks_per_worker * workers)
    out: list[range] = []
    start = 0
    remaining = total
    while start < n:
        goal = min(remaining / (2 * workers), cap)
        stop, acc = start, 0.0
        while stop < n and (stop == start or acc + costs[stop] <= goal + 1e-9 * total):
            acc += costs[stop]
            stop += 1
        out.append(range(start, stop))
        remaining -= acc
        start = stop
    return out
