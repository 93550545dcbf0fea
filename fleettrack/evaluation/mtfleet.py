"""The fleet rule of the multi-target Monte Carlo: the fusion of tracks over the graph.

`fleet_rule(...)` gives the `rule` hook of `evaluation.mtt.simulate`: for each run it
wraps the run's N trackers in `FusedTracker`s (`core.multitarget.fleetnode`) over the
scenario's graph (`[fleet] topology`, Metropolis-Hastings weights), with the scenario's
fusion rule (`[fusion] rule`: "icf" or "ci", track by track) and rounds (`[fusion]
iterations`) unless given; with fusion.rule "relay", the followers relay their scans
instead and each tracks on all it knows (`core.multitarget.scanrelay`). Faults
(`TrackFaults`) cut what a LOC follower scans and what a CN link carries.

`fault_study(...)` runs the fleet with and without a fault on the same runs (the fault
from `from_s` on: LOC, a follower without scans; CN, a link that carries nothing; a
clutter-only follower, whose scans hold only Poisson clutter over the region) and gives
the fleet's RMS GOSPA of both and, per run, how long after the onset the fault's
watchers (the follower itself for LOC, both ends for CN, the faulty follower's
neighbours for a clutter-only sensor) flagged it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleettrack.core.multitarget.fleetfusion import (
    TRACK_RULES,
    MultiTargetFdiConfig,
    TrackFusion,
)
from fleettrack.core.multitarget.fleetnode import FleetTracks, FusedTracker
from fleettrack.core.multitarget.scanrelay import (
    DEFAULT_LAGS,
    ScanRelayFleet,
    ScanRelayNode,
    StepCache,
)
from fleettrack.core.multitarget.tracker import Tracker
from fleettrack.core.multitarget.types import Scan
from fleettrack.evaluation.mtt import FOLLOWER_ID_SPAN, FleetRule
from fleettrack.evaluation.mtworld import generate, truth
from fleettrack.evaluation.multitarget import gospa
from fleettrack.scenario import Scenario

GATE_FLOOR = 0.0
"""The track-to-track gate's floor, in units of the sensor's noise variance."""


@dataclass(frozen=True, slots=True)
class TrackFaults:
    """From `from_s` on: `loc` followers have no scan, the `cn` links carry nothing
    (both ways). A clutter-only sensor is the world's (its scans), not a link's."""

    from_s: float = 0.0
    loc: tuple[int, ...] = ()
    cn: tuple[tuple[int, int], ...] = ()
    clutter_only: tuple[int, ...] = ()

    def scanned(self, uav: int, t_s: float) -> bool:
        return not (t_s >= self.from_s and uav in self.loc)

    def delivered(self, sender: int, receiver: int, t_s: float) -> bool:
        if t_s < self.from_s:
            return True
        return not any({sender, receiver} == {a, b} for a, b in self.cn)


RELAY = "relay"
"""The rule that relays scans (`core.multitarget.scanrelay`) instead of fusing tracks."""


def check_rule(name: str) -> None:
    if name not in TRACK_RULES and name != RELAY:
        raise ValueError(f"the multi-target fleet runs fusion.rule = "
                         f"{' or '.join(repr(r) for r in (*TRACK_RULES, RELAY))}, "
                         f"not {name!r}")


def fleet_rule(rule: str | None = None, rounds: int | None = None,
               faults: TrackFaults | None = None,
               created: list[FleetTracks | ScanRelayFleet] | None = None,
               lags: int = DEFAULT_LAGS, share: bool = True) -> FleetRule:
    """The Monte Carlo's `rule` hook (see the module); each run's fleet is appended to
    `created` when given (for its FDI events). With fusion.rule "relay", the followers
    relay scans over `lags` steps; `share`: they share one `StepCache` (the same
    figures, computed once where their scans agree)."""

    def make(scenario: Scenario, trackers: Sequence[Tracker]) -> FleetTracks | ScanRelayFleet:
        spec = scenario.targets
        if spec is None:
            raise ValueError(f"{scenario.name}: no [targets] section")
        name = rule or scenario.fusion.rule
        check_rule(name)
        graph = scenario.graph
        n = scenario.n_uavs
        f = faults or TrackFaults()
        fleet: FleetTracks | ScanRelayFleet
        if name == RELAY:
            fdi_config = MultiTargetFdiConfig(loc_timeout_s=scenario.fdi.loc_timeout_s,
                                              cn_timeout_s=scenario.fdi.cn_timeout_s,
                                              p_detect=spec.p_detect)
            config = spec.tracker_config(first_id=1)
            cache = StepCache(config, 0.0, fdi_config.gate_alpha) if share else None
            relay_nodes = [ScanRelayNode(u, graph.neighbours(u), config, fdi_config, lags,
                                         cache=cache)
                           for u in range(1, n + 1)]
            fleet = ScanRelayFleet(relay_nodes, rounds or scenario.fusion.iterations,
                                   delivered=f.delivered if f.cn else None,
                                   scanned=f.scanned if f.loc else None)
            if created is not None:
                created.append(fleet)
            return fleet
        floor = GATE_FLOOR * scenario.sensor.sigma_m**2
        fdi = MultiTargetFdiConfig(loc_timeout_s=scenario.fdi.loc_timeout_s,
                                   cn_timeout_s=scenario.fdi.cn_timeout_s,
                                   p_detect=spec.p_detect)
        nodes = [FusedTracker(tr, TrackFusion(u, n, graph.neighbours(u),
                                              graph.neighbour_weights(u), TRACK_RULES[name],
                                              fdi, gate_floor_m2=floor))
                 for u, tr in enumerate(trackers, start=1)]
        fleet = FleetTracks(nodes, rounds or scenario.fusion.iterations,
                            delivered=f.delivered if f.cn else None,
                            scanned=f.scanned if f.loc else None)
        if created is not None:
            created.append(fleet)
        return fleet

    return make


def _clutter_scan(scan: Scan, rng: np.random.Generator, rate: float,
                  area_m: tuple[float, float]) -> Scan:
    """The scan of a sensor that sees only clutter: Poisson(rate) points over the region."""
    z = rng.random((int(rng.poisson(rate)), 2)) * np.array(area_m)
    return Scan(scan.t_s, z[np.argsort(z[:, 0], kind="stable")], scan.R, scan.p_detect,
                scan.clutter_density)


def _watchers(scenario: Scenario, faults: TrackFaults) -> list[tuple[int, str, int]]:
    """(watcher, kind, about): who must flag what."""
    graph = scenario.graph
    out = [(u, "LOC", u) for u in faults.loc]
    for a, b in faults.cn:
        out += [(a, "CN", b), (b, "CN", a)]
    for u in faults.clutter_only:
        out += [(j, "SENSOR", u) for j in graph.neighbours(u)]
    return out


def fault_study(scenario: Scenario, runs: int, seed: int, faults: TrackFaults,
                rule: str | None = None, rounds: int | None = None) -> dict[str, Any]:
    """The fleet with and without `faults` on the same runs (see the module)."""
    return fault_studies(scenario, runs, seed, {"faulty": faults}, rule, rounds)["faulty"]


def fault_studies(scenario: Scenario, runs: int, seed: int,
                  studies: dict[str, TrackFaults], rule: str | None = None,
                  rounds: int | None = None) -> dict[str, dict[str, Any]]:
    """`fault_study` of each of `studies` on the same runs, the fault-free fleet run once
    for all of them (each study's figures are those `fault_study` gives alone)."""
    spec = scenario.targets
    if spec is None:
        raise ValueError(f"{scenario.name}: no [targets] section")
    paths = truth(scenario)
    K, N = scenario.steps, scenario.n_uavs
    c, p = spec.gospa_c, spec.gospa_p
    cases: dict[str | None, TrackFaults] = {None: TrackFaults()}
    cases.update(studies)
    d2 = {case: np.zeros((runs, K, N)) for case in cases}
    watch = {name: _watchers(scenario, f) for name, f in studies.items()}
    delays = {name: np.full((runs, len(w)), math.inf) for name, w in watch.items()}
    false_alarms = 0
    world = generate(scenario, runs, seed, paths=paths)
    for r in range(runs):
        for case, f in cases.items():
            clutter_rng = np.random.default_rng([seed, r, 0xC1])
            made: list[FleetTracks | ScanRelayFleet] = []
            trackers = [Tracker(spec.tracker_config(first_id=(i + 1) * FOLLOWER_ID_SPAN))
                        for i in range(N)]
            fleet_rule(rule, rounds, f, made)(scenario, trackers)
            fleet = made[0]
            for k in range(K):
                t_s = float(paths.t_s[k])
                scans = []
                for i, scan in enumerate(world.scans(r, k)):
                    u = i + 1
                    if not f.scanned(u, t_s):  # LOC: its tracker looks and sees nothing
                        scan = Scan(scan.t_s, np.zeros((0, 2)), scan.R, scan.p_detect,
                                    scan.clutter_density)
                    if t_s >= f.from_s and u in f.clutter_only:
                        scan = _clutter_scan(scan, clutter_rng, spec.clutter_rate,
                                             spec.area_m)
                    scans.append(scan)
                fused = fleet.step(t_s, scans)
                X = paths.at(k)[1]
                for i in range(N):
                    Y = np.array([t.position for t in fused[i]]).reshape(-1, 2)
                    d2[case][r, k, i] = gospa(X, Y, c, p).distance ** 2
            if case is None:
                false_alarms += len({(u, e.kind, e.about) for u in range(1, N + 1)
                                     for e in fleet.events(u) if e.active})
                continue
            for w, key in enumerate(watch[case]):
                first = [e.t_s for e in fleet.events(key[0])
                         if e.active and (e.kind, e.about) == key[1:] and
                         e.t_s >= f.from_s - 1e-9]
                if first:
                    delays[case][r, w] = first[0] - f.from_s
    rms = {case: float(np.sqrt(v.mean())) for case, v in d2.items()}
    per = {case: [float(x) for x in np.sqrt(v.mean(axis=(0, 1)))] for case, v in d2.items()}
    out: dict[str, dict[str, Any]] = {}
    for name, f in studies.items():
        detected = delays[name] <= 1.0 + 1e-9
        out[name] = {
            "runs": runs, "seed": seed, "from_s": f.from_s,
            "faults": {"loc": list(f.loc), "cn": [list(e) for e in f.cn],
                       "clutter_only": list(f.clutter_only)},
            "watchers": [list(w) for w in watch[name]],
            "rms_gospa": {"fault_free": rms[None], "faulty": rms[name]},
            "rms_gospa_per_follower": {"fault_free": per[None], "faulty": per[name]},
            "faulty_over_fault_free": rms[name] / rms[None],
            "detected_within_1s": (float(detected.all(axis=1).mean()) if watch[name]
                                   else 1.0),
            "max_delay_s": float(delays[name].max()) if watch[name] else 0.0,
            "fault_free_alarms": false_alarms,
        }
    return out
