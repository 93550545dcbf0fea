"""A new fusion rule, registered at run time and scored next to `icf`.

`BestOf` is a whole rule: one round, then each follower keeps the most certain estimate
it heard. `FUSION_RULES[name] = rule` registers it in this process, no file edited; in
the library it is a folder `fleettrack/rules/NAME/` plus its line in `rules.RULES`.

    .venv/bin/python examples/new_fusion_rule.py
"""

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from fleettrack.core.follower import FusionConfig
from fleettrack.core.rules import FUSION_RULES, RuleHost, own_estimate
from fleettrack.core.types import Estimate, FloatArray
from fleettrack.evaluation.reference import run_reference
from fleettrack.scenario import load_scenario
from fleettrack.scenario.world import generate


class BestOf:
    name, flies_live = "best-of", False  # no wire form: the in-process core only
    def rounds(self, iterations: int) -> int: return 1
    def check(self, iterations: int, sensor_test_needs_rounds: bool) -> None: return None
    def prior_weight(self, n: int) -> float: return 1.0

    def begin(self, host: RuleHost, t_s: float, use: bool, z: FloatArray | None,
              R: FloatArray | None, carry: object) -> tuple[Estimate, Estimate]:
        own = own_estimate(host, t_s, use, z, R)  # the filter, updated with the observation
        return own, own  # the round's message, and the rule's state

    def combine(self, host: RuleHost, state: Estimate, stage: int,
                neighbours: Sequence[Estimate]) -> Estimate:
        return min([state, *neighbours], key=lambda e: float(np.trace(e.P[:2, :2])))

    def message(self, host: RuleHost, state: Estimate, t_s: float, stage: int) -> Estimate:
        raise RuntimeError("one round: the combined state is final")

    def final(self, host: RuleHost, state: Estimate) -> tuple[FloatArray, FloatArray]:
        return state.x, state.P


def main() -> None:
    FUSION_RULES[BestOf.name] = BestOf()  # the registration
    paper = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml")
    for rule in ("icf", BestOf.name):
        sc = replace(paper, duration_s=30.0, fusion=FusionConfig(rule, 3))
        world = generate(sc, 1, sc.seed)
        ref = run_reference(world, 0)  # estimates x, P: (steps, followers, ...)
        k = world.t_s >= sc.score_from_s  # the scored steps; position errors, covariances:
        e, P = ref.x[k, :, :2] - world.truth[0][k, None, :2], ref.P[k]
        nees = (e[..., 0] ** 2 / P[..., 0, 0] + e[..., 1] ** 2 / P[..., 1, 1]) / 2  # per axis
        print(f"rule {rule}: RMSE {np.sqrt((e**2).sum(-1).mean()):.2f} m, NEES {nees.mean():.2f}")


if __name__ == "__main__":
    main()
