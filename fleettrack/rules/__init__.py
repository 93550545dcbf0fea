"""The fusion rules, one folder each, and the one registry every consumer reads. Pure.

A rule `NAME` is the folder `fleettrack/rules/NAME/` and its line in `RULES` below:
  - `core.py` (pure, the core's layer): the per-follower rule, `RULE`, an object of the
    `fleettrack.core.rules.FusionRule` interface, whose `name` is `NAME`;
  - `batch.py` (the evaluation layer): `BATCH`, its vectorized twin for the Monte Carlo
    engine (a `fleettrack.evaluation.batch_rules.BatchRule`), held to the core by
    tests/test_batch.py;
  - `wire.py` (the MAVLink layer), only for a rule whose round messages are not
    FLEET_ESTIMATEs: their parts, frames and assembly, declared as `WIRE` (a
    `fleettrack.mavlink.round_wire.RoundWire`: relay, lagsum).
The core reads `RULE` (`core.rules.FUSION_RULES`: the follower, the scenario check, the
CLI's choices), the batch engine `BATCH` (`evaluation.batch_rules.BATCH_RULES`), the
codec, companion and recorders `WIRE` (`mavlink.round_wire`). setup.py finds the folder
as a package. `local` is the template: copy its folder, rename, add its line.
"""

from __future__ import annotations

RULES: tuple[str, ...] = (
    "icf",
    "ci",
    "local",
    "relay",
    "lagsum",
)
"""Every rule's folder name, which is its scenario name (`[fusion] rule`)."""
