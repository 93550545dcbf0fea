"""No fusion: each follower filters its own observations (the baseline; no rounds).

The template rule. A new rule NAME: copy this folder to `fleettrack/rules/NAME/`, set
`name = "NAME"`, write `begin`, `combine`, `message` and `final` (the `FusionRule`
interface, `fleettrack.core.rules`) here and the twin's `fuse` in `batch.py`, and add
"NAME" to `fleettrack.rules.RULES`. What the rule does not go with it says here too:
`check` (iterations; a sensor test that reads the first round), `check_pairing` (the
topology, the gate), `check_model`, `observation_kinds`, `takes_lags`. A rule whose round
messages are Estimates or Contributions flies live as FLEET_ESTIMATEs with no more.
"""

from __future__ import annotations

from collections.abc import Sequence

from fleettrack.core.rules import RoundMessage, RuleHost, own_estimate
from fleettrack.core.types import Estimate, FloatArray


class LocalOnly:
    flies_live = True  # its messages are FLEET_ESTIMATEs
    name = "local"
    observation_kinds: tuple[str, ...] = ("position", "relative")

    def rounds(self, iterations: int) -> int:
        return 0

    def check(self, iterations: int, sensor_test_needs_rounds: bool) -> None:
        if sensor_test_needs_rounds:
            raise ValueError("compares each follower with what its neighbours observed, "
                             "which fusion.rule \"local\" never sends; use sensor_test = "
                             "\"prediction\" or fusion icf / ci")

    def prior_weight(self, n: int) -> float:
        return 1.0

    def begin(self, host: RuleHost, t_s: float, use: bool, z: FloatArray | None,
              R: FloatArray | None, carry: object) -> tuple[RoundMessage, Estimate]:
        own = own_estimate(host, t_s, use, z, R)
        return own, own

    def combine(self, host: RuleHost, state: Estimate, stage: int,
                neighbours: Sequence[RoundMessage]) -> Estimate:
        return state

    def message(self, host: RuleHost, state: Estimate, t_s: float, stage: int) -> RoundMessage:
        return state

    def final(self, host: RuleHost, state: Estimate) -> tuple[FloatArray, FloatArray]:
        return state.x, state.P


RULE = LocalOnly()
"""The rule object `fleettrack.rules` registers under its name."""
