"""The vectorized engine against the per-follower reference core, on the same World."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from fleettrack.core import models
from fleettrack.core.follower import FusionConfig
from fleettrack.core.topology import TopologySpec
from fleettrack.core.types import FaultKind, VerdictState
from fleettrack.evaluation.batch import BatchResult, run_batch, unsupported
from fleettrack.evaluation.reference import RunResult, run_reference
from fleettrack.scenario import Scenario, load_scenario
from fleettrack.scenario.spec import FaultSpec
from fleettrack.scenario.world import World, generate
from tests.conftest import SCENARIO_DIR, SHIPPED_SCENARIOS, filterpy_filter, inner_loop, shortened

TOL = 1e-9
RUNS = 2
SEED = 4242


def scenario(stem: str, duration_s: float = 30.0, **changes) -> Scenario:
    sc = shortened(load_scenario(SCENARIO_DIR / f"{stem}.toml"), duration_s)
    return dataclasses.replace(sc, **changes)


def stiff(stem: str, duration_s: float) -> Scenario:
    sc = scenario(stem, duration_s)
    return dataclasses.replace(sc, target=dataclasses.replace(sc.target, q_a=0.01))


def fault(type_: str, uavs: tuple[int, ...], start_s: float, **kw) -> FaultSpec:
    return FaultSpec(type=type_, uavs=uavs, start_s=start_s, **kw)


def flag_states(ref: RunResult, world: World) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reference's verdict events replayed into (K, N) LOC, (K, N, D) CN, (K, N) SENSOR."""
    return flag_states_all(ref, world)[:3]


def flag_states_all(ref: RunResult, world: World
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """... and (K, N) TRACK (lost track)."""
    sc = world.scenario
    K, N, D = world.steps, sc.n_uavs, sc.graph.degree()
    loc = np.zeros((K, N), dtype=bool)
    cn = np.zeros((K, N, D), dtype=bool)
    sensor = np.zeros((K, N), dtype=bool)
    changes: dict[int, list] = {}
    for v in ref.verdicts:
        k = int(round(v.t_s / sc.dt_s)) - 1
        assert abs(world.t_s[k] - v.t_s) < 1e-9  # verdicts are stamped with step times
        assert v.subject == v.reporter
        changes.setdefault(k, []).append(v)
    state_loc = np.zeros(N, dtype=bool)
    state_cn = np.zeros((N, D), dtype=bool)
    state_sensor = np.zeros(N, dtype=bool)
    track = np.zeros((K, N), dtype=bool)
    state_track = np.zeros(N, dtype=bool)
    for k in range(K):
        for v in changes.get(k, []):
            on = v.state is VerdictState.DETECTED
            i = v.reporter - 1
            if v.kind is FaultKind.LOC:
                assert state_loc[i] != on
                state_loc[i] = on
            elif v.kind is FaultKind.CN:
                side = sc.graph.neighbours(v.reporter).index(v.peer)
                assert state_cn[i, side] != on
                state_cn[i, side] = on
            elif v.kind is FaultKind.TRACK:
                assert state_track[i] != on
                state_track[i] = on
            else:
                assert v.kind is FaultKind.SENSOR
                assert state_sensor[i] != on
                state_sensor[i] = on
        loc[k], cn[k], sensor[k], track[k] = state_loc, state_cn, state_sensor, state_track
    return loc, cn, sensor, track


def centralized_err2(world: World, run: int) -> np.ndarray:
    """A plain filterpy KF over every delivered observation (sequential updates); for a
    model that adapts, its process-noise levels weighed by the step's observations
    combined, and the final's inflation added (`TrackFilter.adapt`, `inflation`)."""
    sc = world.scenario
    kf, u = filterpy_filter(sc)
    modes = sc.model().adaptation(*sc.prior())
    out = np.empty(world.steps)
    for k in range(world.steps):
        kf.predict(u=u)
        got = np.flatnonzero(world.delivered[run, k])
        if modes is not None:
            zbar = Rbar = None
            if got.size:
                info = sum(1.0 / world.var_m2[i] for i in got)
                zbar = sum(world.z[run, k, i] / world.var_m2[i] for i in got) / info
                Rbar = np.diag(1.0 / info)
            modes.advance(zbar, Rbar, sc.dt_s)
        for i in got:
            kf.update(world.z[run, k, i], R=np.diag(world.var_m2[i]))
        if modes is not None:
            kf.P = kf.P + models.full_matrix(modes.inflation())
        e = kf.x[:2] - world.truth[run, k, :2]
        out[k] = e @ e
    return out


def check_against_reference(sc: Scenario, runs: int = RUNS, seed: int = SEED,
                            positions: np.ndarray | None = None) -> BatchResult:
    world = generate(sc, runs, seed, positions=positions)
    batch = run_batch(world, record=True)
    assert batch.x is not None and batch.P is not None
    for r in range(runs):
        ref = run_reference(world, r)
        np.testing.assert_allclose(batch.x[:, r], ref.x, rtol=TOL, atol=TOL)
        np.testing.assert_allclose(batch.P[:, r], ref.P, rtol=TOL, atol=TOL)
        loc, cn, sensor, track = flag_states_all(ref, world)
        assert batch.lost is not None
        np.testing.assert_array_equal(batch.lost[:, r], track)
        np.testing.assert_array_equal(batch.loc[:, r], loc)
        np.testing.assert_array_equal(batch.cn[:, r], cn)
        np.testing.assert_array_equal(batch.sensor[:, r], sensor)
        # the scores the engine derives agree with the reference's estimates too
        e = ref.x[:, :, :2] - world.truth[r][:, None, :2]
        np.testing.assert_allclose(batch.err2[:, r], (e**2).sum(-1), rtol=1e-7, atol=1e-12)
        nees = (e[..., 0] ** 2 / ref.P[..., 0, 0] + e[..., 1] ** 2 / ref.P[..., 1, 1]) / 2
        np.testing.assert_allclose(batch.nees[:, r], nees, rtol=1e-7, atol=1e-12)
        me = world.z[r] - world.truth[r][:, None, :2]
        me2 = np.where(world.delivered[r], (me**2).sum(-1), np.nan)
        np.testing.assert_allclose(batch.meas_err2[:, r], me2, rtol=1e-12)
        np.testing.assert_allclose(batch.central_err2[:, r], centralized_err2(world, r),
                                   rtol=1e-6, atol=1e-9)
    return batch


@pytest.mark.heavy
@pytest.mark.parametrize("path", inner_loop(SHIPPED_SCENARIOS, {"paper"},
                                             key=lambda p: p.stem))
def test_batch_equals_reference_on_shipped_scenarios(path: Path) -> None:
    sc = shortened(load_scenario(path), 30.0)
    why = unsupported(sc)
    if why is not None:  # a scenario the engine does not model: refused, never run wrong
        with pytest.raises(ValueError, match=re.escape(why)):
            run_batch(generate(sc, 1, SEED))
        return
    batch = check_against_reference(sc)
    if sc.faults:  # the comparison covered flags that actually came up
        assert batch.loc.any() or batch.cn.any() or batch.sensor.any()


VARIANTS = {
    "paper-ci": lambda: scenario("paper", 20.0, fusion=FusionConfig(rule="ci")),
    "paper-local": lambda: scenario("paper", 20.0, fusion=FusionConfig(rule="local")),
    "paper-lti-ci": lambda: scenario("paper-lti", 20.0, fusion=FusionConfig(rule="ci")),
    "paper-lti-local": lambda: scenario("paper-lti", 20.0, fusion=FusionConfig(rule="local")),
    "icf-1-iteration": lambda: scenario("paper", 20.0, fusion=FusionConfig(iterations=1)),
    "link-loss-icf": lambda: scenario(
        "paper", 20.0, links=dataclasses.replace(load_scenario(SCENARIO_DIR / "paper.toml").links,
                                                 loss_p=0.3)),
    "link-loss-ci": lambda: scenario(
        "nominal", 20.0, fusion=FusionConfig(rule="ci"),
        links=dataclasses.replace(load_scenario(SCENARIO_DIR / "nominal.toml").links, loss_p=0.3)),
    "drift-with-end": lambda: scenario(
        "nominal", 20.0, faults=(fault("drift", (3,), 6.0, end_s=14.0, x_m=1.5, y_m=-1.0),)),
    "bias-lti-with-end": lambda: scenario(
        "paper-lti", 20.0, faults=(fault("bias", (2,), 6.0, end_s=12.0, x_m=10.0),)),
    "neighbour-test-ci": lambda: scenario(
        "manoeuvre-bias", 40.0, fusion=FusionConfig(rule="ci")),
    "neighbour-test-with-loss": lambda: scenario(
        "manoeuvre-bias", 40.0, links=dataclasses.replace(
            load_scenario(SCENARIO_DIR / "paper.toml").links, loss_p=0.2),
        faults=load_scenario(SCENARIO_DIR / "manoeuvre-bias.toml").faults[:1] + (
            fault("bias", (2,), 15.0, end_s=30.0, x_m=10.0),
            fault("loc", (6,), 5.0, end_s=12.0),
            fault("intermittent", (4,), 2.0, p=0.3))),
    # a filter too stiff for the target (q_a 0.01 on 3 m/s^2 manoeuvres) loses the track:
    # lost-track tests, re-initialisations and TRACK verdicts must agree too
    "lost-track-stiff-filter": lambda: stiff("manoeuvre-bias", 60.0),
    "lost-track-stiff-filter-ci": lambda: dataclasses.replace(
        stiff("manoeuvre", 60.0), fusion=FusionConfig(rule="ci")),
    "sensor-zoo": lambda: scenario(
        "nominal", 20.0, faults=(
            fault("stuck", (4,), 8.0, end_s=12.0),
            fault("noise", (6,), 5.0, factor=25.0),
            fault("spike", (1,), 3.0, p=0.05, x_m=30.0),
            fault("intermittent", (2, 7), 2.0, p=0.3, burst=True, p_enter=0.1, p_exit=0.3),
            fault("cn", (8, 1), 4.0, end_s=9.0, direction="forward"),
            fault("link_loss", (5,), 6.0, p=0.5),
        )),
}


def adaptive(stem: str, duration_s: float, **changes) -> Scenario:
    """A shipped scenario with the adaptive model (what a scenario naming no model runs)."""
    sc = scenario(stem, duration_s, **changes)
    return dataclasses.replace(sc, target=dataclasses.replace(sc.target, model="adaptive"))


VARIANTS.update({
    "adaptive-icf": lambda: adaptive("manoeuvre-bias", 20.0),
    "adaptive-ci": lambda: adaptive("manoeuvre", 20.0, fusion=FusionConfig(rule="ci")),
    "adaptive-local": lambda: adaptive("paper", 15.0, fusion=FusionConfig(rule="local")),
    "adaptive-prediction-test-loss": lambda: adaptive(
        "paper", 15.0, links=dataclasses.replace(
            load_scenario(SCENARIO_DIR / "paper.toml").links, loss_p=0.2)),
})


def on_graph(stem: str, duration_s: float, n: int, kind: str, k: int = 1,
             sensor_test: str = "neighbours", **changes) -> Scenario:
    """A shipped scenario on another graph and fleet size, with faults of every kind on
    its links and sensors (a CN fault on a link that is not a ring link)."""
    sc = scenario(stem, duration_s, n_uavs=n, topology=TopologySpec(kind, k),
                  radius_m=4.0 * n)
    sc = dataclasses.replace(sc, fdi=dataclasses.replace(sc.fdi, sensor_test=sensor_test))
    far = sc.graph.neighbours(1)[-1]  # the last slot: not a ring link
    faults = (
        fault("bias", (2,), 4.0, end_s=14.0, x_m=12.0),
        fault("loc", (n,), 6.0, end_s=11.0),
        fault("cn", (1, far), 3.0, end_s=9.0),
        fault("cn", (3, sc.graph.neighbours(3)[0]), 5.0, direction="forward"),
        fault("link_loss", (4,), 2.0, p=0.4),
        fault("intermittent", (5,), 1.0, p=0.3),
    )
    return dataclasses.replace(sc, faults=faults, **changes)


def without_loss(sc: Scenario) -> Scenario:
    return dataclasses.replace(sc, faults=tuple(f for f in sc.faults if f.type != "link_loss"))


GRAPHS = {
    "ring-k2-icf": lambda: on_graph("nominal", 20.0, 7, "ring-k", 2),
    "ring-k1-is-the-ring": lambda: on_graph("nominal", 20.0, 6, "ring-k", 1),
    "ring-k2-stiff-lost-track": lambda: on_graph(
        "manoeuvre-bias", 40.0, 8, "ring-k", 2,
        target=dataclasses.replace(load_scenario(SCENARIO_DIR / "manoeuvre-bias.toml").target,
                                   q_a=0.01)),
    "ring-k2-ci": lambda: on_graph("nominal", 20.0, 7, "ring-k", 2,
                                    fusion=FusionConfig(rule="ci")),
    "ring-k3-loss": lambda: on_graph(
        "nominal", 15.0, 9, "ring-k", 3,
        links=dataclasses.replace(load_scenario(SCENARIO_DIR / "nominal.toml").links,
                                  loss_p=0.2)),
    "complete-icf": lambda: on_graph("nominal", 20.0, 5, "complete"),
    "complete-even-ci": lambda: on_graph("nominal", 20.0, 6, "complete",
                                         fusion=FusionConfig(rule="ci")),
    "relay-ring": lambda: on_graph("nominal", 15.0, 8, "ring", sensor_test="prediction",
                                   fusion=FusionConfig("relay", 3)),
    "relay-ring-1-round-loss": lambda: on_graph(
        "nominal", 12.0, 7, "ring", sensor_test="prediction", fusion=FusionConfig("relay", 1),
        links=dataclasses.replace(load_scenario(SCENARIO_DIR / "nominal.toml").links,
                                  loss_p=0.3)),
    # runs know alike, then apart (losses drawn per run), then alike again
    "relay-loss-that-ends": lambda: dataclasses.replace(
        on_graph("nominal", 12.0, 8, "ring", sensor_test="prediction",
                 fusion=FusionConfig("relay", 2)),
        faults=(fault("link_loss", (3, 6), 2.0, end_s=5.0, p=0.5), fault("loc", (8,), 1.0),
                fault("cn", (1, 2), 3.0, end_s=7.0))),
    "relay-ring-k2": lambda: on_graph("nominal", 15.0, 9, "ring-k", 2,
                                      sensor_test="prediction", fusion=FusionConfig("relay", 2)),
    # no link loss: every run knows alike (one mask for all), with the CN faults' holes
    "relay-ring-k2-no-loss": lambda: without_loss(on_graph(
        "nominal", 15.0, 9, "ring-k", 2, sensor_test="prediction",
        fusion=FusionConfig("relay", 1))),  # one round: a window of D = 1
    "relay-complete": lambda: on_graph("nominal", 15.0, 5, "complete",
                                       sensor_test="prediction", fusion=FusionConfig("relay", 1)),
    "relay-lti": lambda: on_graph("paper-lti", 12.0, 7, "ring", sensor_test="prediction",
                                  fusion=FusionConfig("relay", 2)),
    "lagsum-ring": lambda: on_graph("nominal", 15.0, 8, "ring", sensor_test="prediction",
                                    fusion=FusionConfig("lagsum", 3)),
    "lagsum-ring-1-round-loss": lambda: on_graph(
        "nominal", 12.0, 7, "ring", sensor_test="prediction", fusion=FusionConfig("lagsum", 1),
        links=dataclasses.replace(load_scenario(SCENARIO_DIR / "nominal.toml").links,
                                  loss_p=0.3)),
    "lagsum-loss-that-ends": lambda: dataclasses.replace(
        on_graph("nominal", 12.0, 8, "ring", sensor_test="prediction",
                 fusion=FusionConfig("lagsum", 2)),
        faults=(fault("link_loss", (3, 6), 2.0, end_s=5.0, p=0.5), fault("loc", (8,), 1.0),
                fault("cn", (1, 2), 3.0, end_s=7.0))),
    "lagsum-ring-k2": lambda: on_graph("nominal", 15.0, 9, "ring-k", 2,
                                       sensor_test="prediction",
                                       fusion=FusionConfig("lagsum", 2)),
    "lagsum-ring-k2-no-loss": lambda: without_loss(on_graph(
        "nominal", 15.0, 10, "ring-k", 2, sensor_test="prediction",
        fusion=FusionConfig("lagsum", 1))),
    "lagsum-ring-lags": lambda: on_graph(
        "nominal", 12.0, 12, "ring", sensor_test="prediction",
        fusion=FusionConfig("lagsum", 1, lags=2),
        links=dataclasses.replace(load_scenario(SCENARIO_DIR / "nominal.toml").links,
                                  loss_p=0.2)),
    "lagsum-complete": lambda: on_graph("nominal", 15.0, 6, "complete",
                                        sensor_test="prediction",
                                        fusion=FusionConfig("lagsum", 1)),
    "complete-prediction-test": lambda: on_graph(
        "paper", 20.0, 5, "complete",
        fdi=dataclasses.replace(load_scenario(SCENARIO_DIR / "paper.toml").fdi,
                                sensor_test="prediction")),
}


@pytest.mark.heavy
@pytest.mark.parametrize("name", inner_loop(GRAPHS, {"ring-k2-icf", "relay-ring",
                                                     "lagsum-ring-k2"}))
def test_batch_equals_reference_on_other_graphs(name: str) -> None:
    sc = GRAPHS[name]()
    batch = check_against_reference(sc)
    assert batch.cn.any() and batch.loc.any()  # the faults were seen
    if sc.graph.degree() > 2:  # (on the ring, the cut links leave UAV-2 nobody to ask)
        assert batch.sensor.any()  # the bias was isolated: the d-neighbour test ran


def test_relay_batch_keeps_both_axes_apart_where_they_differ(monkeypatch) -> None:
    """The relay mirror keeps one axis's covariance when both axes are alike (always, with
    one sensor sigma); its two-axis path, forced here, is held to the core too."""
    from fleettrack.rules.relay import batch as batch_rules

    init = batch_rules.RelayBatch.__init__

    def apart(self, ctx):
        init(self, ctx)
        self.alike = False
        self._layout()

    monkeypatch.setattr(batch_rules.RelayBatch, "__init__", apart)
    check_against_reference(GRAPHS["relay-loss-that-ends"]())


@pytest.mark.heavy
def test_relay_batch_takes_every_path_to_the_known_sums(monkeypatch) -> None:
    """The relay mirror sums what each follower knows of a step as differences of prefix
    sums where each knows one run of followers (the same shifted run for every follower, or
    not), as a product with the mask where not, and per run where the runs' links differ:
    each path is taken in these cases, which are held to the core."""
    from fleettrack.rules.relay import batch as batch_rules

    taken: set[str] = set()
    spans_of, known = batch_rules.RelayBatch._spans_of, batch_rules.RelayBatch._known

    def record_spans(self, m):
        spans = spans_of(self, m)
        taken.add("product" if spans is None else
                  "shifted runs" if isinstance(spans, tuple) else "runs")
        return spans

    def record_known(self, s):
        if self.shared is None:
            taken.add("per run")
        return known(self, s)

    monkeypatch.setattr(batch_rules.RelayBatch, "_spans_of", record_spans)
    monkeypatch.setattr(batch_rules.RelayBatch, "_known", record_known)
    check_against_reference(GRAPHS["relay-ring-k2-no-loss"]())
    assert taken == {"product", "shifted runs", "runs"}
    check_against_reference(GRAPHS["relay-ring"]())  # a link loss: the runs know apart
    assert "per run" in taken


@pytest.mark.heavy
@pytest.mark.parametrize("name", inner_loop(VARIANTS, {
    "paper-ci", "link-loss-icf", "sensor-zoo", "bias-lti-with-end", "adaptive-icf"}))
def test_batch_equals_reference_on_variants(name: str) -> None:
    batch = check_against_reference(VARIANTS[name]())
    if name.startswith("lost-track"):  # not vacuous: the track was lost and re-initialised
        assert batch.lost is not None and batch.lost.any()


def test_batch_detects_what_it_should_on_the_paper_case() -> None:
    """Guard against a vacuous comparison: the flags the faults imply are raised."""
    sc = scenario("paper", 30.0)
    assert {f.start_s for f in sc.faults} == {20.0}
    world = generate(sc, 1, SEED)
    b = run_batch(world)
    after = world.t_s >= 20.3 - 1e-9  # last heard at 19.9 s; 20.3 - 19.9 > 0.35 s
    assert b.loc[after, 0, 4].all() and not b.loc[:, 0, :4].any()
    # UAV-3's right neighbour is 4, UAV-4's left neighbour is 3
    assert b.cn[after, 0, 2, 1].all() and b.cn[after, 0, 3, 0].all()
    assert b.cn[:, 0].sum() == b.cn[after, 0, 2, 1].sum() + b.cn[after, 0, 3, 0].sum()


def test_world_run_alone_equals_run_among_many() -> None:
    sc = scenario("paper", 10.0, links=dataclasses.replace(
        load_scenario(SCENARIO_DIR / "paper.toml").links, loss_p=0.2))
    sc = dataclasses.replace(sc, faults=sc.faults + (
        fault("intermittent", (1, 2), 1.0, p=0.4),
        fault("intermittent", (6,), 2.0, burst=True, p_enter=0.2, p_exit=0.4),
        fault("noise", (7,), 3.0, factor=4.0),
        fault("spike", (8,), 1.0, p=0.1, x_m=5.0),
        fault("link_loss", (2, 3), 0.0, p=0.3),
    ))
    many = generate(sc, 6, 99)
    for r in (0, 3, 5):
        alone = generate(sc, 1, 99, first_run=r)
        for name in ("truth", "z", "delivered", "link_ok"):
            np.testing.assert_array_equal(getattr(alone, name)[0], getattr(many, name)[r],
                                          err_msg=name)
        np.testing.assert_array_equal(alone.t_s, many.t_s)
    # different runs and different seeds do differ
    assert not np.array_equal(many.z[0], many.z[1])
    assert not np.array_equal(generate(sc, 1, 100).z[0], many.z[0])
    assert not many.delivered[:, :, 0].all() and not many.link_ok.all()
