"""The consistency gate (`fdi.neighbour_gate_alpha`) in the vectorized engine, held to
the per-follower core on the same World: the estimates, every fault flag and the flags
the gate raises on neighbours whose estimates it refused.

A loose gate (alpha 0.2: about one honest estimate in five refused) makes the
comparison cover many refusals, flags and clears; the tight one (1e-6) is what a fleet
would fly.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fleettrack.core.admission import outvoted, tied
from fleettrack.core.follower import FusionConfig
from fleettrack.core.types import FaultKind, Verdict, VerdictState
from fleettrack.evaluation.batch import run_batch
from fleettrack.evaluation.batch_gate import BatchGate
from fleettrack.evaluation.reference import run_reference
from fleettrack.scenario import Scenario, load_scenario
from fleettrack.scenario.world import World, generate
from tests.conftest import SCENARIO_DIR
from tests.test_batch import TOL, fault, flag_states_all, on_graph, scenario

SEED = 2929


pytestmark = pytest.mark.heavy  # oracle runs of the engine: seconds each


def gated(sc: Scenario, alpha: float) -> Scenario:
    return dataclasses.replace(sc, fdi=dataclasses.replace(sc.fdi, neighbour_gate_alpha=alpha))


def gated_world(world: World, alpha: float) -> World:
    """The same World (the same draws) for a fleet with the gate at `alpha`."""
    return dataclasses.replace(world, scenario=gated(world.scenario, alpha))


def admission_flags(verdicts: tuple[Verdict, ...], world: World) -> np.ndarray:
    """The gate's verdicts (a SENSOR verdict on a neighbour) replayed into (K, N, D)."""
    sc = world.scenario
    K, N, D = world.steps, sc.n_uavs, sc.graph.degree()
    out = np.zeros((K, N, D), dtype=bool)
    state = np.zeros((N, D), dtype=bool)
    by_step: dict[int, list[Verdict]] = {}
    for v in verdicts:
        by_step.setdefault(int(round(v.t_s / sc.dt_s)) - 1, []).append(v)
    for k in range(K):
        for v in by_step.get(k, []):
            assert v.kind is FaultKind.SENSOR and v.peer == v.subject
            side = sc.graph.neighbours(v.reporter).index(v.subject)
            on = v.state is VerdictState.DETECTED
            assert state[v.reporter - 1, side] != on
            state[v.reporter - 1, side] = on
        out[k] = state
    return out


def check_gate_against_reference(sc: Scenario, runs: int = 2) -> np.ndarray:
    """The engine against the core on `runs` runs; the engine's gate flags (K, R, N, D)."""
    world = generate(sc, runs, SEED)
    batch = run_batch(world, record=True)
    assert batch.x is not None and batch.P is not None and batch.gated is not None
    for r in range(runs):
        ref = run_reference(world, r)
        own = tuple(v for v in ref.verdicts if v.subject == v.reporter)
        nb = tuple(v for v in ref.verdicts if v.subject != v.reporter)
        np.testing.assert_allclose(batch.x[:, r], ref.x, rtol=TOL, atol=TOL)
        np.testing.assert_allclose(batch.P[:, r], ref.P, rtol=TOL, atol=TOL)
        loc, cn, sensor, track = flag_states_all(dataclasses.replace(ref, verdicts=own), world)
        assert batch.lost is not None
        np.testing.assert_array_equal(batch.lost[:, r], track)
        np.testing.assert_array_equal(batch.loc[:, r], loc)
        np.testing.assert_array_equal(batch.cn[:, r], cn)
        np.testing.assert_array_equal(batch.sensor[:, r], sensor)
        np.testing.assert_array_equal(batch.gated[:, r], admission_flags(nb, world))
    return batch.gated


CASES = {
    # the paper's pairwise test, its CN and LOC faults; ICF, three rounds gated
    "icf-prediction": lambda: scenario("paper", 20.0),
    # the neighbour observation test and lost-track re-initialisations, a bias and loss
    "icf-neighbours-loss": lambda: scenario(
        "manoeuvre-bias", 25.0, links=dataclasses.replace(
            load_scenario(SCENARIO_DIR / "paper.toml").links, loss_p=0.2)),
    "ci-bias": lambda: scenario(
        "paper", 20.0, fusion=FusionConfig(rule="ci"),
        faults=(fault("bias", (2,), 5.0, end_s=12.0, x_m=10.0),)),
    "local": lambda: scenario("nominal", 15.0, fusion=FusionConfig(rule="local")),
    "lagsum-finals": lambda: on_graph("nominal", 12.0, 8, "ring", sensor_test="prediction",
                                      fusion=FusionConfig("lagsum", 2)),
    "icf-ring-k2": lambda: on_graph("nominal", 12.0, 7, "ring-k", 2),
}


@pytest.mark.parametrize("name", list(CASES))
def test_loose_gate_in_the_engine_equals_the_core(name: str) -> None:
    flags = check_gate_against_reference(gated(CASES[name](), 0.2))
    assert flags.any()  # not vacuous: the gate refused and flagged
    assert (flags[:-1] & ~flags[1:]).any()  # and cleared some flags again


def test_tight_gate_in_the_engine_equals_the_core_and_leaves_honest_runs_alone() -> None:
    sc = scenario("paper", 30.0, faults=(fault("bias", (3,), 5.0, x_m=25.0),))
    flags = check_gate_against_reference(gated(sc, 1e-6))
    # the biased sensor is isolated by the sensor test before its estimate goes wrong:
    # nothing is refused, and the estimates are the ungated fleet's
    assert not flags.any()
    world = generate(sc, 2, SEED)
    on, off = run_batch(gated_world(world, 1e-6), record=True), run_batch(world, record=True)
    np.testing.assert_allclose(on.x, off.x, rtol=1e-12, atol=1e-12)  # (rounding only)
    assert on.sensor[:, :, 2].any()


def test_the_gate_off_flags_nothing() -> None:
    world = generate(gated(scenario("paper", 10.0), 0.0), 1, SEED)
    assert run_batch(world).gated is None


@pytest.mark.parametrize(("against", "agree", "out"), [
    (0, 0, False), (0, 2, False), (1, 1, False), (1, 2, False), (2, 1, True), (2, 0, True),
    (1, 0, True), (3, 1, True), (2, 2, False)])
def test_a_follower_outvoted_by_its_neighbours_suspects_itself(against, agree, out) -> None:
    assert outvoted(against, agree) is out


def test_the_gate_in_the_engine_equals_the_core_where_a_bias_goes_unisolated() -> None:
    # gaps-bias: fixes at 1 Hz, UAV-2's bias takes seconds to isolate; the engine and the
    # core agree on every refusal and flag, the vote included
    sc = gated(scenario("gaps-bias", 70.0), 1e-6)
    check_gate_against_reference(sc, runs=2)
    # over more runs, the vote goes against the biased follower alone
    ungated = generate(load_scenario(SCENARIO_DIR / "gaps-bias.toml"), 40, 1)
    world = gated_world(ungated, 1e-6)
    calls: list[np.ndarray] = []
    gates: list[BatchGate] = []
    orig = BatchGate.check

    def check(self: BatchGate, stage: int, cx: np.ndarray, cP: np.ndarray,
              vote: bool = False) -> None:
        orig(self, stage, cx, cP, vote)
        calls.append(self.outvoted.copy())
        gates[:] = [self]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(BatchGate, "check", check)
        on = run_batch(world)
    votes = np.array(calls)
    assert votes[:, :, 1].any()  # UAV-2, outvoted by both neighbours, refused no one
    assert not votes[:, :, [0, 2, 3, 4, 5, 6, 7]].any()  # the others never were
    # the ties (UAV-2 and its ring neighbours, one doubted and one agreeing) refused
    # from fusion only: the sensor test read every message, and isolated the bias in
    # every run exactly when the ungated fleet did
    gate = gates[0]
    assert gate.refused[:, 1].sum() > 0 and gate.kept[:, 1].sum() > 0
    np.testing.assert_array_equal(on.sensor, run_batch(ungated).sensor)


@pytest.mark.parametrize(("against", "agree", "out"), [
    (0, 0, False), (0, 2, False), (1, 1, True), (1, 2, False), (2, 1, False), (2, 2, True),
    (3, 3, True), (1, 0, False)])
def test_a_tie_is_as_many_doubted_as_agree(against, agree, out) -> None:
    assert tied(against, agree) is out
