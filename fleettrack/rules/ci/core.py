"""Covariance intersection (CI): a convex combination of information matrices, consistent
for any (unknown) cross-correlation; more conservative. One round: each follower sends its
local posterior and fuses it with its neighbours' (`fusion.covariance_intersection`)."""

from __future__ import annotations

from collections.abc import Sequence

from fleettrack.core import fusion
from fleettrack.core.rules import RoundMessage, RuleHost, own_estimate
from fleettrack.core.types import Estimate, FloatArray


class CovarianceIntersection:
    flies_live = True  # its messages are FLEET_ESTIMATEs
    name = "ci"
    observation_kinds: tuple[str, ...] = ("position", "relative")

    def rounds(self, iterations: int) -> int:
        return 1

    def check(self, iterations: int, sensor_test_needs_rounds: bool) -> None:
        return None

    def prior_weight(self, n: int) -> float:
        return 1.0

    def begin(self, host: RuleHost, t_s: float, use: bool, z: FloatArray | None,
              R: FloatArray | None, carry: object) -> tuple[RoundMessage, Estimate]:
        own = own_estimate(host, t_s, use, z, R)
        return own, own  # the follower's estimate: what CI fuses with the neighbours'

    def combine(self, host: RuleHost, state: Estimate, stage: int,
                neighbours: Sequence[RoundMessage]) -> tuple[FloatArray, FloatArray]:
        return fusion.covariance_intersection(
            [(state.x, state.P)] + [(e.x, e.P) for e in neighbours]
        )

    def message(self, host: RuleHost, state: tuple[FloatArray, FloatArray], t_s: float,
                stage: int) -> RoundMessage:
        raise RuntimeError("ci has one round: its result is the final estimate")

    def final(self, host: RuleHost, state: tuple[FloatArray, FloatArray]
              ) -> tuple[FloatArray, FloatArray]:
        return state


RULE = CovarianceIntersection()
"""The rule object `fleettrack.rules` registers under its name."""
