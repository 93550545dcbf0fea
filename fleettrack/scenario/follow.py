"""[follow]: what a companion flying `--guidance follow` sends its autopilot's follow mode.

    [follow]
    model = "adaptive-ca"   # the default: the follow feed (`core.follow_feed`)
    # model = "fleet"       # the fleet's own estimate, as it is fused

- `"adaptive-ca"`: the follow feed's adaptive constant-acceleration filter
  (`models.AdaptiveCA`) on what the fleet's estimate learns each step; FOLLOW_TARGET
  then carries an acceleration. No parameter: its levels span every target.
- `"fleet"`: the fused estimate itself (position and velocity only with the shipped
  models).

The table is read by the companion only; `montecarlo`, `score` and the simulator fly no
follow mode, so their figures do not depend on it.
"""

from __future__ import annotations

from fleettrack.scenario.table import Table

FOLLOW_MODELS = ("adaptive-ca", "fleet")
"""The follow feed's models, the default first."""


def parse_follow(table: Table) -> str:
    """The [follow] table -> the follow feed's model name (ScenarioError in one line)."""
    model = table.choice("model", FOLLOW_MODELS[0], FOLLOW_MODELS)
    table.check_unknown()
    return model
