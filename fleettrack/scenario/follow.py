"""[follow]: what a companion flying `--guidance follow` sends and sets for its
autopilot's follow mode.

    [follow]
    model = "adaptive-ca"   # the default: the follow feed (`core.follow_feed`)
    # model = "fleet"       # the fleet's own estimate, as it is fused
    # accel_ne_mps2 = 5.0   # FOLL_ACCEL_NE and FOLL_JERK_NE, set at bring-up (both or
    # jerk_ne_mps3 = 20.0   # neither; unset: the autopilot's own)

- `"adaptive-ca"`: the follow feed's adaptive constant-acceleration filter
  (`models.AdaptiveCA`) on what the fleet's estimate learns each step; FOLLOW_TARGET
  then carries an acceleration. No parameter: its levels span every target.
- `"fleet"`: the fused estimate itself (position and velocity only with the shipped
  models).
- `accel_ne_mps2`, `jerk_ne_mps3`: AP_Follow's kinematic shaping limits, in their
  ranges (0-5 m/s^2, 0-20 m/s^3; 0 turns the shaping off). Only ArduPilot versions with
  the shaping have these parameters, and the bring-up waits for every parameter's
  echo, so they are set only when named (docs/follow-mode.md).

The table is read by the companion only; `montecarlo`, `score` and the simulator fly no
follow mode from it, so their figures do not depend on it.
"""

from __future__ import annotations

from dataclasses import dataclass

from fleettrack.scenario.table import ScenarioError, Table

FOLLOW_MODELS = ("adaptive-ca", "fleet")
"""The follow feed's models, the default first."""
FOLL_ACCEL_NE_MAX = 5.0
"""FOLL_ACCEL_NE's range top (m/s^2), as AP_Follow declares it."""
FOLL_JERK_NE_MAX = 20.0
"""FOLL_JERK_NE's range top (m/s^3)."""


@dataclass(frozen=True, slots=True)
class FollowSpec:
    model: str = FOLLOW_MODELS[0]
    shaping: tuple[float, float] | None = None
    """(FOLL_ACCEL_NE, FOLL_JERK_NE) to set at bring-up; None: the autopilot's own."""


def parse_follow(table: Table) -> FollowSpec:
    """The [follow] table -> its FollowSpec (ScenarioError in one line)."""
    model = table.choice("model", FOLLOW_MODELS[0], FOLLOW_MODELS)
    named = [k for k in ("accel_ne_mps2", "jerk_ne_mps3") if k in table.data]
    if len(named) == 1:
        raise ScenarioError(f"{table.name_of(named[0])}: FOLL_ACCEL_NE and FOLL_JERK_NE are "
                            "set together; name both accel_ne_mps2 and jerk_ne_mps3, or neither")
    shaping = None
    if named:
        shaping = (table.number("accel_ne_mps2", 0.0, lo=0.0, hi=FOLL_ACCEL_NE_MAX),
                   table.number("jerk_ne_mps3", 0.0, lo=0.0, hi=FOLL_JERK_NE_MAX))
    table.check_unknown()
    return FollowSpec(model, shaping)
