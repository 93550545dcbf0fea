"""What a worker runs: whole cells through montecarlo's `evaluate`, nothing else.

Imported by the Dask workers by name, so it must stay importable without Dask
and hold no state: the same payload gives the same figures on any worker.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.runtime import small_pages
from fleettrack.sweep.spec import scenario_of

CellPayload = tuple[int, dict[str, Any], str]  # (cell index, scenario TOML data, name)


def run_cells(cells: Sequence[CellPayload], runs: int, seed: int
              ) -> list[tuple[int, dict[str, Any], int]]:
    """[(cell index, montecarlo summary, worker pid)] for each cell, in order."""
    out = []
    with small_pages():
        for index, data, name in cells:
            summary = evaluate(scenario_of(data, name), runs, seed)
            out.append((index, summary, os.getpid()))
    return out


def ready() -> int:
    """Run on every worker before the sweep: importing this module loads the engine once
    (a second or two on a busy machine), outside the timed sweep, and fails early where
    fleettrack is missing."""
    return os.getpid()
