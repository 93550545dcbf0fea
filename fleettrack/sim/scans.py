"""What the simulator's sensors report in a multi-target scenario (`[targets]`). Pure.

`TargetScans` holds one run's draws of the multi-target world (`scenario.mtworld`: the
paths, and every follower's scans with misses, clutter and the field of view, from the same
seeds as the Monte Carlo's run of that index) and gives, per step, what goes on the wire:
each follower's scan as FLEET_DETECTIONS parts (no identity: the rows are sorted by east)
and, for the record, one FLEET_TARGET_TRUTH per present target. A follower whose scan the
step does not deliver (a LOC fault) gets none, as a single-target follower gets no
FOLLOW_TARGET.
"""

from __future__ import annotations

from typing import Any

from fleettrack.mavlink import tracks_wire
from fleettrack.scenario import Scenario
from fleettrack.scenario.mtworld import TargetWorld, generate


class TargetScans:
    def __init__(self, scenario: Scenario, seed: int, run: int = 0):
        self.world: TargetWorld = generate(scenario, 1, seed, first_run=run)
        self.var_m2 = float(self.world.R[0, 0])
        self.steps = self.world.steps

    def scan_msgs(self, k: int, uav: int) -> list[Any]:
        """Follower `uav`'s scan of step index k, as FLEET_DETECTIONS parts."""
        return tracks_wire.detection_msgs(float(self.world.truth.t_s[k]),
                                          self.world.z[0][k][uav - 1], self.var_m2)

    def truth_msgs(self, k: int) -> list[Any]:
        """The targets present at step index k, one FLEET_TARGET_TRUTH each."""
        tr = self.world.truth
        ids = tr.at(k)[0]
        return tracks_wire.target_truth_msgs(float(tr.t_s[k]), ids.tolist(), tr.x[k, ids])


def for_scenario(scenario: Scenario, seed: int, run: int = 0) -> TargetScans | None:
    """The scenario's multi-target sensing, None for a single-target one."""
    return None if scenario.targets is None else TargetScans(scenario, seed, run)
