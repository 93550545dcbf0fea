"""Parameter sweeps: grids of scenario variants, each cell a seeded Monte Carlo.

The pure parts (spec and cells, task plan, table, output directory, progress
numbers) live here without Dask; `fleettrack.sweep.cluster` is the Dask shell.
"""

from fleettrack.sweep.spec import (
    Axis,
    Cell,
    SweepError,
    SweepSpec,
    expand,
    load_sweep,
    parse_sweep,
    set_field,
)

__all__ = ["Axis", "Cell", "SweepError", "SweepSpec", "expand", "load_sweep", "parse_sweep",
           "set_field"]
