"""The fleet rule of the multi-target Monte Carlo: the fusion of tracks over the graph.

`fleet_rule(...)` gives the `rule` hook of `evaluation.mtt.simulate`: for each run it
wraps the run's N trackers in `FusedTracker`s (`core.multitarget.fleetnode`) over the
scenario's graph (`[fleet] topology`, Metropolis-Hastings weights), with the scenario's
fusion rule (`[fusion] rule`: "icf" or "ci", track by track) and rounds (`[fusion]
iterations`) unless given. Faults (`TrackFaults`) cut what a LOC follower scans and what
a CN link carries.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from fleettrack.core.multitarget.fleetfusion import (
    TRACK_RULES,
    MultiTargetFdiConfig,
    TrackFusion,
)
from fleettrack.core.multitarget.fleetnode import FleetTracks, FusedTracker
from fleettrack.core.multitarget.tracker import Tracker
from fleettrack.evaluation.mtt import FleetRule
from fleettrack.scenario import Scenario


@dataclass(frozen=True, slots=True)
class TrackFaults:
    """From `from_s` on: `loc` followers have no scan, the `cn` links carry nothing
    (both ways). A clutter-only sensor is the world's (its scans), not a link's."""

    from_s: float = 0.0
    loc: tuple[int, ...] = ()
    cn: tuple[tuple[int, int], ...] = ()

    def scanned(self, uav: int, t_s: float) -> bool:
        return not (t_s >= self.from_s and uav in self.loc)

    def delivered(self, sender: int, receiver: int, t_s: float) -> bool:
        if t_s < self.from_s:
            return True
        return not any({sender, receiver} == {a, b} for a, b in self.cn)


def check_rule(name: str) -> None:
    if name not in TRACK_RULES:
        raise ValueError(f"the fusion of tracks runs fusion.rule = "
                         f"{' or '.join(repr(r) for r in TRACK_RULES)}, not {name!r} "
                         "(the relay's observations carry a target's identity)")


def fleet_rule(rule: str | None = None, rounds: int | None = None,
               faults: TrackFaults | None = None,
               created: list[FleetTracks] | None = None) -> FleetRule:
    """The Monte Carlo's `rule` hook (see the module); each run's `FleetTracks` is
    appended to `created` when given (for its FDI events)."""

    def make(scenario: Scenario, trackers: Sequence[Tracker]) -> FleetTracks:
        spec = scenario.targets
        if spec is None:
            raise ValueError(f"{scenario.name}: no [targets] section")
        name = rule or scenario.fusion.rule
        check_rule(name)
        graph = scenario.graph
        n = scenario.n_uavs
        fdi = MultiTargetFdiConfig(loc_timeout_s=scenario.fdi.loc_timeout_s,
                                   cn_timeout_s=scenario.fdi.cn_timeout_s,
                                   p_detect=spec.p_detect)
        nodes = [FusedTracker(tr, TrackFusion(u, n, graph.neighbours(u),
                                              graph.neighbour_weights(u), TRACK_RULES[name],
                                              fdi))
                 for u, tr in enumerate(trackers, start=1)]
        f = faults or TrackFaults()
        fleet = FleetTracks(nodes, rounds or scenario.fusion.iterations,
                            delivered=f.delivered if f.cn else None,
                            scanned=f.scanned if f.loc else None)
        if created is not None:
            created.append(fleet)
        return fleet

    return make
