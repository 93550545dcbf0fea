"""A scenario checked as it will fly: its target's reach, its size, a --duration, a live
flight's needs. Each error is a `ScenarioError` in one line saying what to change.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING

from fleettrack.core import limits
from fleettrack.core.fdi import SENSOR_TESTS
from fleettrack.core.rules import FUSION_RULES, Pairing, check_observation, check_pairing
from fleettrack.paths import MAX_SPEED_MPS
from fleettrack.scenario.table import ScenarioError

if TYPE_CHECKING:
    from fleettrack.scenario.spec import Scenario


def check_extent(scenario: Scenario) -> None:
    """ScenarioError unless the target, as the scenario draws it, stays within the
    position and speed rows of `core.limits` for the whole run (start, drift and three
    standard deviations of its process noise): beyond them a follower would take its own
    neighbours' true estimates for forgeries. A capture's path is not judged here."""
    t = scenario.target
    if t.from_tlog is not None:
        return
    T = scenario.duration_s
    p0 = math.hypot(*t.position_m)
    pos_max, speed_max = limits.LIMITS["position_m"].hi, limits.LIMITS["velocity_mps"].hi
    if t.path == "manoeuvre":
        reach, speed = p0 + MAX_SPEED_MPS * T, MAX_SPEED_MPS
    elif t.model == "lti":
        reach = p0 + math.hypot(*t.b_mps) * T + 3.0 * math.sqrt(t.q_m2 * scenario.steps)
        speed = 0.0
    else:
        v0 = math.hypot(*t.velocity_mps)
        speed = v0 + 3.0 * math.sqrt(t.q_a * T)
        reach = p0 + v0 * T + 3.0 * math.sqrt(t.q_a * T**3 / 3.0)
    if reach > pos_max or speed > speed_max:
        raise ScenarioError(
            f"run.duration_s: over {T:g} s the target may reach {reach:.3g} m from home at "
            f"{speed:.3g} m/s, beyond the {pos_max:g} m and {speed_max:g} m/s a follower "
            f"believes (target position_m, velocity_mps, q_a): shorten the run")


def check_size(scenario: Scenario, runs: int = 1) -> None:
    """ScenarioError, with the number, unless `runs` runs of `scenario` fit in
    `limits.MEMORY_MAX_BYTES`: steps x followers x (the working floats of one run, and
    what a study keeps of each run), float64s (`limits.FLOATS_PER_FOLLOWER_STEP`,
    `limits.FLOATS_KEPT_PER_RUN`)."""
    runs = max(1, runs)
    cells = scenario.steps * scenario.n_uavs
    need = cells * (limits.FLOATS_PER_FOLLOWER_STEP + limits.FLOATS_KEPT_PER_RUN * runs) * 8
    if need > limits.MEMORY_MAX_BYTES:
        raise ScenarioError(
            f"run: {scenario.steps} steps x {scenario.n_uavs} followers x {runs} run(s) need "
            f"about {need / 2**30:.3g} GiB, more than the {limits.MEMORY_MAX_BYTES / 2**30:g} "
            f"GiB allowed: shorten run.duration_s, lengthen run.dt_s or run fewer runs")


def with_duration(scenario: Scenario, duration_s: float | None, runs: int = 1) -> Scenario:
    """`scenario` flown for `duration_s` (a --duration; None: its own), checked as the
    file's run.duration_s is (at least one step, within its limit) and for size."""
    if duration_s is not None:
        try:
            limits.check("--duration", duration_s, "duration_s")
        except ValueError as exc:
            raise ScenarioError(str(exc)) from None
        if duration_s < scenario.dt_s:
            raise ScenarioError(f"--duration: {duration_s:g} s is shorter than one step "
                                f"(run.dt_s = {scenario.dt_s:g} s)")
        scenario = replace(scenario, duration_s=duration_s,
                           score_from_s=min(scenario.score_from_s, duration_s))
    check_size(scenario, runs)
    return scenario


def check_flight(scenario: Scenario, duration_s: float | None = None) -> Scenario:
    """Every scenario check a live flight makes (`up`, `python -m sim`, `python -m
    companion` alike): the scenario as flown for `duration_s`, or ScenarioError."""
    check_live(scenario)
    return with_duration(scenario, duration_s)


def check_live(scenario: Scenario) -> None:
    """ScenarioError unless the fleet processes can fly `scenario` (its fusion rule's
    messages have a MAVLink form; a range topology's links fit FLEET_LINKS)."""
    from fleettrack.mavlink.framing import LINKS_MAX  # the dialect: only when flying
    if scenario.targets is not None:
        from fleettrack.scenario.mtlive import check_targets_live
        check_targets_live(scenario)
        return
    degree = scenario.graph.degree()
    if scenario.topology.dynamic and degree > LINKS_MAX:
        raise ScenarioError(f"fleet.range_m: {scenario.topology.range_m:g} m links a follower "
                            f"to {degree} others on the formation; a live flight tells each "
                            f"at most {LINKS_MAX} (FLEET_LINKS): lower range_m")
    if not scenario.fusion.kind.flies_live:
        live = ", ".join(k for k, r in FUSION_RULES.items() if r.flies_live)
        raise ScenarioError(f"fusion.rule: {scenario.fusion.rule!r} runs in montecarlo only "
                            f"(its messages have no MAVLink form yet); to fly, use one of "
                            f"{live}")


def check_combinations(scenario: Scenario) -> None:
    """ScenarioError for settings that are each valid but do not go together: what the
    rule refuses beside it (its `check` for a sensor test that reads the first round,
    its `check_pairing`), what a detector's observations cannot run with."""
    sens, fdi, rule = scenario.sensor, scenario.fdi, scenario.fusion.kind
    if not SENSOR_TESTS[fdi.sensor_test].needs_predictions:
        try:
            rule.check(scenario.fusion.iterations, True)
        except ValueError as exc:
            raise ScenarioError(f"fdi.sensor_test: \"{fdi.sensor_test}\" {exc}") from None
    try:
        check_pairing(rule, Pairing(topology=scenario.topology.kind,
                                    neighbour_gate=bool(fdi.neighbour_gate_alpha)))
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    if sens.relative:
        check_relative(scenario)
    if sens.rate_hz is not None:
        period = 1.0 / sens.rate_hz
        if scenario.fdi.loc_timeout_s <= period:
            raise ScenarioError(
                f"fdi.loc_timeout_s: {scenario.fdi.loc_timeout_s:g} s is not longer than the "
                f"observation period {period:g} s (sensor.rate_hz {sens.rate_hz:g}): every "
                f"follower would report LOC between observations; set it above {period:g}")


def check_relative(scenario: Scenario) -> None:
    """ScenarioError (one line) for what a detector's observations cannot run with."""
    try:
        check_observation(scenario.fusion.kind, "relative")
    except ValueError as exc:
        raise ScenarioError(f"sensor.kind \"bearing\": {exc}") from None
    if scenario.target.model == "adaptive":
        raise ScenarioError("sensor.kind \"bearing\": the adaptive model estimates its "
                            "process noise from position observations; set "
                            "target.model = \"cv\" (or \"lti\")")
    if scenario.fdi.sensor_test == "neighbours":
        raise ScenarioError("fdi.sensor_test: \"neighbours\" reads a neighbour's position "
                            "observation out of its message, and a detection is a bearing; "
                            "use sensor_test = \"prediction\"")

