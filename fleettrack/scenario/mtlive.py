"""A multi-target scenario flown by the fleet processes: what it needs, and one follower's
tracker and fusion of tracks, built as the Monte Carlo's fleet builds them.

`check_targets_live` refuses, in one line, what the live fleet cannot fly with a
`[targets]` section (it fuses tracks, icf or ci, or relays scans, relay);
`fused_tracker(scenario, uav)` is follower `uav`'s
`core.multitarget.fleetnode.FusedTracker`: its tracker (ids from uav x
`FOLLOWER_ID_SPAN`), its side of the fusion of tracks over the scenario's graph
(Metropolis-Hastings weights, the scenario's rule, its FDI timeouts).
"""

from __future__ import annotations

import math

import numpy as np

from fleettrack.core.multitarget.fleetfusion import (
    TRACK_RULES,
    MultiTargetFdiConfig,
    TrackFusion,
)
from fleettrack.core.multitarget.fleetnode import FusedTracker
from fleettrack.core.multitarget.follow import NamedTarget, TrackFollow
from fleettrack.core.multitarget.tracker import Tracker
from fleettrack.scenario.spec import Scenario
from fleettrack.scenario.table import ScenarioError

RELAY_RULE = "relay"
"""The rule whose followers relay their scans (`companion.mtrelay`)."""
RELAY_MAX_UAVS = 64
"""The followers FLEET_SCAN_RELAY's bitmask of faulty ones can name."""
FOLLOWER_ID_SPAN = 1_000_000
"""Follower i's tracker gives ids from i * FOLLOWER_ID_SPAN (the centralized one from 0)."""


def check_targets_live(scenario: Scenario) -> None:
    """ScenarioError unless the fleet processes can fly this `[targets]` scenario."""
    rule = scenario.fusion.rule
    if rule not in TRACK_RULES and rule != RELAY_RULE:
        rules = " or ".join(map(repr, (*TRACK_RULES, RELAY_RULE)))
        raise ScenarioError(f"fusion.rule: the live fleet flies a targets section with "
                            f"rule {rules}, not {rule!r}")
    if rule == RELAY_RULE and scenario.n_uavs > RELAY_MAX_UAVS:
        raise ScenarioError(f"fleet.uavs: the relay of scans flies at most {RELAY_MAX_UAVS} "
                            f"followers live (FLEET_SCAN_RELAY names the faulty ones in a "
                            f"bitmask); set rule to {' or '.join(map(repr, TRACK_RULES))}")
    if scenario.sensor.relative:
        raise ScenarioError("sensor: a scenario with a targets section reports positions "
                            "(FLEET_DETECTIONS); leave the bearing sensor out")
    if scenario.topology.dynamic:
        raise ScenarioError("fleet.range_m: a scenario with a targets section flies a fixed "
                            "graph; leave range_m out")
    if scenario.n_uavs >= FOLLOWER_ID_SPAN:
        raise ScenarioError(f"fleet.uavs: at most {FOLLOWER_ID_SPAN - 1} followers")


def fused_tracker(scenario: Scenario, uav: int) -> FusedTracker:
    """Follower `uav`'s tracker and fusion of tracks (see the module)."""
    spec = scenario.targets
    if spec is None:
        raise ValueError(f"{scenario.name}: no [targets] section")
    graph = scenario.graph
    fdi = MultiTargetFdiConfig(loc_timeout_s=scenario.fdi.loc_timeout_s,
                               cn_timeout_s=scenario.fdi.cn_timeout_s,
                               p_detect=spec.p_detect)
    tracker = Tracker(spec.tracker_config(first_id=uav * FOLLOWER_ID_SPAN))
    fusion = TrackFusion(uav, scenario.n_uavs, graph.neighbours(uav),
                         graph.neighbour_weights(uav), TRACK_RULES[scenario.fusion.rule], fdi)
    return FusedTracker(tracker, fusion)


def track_follow(scenario: Scenario) -> TrackFollow | None:
    """The choice of the tracks the formation follows (`targets.follow`; None: the region's
    centre): each named target known by its path's position at its birth."""
    spec = scenario.targets
    if spec is None or not spec.follow:
        return None
    from fleettrack.scenario.mtworld import truth

    tr = truth(scenario)
    named = []
    for i in spec.follow:
        steps = np.flatnonzero(tr.present[:, i])
        k = int(steps[0]) if steps.size else 0
        end = steps[-1] + 1 if steps.size else 0
        death = float(tr.t_s[end]) if end < tr.t_s.size else math.inf
        named.append(NamedTarget(float(tr.t_s[k]), (float(tr.x[k, i, 0]),
                                                    float(tr.x[k, i, 1])), death))
    return TrackFollow(named)
