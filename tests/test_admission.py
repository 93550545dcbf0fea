"""Forged or buggy neighbour estimates: refused before fusion, counted, the sender flagged.

The attack: estimates "from UAV 4" with a state of 1e30, negative variances,
a covariance that is not positive definite, or a final estimate stamped t = 1e6 s, sent to
UAV 3 alongside UAV 4's real ones. The fleet here is the per-follower core run over a
sampled world, as `evaluation.reference` runs it, with the forgeries slipped into UAV 3's
inbox at every round of every step from t = 10 s.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np
import pytest

from fleettrack.core.admission import CLEAR_AFTER_S, implausible, untimely
from fleettrack.core.follower import Follower
from fleettrack.core.limits import LIMITS, check, cholesky
from fleettrack.core.types import (
    FINAL_STAGE,
    Contribution,
    Estimate,
    FaultKind,
    Observation,
    Verdict,
    VerdictState,
)
from fleettrack.rules.relay.core import RelayMessage
from fleettrack.scenario import load_scenario
from fleettrack.scenario.world import World, generate
from tests.conftest import shortened

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]
FORGE_FROM_S = 10.0
VICTIM, SPOOFED = 3, 4

Message = Estimate | Contribution | RelayMessage
Forge = Callable[[Message], Message | None]
"""A forged copy of a real message, or None (nothing forged this time)."""


def _huge(m: Message) -> Message:
    if isinstance(m, Contribution):
        return dataclasses.replace(m, values=(1e30,) * m.dim + m.values[m.dim:])
    assert isinstance(m, Estimate)
    return dataclasses.replace(m, x=np.full_like(m.x, 1e30))


def _negative_variance(m: Message) -> Message:
    if isinstance(m, Contribution):
        return dataclasses.replace(m, values=m.values[:m.dim] + tuple(-abs(v) - 1.0
                                                                       for v in m.values[m.dim:]))
    assert isinstance(m, Estimate)
    return dataclasses.replace(m, P=-np.abs(m.P) - np.eye(m.P.shape[0]))


def _not_pd(m: Message) -> Message:
    """Positive variances, but a correlation beyond 1: the matrix is indefinite."""
    if isinstance(m, Contribution):
        P = m.P
        P[0, 1] = P[1, 0] = 10.0 * (P[0, 0] + P[1, 1])
        n = m.dim
        iu = np.triu_indices(n)
        return dataclasses.replace(m, values=m.values[:n] + tuple(P[iu].tolist()))
    assert isinstance(m, Estimate)
    P = m.P.copy()
    P[0, 1] = P[1, 0] = 10.0 * (P[0, 0] + P[1, 1])
    return dataclasses.replace(m, P=P)


def _far_future(m: Message) -> Message:
    """A final estimate, true in its numbers, stamped t = 1e6 s."""
    if isinstance(m, Contribution):
        return dataclasses.replace(m, t_s=1e6)
    assert isinstance(m, Estimate)
    return dataclasses.replace(m, t_s=1e6, stage=FINAL_STAGE, information=False)


FORGERIES: dict[str, Forge] = {
    "huge state": _huge,
    "negative variance": _negative_variance,
    "not positive definite": _not_pd,
    "far future": _far_future,
}


@dataclasses.dataclass
class Flight:
    rmse: np.ndarray  # (N,) 2-D position RMSE over t >= score_from_s
    verdicts: list[Verdict]
    followers: list[Follower]
    forged: int


Ahead = Callable[[int], list[tuple[int, Message]]]
"""The forgeries (receiver, message) delivered after step k's finals, before step k + 1."""


def _fly(world: World, forge: Forge | None, cut_from_s: float | None = None,
         ahead: Ahead | None = None) -> Flight:
    """`run_reference`'s loop, with forged copies of UAV 4's messages (made from its real
    ones) delivered to UAV 3 after each real one; from `cut_from_s`, the link 4 -> 3 cut;
    `ahead`'s forgeries delivered between steps."""
    sc = world.scenario
    N, K, run = sc.n_uavs, world.steps, 0
    x0, P0 = sc.prior()
    followers = [Follower(sc.follower_config(i + 1), x0, P0, 0.0) for i in range(N)]
    sides = [sc.graph.neighbours(i + 1) for i in range(N)]
    verdicts: list[Verdict] = []
    xs = np.empty((K, N, 2))
    forged = 0

    def deliver(k: int, stage: int, messages: list[Message]) -> None:
        nonlocal forged
        t = float(world.t_s[k])
        for i, f in enumerate(followers):
            for side, j in enumerate(sides[i]):
                cut = cut_from_s is not None and t >= cut_from_s and (i + 1, j) == (VICTIM,
                                                                                   SPOOFED)
                if world.link_ok[run, k, stage, i, side] and not cut:
                    f.receive(messages[j - 1])
                if forge is not None and t >= FORGE_FROM_S and (i + 1, j) == (VICTIM, SPOOFED):
                    fake = forge(messages[j - 1])
                    if fake is not None:
                        f.receive(fake)
                        forged += 1

    for k in range(K):
        t = float(world.t_s[k])
        messages: list[Message] = []
        for i, f in enumerate(followers):
            obs = None
            if world.delivered[run, k, i]:
                z = world.z[run, k, i]
                obs = Observation(t, (float(z[0]), float(z[1])), tuple(world.var_m2[i]))
            start = f.begin_step(t, obs)
            verdicts.extend(start.verdicts)
            messages.append(start.message)
        for stage in range(sc.fusion.rounds):
            deliver(k, stage, messages)
            messages = [f.advance() for f in followers]
        deliver(k, sc.fusion.rounds, messages)
        for i, fake in ahead(k) if ahead is not None else ():
            followers[i - 1].receive(fake)
            forged += 1
        for i, m in enumerate(messages):
            assert isinstance(m, Estimate)
            xs[k, i] = m.x[:2]
    scored = world.t_s >= sc.score_from_s
    err = xs[scored] - world.truth[run, scored][:, None, :2]
    rmse = np.sqrt(np.mean(np.sum(err**2, axis=-1), axis=0))
    return Flight(rmse, verdicts, followers, forged)


@pytest.fixture(scope="module")
def world() -> World:
    """nominal.toml's fleet, without the consistency gate (`gated_world` has it)."""
    sc = shortened(load_scenario(ROOT / "scenarios" / "nominal.toml"), 30.0)
    sc = dataclasses.replace(sc, score_from_s=FORGE_FROM_S, fdi=dataclasses.replace(
        sc.fdi, neighbour_gate_alpha=0.0))
    return generate(sc, runs=1, seed=7)


@pytest.fixture(scope="module")
def clean(world: World) -> Flight:
    return _fly(world, None)


@pytest.mark.heavy
@pytest.mark.parametrize("kind", list(FORGERIES))
def test_a_forged_estimate_is_refused_counted_and_its_sender_flagged(world, clean, kind):
    flight = _fly(world, FORGERIES[kind])
    victim = flight.followers[VICTIM - 1]
    # every forgery refused before fusion, and counted
    assert flight.forged > 0
    assert victim.counters.messages_implausible == flight.forged
    assert victim.admission.rejected[SPOOFED] == flight.forged
    assert sum(f.counters.messages_implausible for f in flight.followers) == flight.forged
    # no follower's RMSE moves by more than 5 % (it does not move at all: the real
    # messages are the ones fused)
    assert np.all(np.abs(flight.rmse / clean.rmse - 1.0) <= 0.05), (flight.rmse, clean.rmse)
    # the spoofed neighbour flagged by the victim, as a faulty sensor is, within 1 s
    flags = [v for v in flight.verdicts if v.kind is FaultKind.SENSOR and v.subject == SPOOFED
             and v.reporter == VICTIM and v.state is VerdictState.DETECTED]
    assert flags, flight.verdicts
    assert flags[0].t_s - FORGE_FROM_S <= 1.0
    assert flags[0].peer == SPOOFED
    # nobody else flagged anything the clean flight did not
    others = [v for v in flight.verdicts if v not in flags]
    assert [(v.reporter, v.kind, v.state) for v in others] == [
        (v.reporter, v.kind, v.state) for v in clean.verdicts]


@pytest.mark.heavy
def test_a_final_estimate_from_the_far_future_does_not_disable_cn_detection(world):
    """One forged final stamped t = 1e6 s at t = 10 s, then the link 4 -> 3 cut at 20 s:
    UAV 3 still detects the CN of UAV 4 within its timeout."""
    once = {"sent": False}

    def one_forgery(m: Message) -> Message | None:
        if once["sent"] or not isinstance(m, Estimate) or not m.is_final:
            return None
        once["sent"] = True
        return _far_future(m)

    cut_s = 20.0
    flight = _fly(world, one_forgery, cut_from_s=cut_s)
    assert once["sent"]
    cn = [v for v in flight.verdicts if v.kind is FaultKind.CN and v.reporter == VICTIM
          and v.peer == SPOOFED and v.state is VerdictState.DETECTED]
    timeout = world.scenario.fdi.cn_timeout_s
    assert cn and cut_s <= cn[0].t_s <= cut_s + timeout + 2 * world.scenario.dt_s, cn
    assert flight.followers[VICTIM - 1].counters.messages_implausible == 1
    assert flight.followers[VICTIM - 1].neighbour_finals[SPOOFED].t_s < 1e6


@pytest.mark.heavy
def test_a_flag_clears_once_the_neighbour_is_plausible_again(world):
    """Forgeries only between 10 s and 12 s: the flag is raised, then cleared
    CLEAR_AFTER_S after the last one."""
    def window(m: Message) -> Message | None:
        return _huge(m) if m.t_s < 12.0 else None

    flight = _fly(world, window)
    mine = [(v.state, v.t_s) for v in flight.verdicts
            if v.kind is FaultKind.SENSOR and v.subject == SPOOFED and v.reporter == VICTIM]
    assert [s for s, _ in mine] == [VerdictState.DETECTED, VerdictState.CLEARED]
    assert 12.0 + CLEAR_AFTER_S - 0.2 <= mine[1][1] <= 12.0 + CLEAR_AFTER_S + 0.2


OFFSET_M = 10.0


def _believable(m: Message) -> Message:
    """A forgery within every physical limit: the real state moved OFFSET_M east, claimed
    ten times surer than the real one."""
    if isinstance(m, Contribution):
        Y = m.P * 10.0
        x = np.linalg.solve(m.P, np.array(m.values[:m.dim]))
        x[0] += OFFSET_M
        iu = np.triu_indices(m.dim)
        return dataclasses.replace(m, values=tuple((Y @ x).tolist()) + tuple(Y[iu].tolist()))
    assert isinstance(m, Estimate) and not m.information
    x = m.x.copy()
    x[0] += OFFSET_M
    return dataclasses.replace(m, x=x, P=m.P / 10.0)


@pytest.fixture(scope="module")
def gated_world(world: World) -> World:
    sc = world.scenario
    return dataclasses.replace(world, scenario=dataclasses.replace(
        sc, fdi=dataclasses.replace(sc.fdi, neighbour_gate_alpha=1e-6)))


@pytest.mark.heavy
def test_a_believable_forgery_poisons_an_ungated_fleet(world, clean):
    """The attack the gate is for: the forgeries pass every limit, and once fused they
    mislead the whole fleet (only when its estimates are already far gone do the limits
    catch anything)."""
    flight = _fly(world, _believable)
    victim = flight.followers[VICTIM - 1]
    assert victim.counters.messages_inconsistent == 0
    assert victim.counters.messages_implausible < flight.forged / 2
    assert np.all(flight.rmse > 1.5 * clean.rmse), (flight.rmse, clean.rmse)


@pytest.mark.heavy
def test_the_consistency_gate_refuses_a_believable_forgery_and_flags_its_sender(gated_world,
                                                                                clean):
    gated_clean = _fly(gated_world, None)
    # the gate costs an honest fleet nothing: nothing refused, the same track
    assert sum(f.counters.messages_inconsistent for f in gated_clean.followers) == 0
    np.testing.assert_allclose(gated_clean.rmse, clean.rmse, rtol=1e-12)
    flight = _fly(gated_world, _believable)
    victim = flight.followers[VICTIM - 1]
    assert flight.forged > 0
    assert victim.counters.messages_inconsistent == flight.forged
    assert victim.admission.rejected[SPOOFED] == flight.forged
    assert np.all(np.abs(flight.rmse / clean.rmse - 1.0) <= 0.05), (flight.rmse, clean.rmse)
    flags = [v for v in flight.verdicts if v.kind is FaultKind.SENSOR and v.subject == SPOOFED
             and v.reporter == VICTIM and v.state is VerdictState.DETECTED]
    assert flags and flags[0].t_s - FORGE_FROM_S <= 1.0, flight.verdicts
    assert "m from ours" in str(victim.admission.last_reason)


def test_the_gate_is_named_where_it_cannot_run(tmp_path):
    from fleettrack.evaluation.batch import unsupported
    from fleettrack.scenario import ScenarioError

    text = (ROOT / "scenarios" / "nominal.toml").read_text()
    gated = tmp_path / "gated.toml"
    gated.write_text(text.replace("[fdi]", "[fdi]\nneighbour_gate_alpha = 1e-6", 1))
    assert unsupported(load_scenario(gated)) is None  # the Monte Carlo engine runs it
    relay = tmp_path / "relay.toml"
    relay.write_text((ROOT / "scenarios" / "relay-16.toml").read_text().replace(
        "[fdi]", "[fdi]\nneighbour_gate_alpha = 1e-6", 1))
    with pytest.raises(ScenarioError, match="neighbour_gate_alpha.*relay"):
        load_scenario(relay)


def test_plausible_messages_pass_and_each_bad_number_has_its_reason():
    x = np.array([100.0, -50.0, 8.0, 6.0])
    P = np.diag([4.0, 4.0, 1.0, 1.0])
    good = Estimate(4, 1.0, FINAL_STAGE, x, P)
    assert implausible(good) is None and untimely(good, 1.0, 0.1) is None
    assert "position" in str(implausible(dataclasses.replace(good, x=x * 1e30)))
    fast = x.copy()
    fast[2] = 1e5
    assert "velocity" in str(implausible(dataclasses.replace(good, x=fast)))
    assert "positive definite" in str(implausible(dataclasses.replace(good, P=-P)))
    assert "variance" in str(implausible(dataclasses.replace(good, P=P * 1e20)))
    assert "ahead" in str(untimely(dataclasses.replace(good, t_s=1e6), 1.0, 0.1))
    assert untimely(dataclasses.replace(good, t_s=1.2), 1.0, 0.1) is None  # a step ahead
    # information form: the state is Y^-1 (Y x)
    Y = np.linalg.inv(P)
    info = Estimate(4, 1.0, 0, Y @ x, Y, information=True)
    assert implausible(info) is None
    assert "position" in str(implausible(dataclasses.replace(info, x=Y @ (x * 1e30))))
    relay = RelayMessage(4, 1.0, 0, (0, 0, 0), (((1, 0), (1.0, 2.0, 9.0, 9.0)),))
    assert implausible(relay) is None
    bad = RelayMessage(4, 1.0, 0, (0, 0, 0), (((1, 0), (1e30, 2.0, 9.0, 9.0)),))
    assert "observation" in str(implausible(bad))
    bad = RelayMessage(4, 1.0, 0, (0, 0, 0), (((1, 0), (1.0, 2.0, -9.0, 9.0)),))
    assert "variance" in str(implausible(bad))


def test_cholesky_is_numpys_and_refuses_what_is_not_positive_definite(rng):
    for n in (2, 4):
        for _ in range(20):
            A = rng.standard_normal((n, n))
            S = A @ A.T + 0.1 * np.eye(n)
            iu = np.triu_indices(n)
            L = cholesky(S[iu].tolist(), n)
            assert L is not None
            np.testing.assert_allclose(np.array(L).reshape(n, n), np.linalg.cholesky(S),
                                       rtol=1e-12, atol=1e-12)
            assert cholesky((-S)[iu].tolist(), n) is None


def test_limits_name_the_field_and_the_range():
    with pytest.raises(ValueError) as exc:
        check("x", 1e39, "bias_m")
    assert str(exc.value).startswith("x: must be in [-10000, 10000] m")
    assert "\n" not in str(exc.value)
    assert check("x", 10.0, "bias_m") == 10.0
    for limit in LIMITS.values():
        assert limit.lo <= limit.hi


# -- the companion: real MAVLink framing, the codec's decode, the same admission ----------


@pytest.mark.io
def test_a_companion_refuses_forged_estimates_off_the_wire_and_flags_the_sender(tmp_path):
    """Forged FLEET_ESTIMATE datagrams "from UAV 4" (its ids, unsigned, as in the attack)
    into companion 3's port handler: finite, so the codec passes them; the core's admission
    refuses each one, counts it, and the next tick flags UAV 4."""
    import asyncio

    from companion.config import CompanionConfig
    from companion.node import CompanionNode
    from fleettrack.mavlink import codec as mc
    from fleettrack.mavlink import ids

    sc_path = tmp_path / "four.toml"
    sc_path.write_text((ROOT / "scenarios" / "nominal.toml").read_text()
                       .replace("uavs = 8", "uavs = 4"))
    node = CompanionNode(CompanionConfig(uav=VICTIM, scenario_path=str(sc_path)),
                         load_scenario(sc_path))
    x = np.array([1.0, 2.0, 8.0, 6.0])
    P = np.diag([4.0, 4.0, 1.0, 1.0])

    def wire(est: Estimate) -> bytes:
        return mc.Codec(SPOOFED, ids.COMPANION_COMPONENT).encode(mc.estimate_to_msg(est))

    def tick(t_s: float) -> bytes:
        msg = mc.dialect.MAVLink_local_position_ned_message(round(t_s * 1000), 0, 0, 0, 0, 0, 0)
        return mc.Codec(VICTIM, ids.AUTOPILOT_COMPONENT).encode(msg)

    real = Estimate(SPOOFED, 0.1, FINAL_STAGE, x, P)
    P_not_pd = P.copy()
    P_not_pd[0, 1] = P_not_pd[1, 0] = 100.0
    forged = [
        Estimate(SPOOFED, 0.1, FINAL_STAGE, np.full(4, 1e30), P),
        Estimate(SPOOFED, 0.1, FINAL_STAGE, x, -P),
        Estimate(SPOOFED, 0.1, FINAL_STAGE, x, P_not_pd),
        Estimate(SPOOFED, 1e6, FINAL_STAGE, x, P),
    ]

    async def go() -> None:
        node.on_datagram(tick(0.1), ("127.0.0.1", 1))
        for est in [real, *forged]:
            node.on_datagram(wire(est), ("127.0.0.1", 1))
        node.on_datagram(tick(0.2), ("127.0.0.1", 1))

    asyncio.run(go())
    f = node.follower
    assert node.codec.counters.bad_value == 0  # finite: the codec let them through
    assert f.counters.messages_implausible == len(forged)
    assert f.counters.messages_in == 1
    assert f.neighbour_finals[SPOOFED].t_s == pytest.approx(0.1)  # not the one from 1e6 s
    flags = [v for v in node.verdicts if v.kind is FaultKind.SENSOR and v.subject == SPOOFED]
    assert [(v.reporter, v.state, v.t_s) for v in flags] == [
        (VICTIM, VerdictState.DETECTED, pytest.approx(0.2))]


# -- one live check: a real fleet, forgeries on companion 3's port -------------------------


LIVE_N = 4
LIVE_SCENARIO = (ROOT / "scenarios" / "nominal.toml").read_text() \
    .replace("uavs = 8", f"uavs = {LIVE_N}").replace("score_from_s = 20.0", "score_from_s = 3.0")


def _live_forgeries(attacker, k: int) -> list:
    """Every kind of forgery, "from UAV 4" to companion 3, aimed at step k: a state of
    1e30, negative variances, a covariance that is not positive definite (at stage 0 and
    final), and a true final estimate stamped t = 1e6 s."""
    from fleettrack.mavlink import codec as mc
    from fleettrack.mavlink import ids

    k = min(k, len(attacker.t_s) - 1)
    t = float(attacker.t_s[k])
    x = np.array(attacker.truth[k], dtype=float)
    P = np.eye(4)
    not_pd = P.copy()
    not_pd[0, 1] = not_pd[1, 0] = 5.0
    sender = (SPOOFED, ids.COMPANION_COMPONENT)
    out = []
    for stage in (0, FINAL_STAGE):
        for est in (Estimate(SPOOFED, t, stage, np.full(4, 1e30), P),
                    Estimate(SPOOFED, t, stage, x, -P),
                    Estimate(SPOOFED, t, stage, x, not_pd)):
            out.append((VICTIM, sender, mc.estimate_to_msg(est)))
    out.append((VICTIM, sender, mc.estimate_to_msg(Estimate(SPOOFED, 1e6, FINAL_STAGE, x, P))))
    return out


@pytest.mark.fleet
@pytest.mark.timeout(240)
def test_a_live_fleet_refuses_forged_estimates_and_flags_the_sender(tmp_path) -> None:
    """The attack on a real unsigned fleet (4 followers, lockstep): forged
    estimates on companion 3's port at ten times the step rate. Every one is refused and
    counted by companion 3, which flags UAV 4 within 1 s; no estimate changes (the rerun
    of the recorded run, which never saw the forgeries, is identical) and every RMSE stays
    that of a clean fleet."""
    import json
    import types

    from benchmarks.bench_spoof import Attacker, rmse_per_uav
    from fleettrack.launcher import Fleet
    from tests.fleet_helpers import fleet_spec
    from tools.rerun import rerun

    scenario = tmp_path / "four.toml"
    scenario.write_text(LIVE_SCENARIO)
    spec = fleet_spec(tmp_path / "run", scenario=scenario, duration_s=20.0, speed=2.0,
                      extra_sim_args=("--wait-followers", "90"))
    fleet = Fleet(spec)
    attacker = None
    started_s = None
    try:
        fleet.start()
        deadline = time.monotonic() + 90
        while fleet.sim_time_s < 1.0 and time.monotonic() < deadline:
            fleet.poll_tap()
            time.sleep(0.02)
        sc = load_scenario(scenario)
        attacker = Attacker(scenario=sc, seed=sc.seed, base_port=spec.base_port,
                            speed=spec.speed, sim_time=lambda: fleet.sim_time_s)
        attacker.forgeries = types.MethodType(_live_forgeries, attacker)  # type: ignore
        started_s = fleet.sim_time_s
        attacker.start()
        code = fleet.wait(timeout_s=180)
    finally:
        if attacker is not None:
            attacker.join()
        codes = fleet.stop()
    out = spec.out_dir
    assert code == 0 and set(codes.values()) == {0}, codes
    sent = attacker.sent["forged"]
    assert sent > 1000, attacker.sent
    st = json.loads((out / f"uav{VICTIM}-stats.json").read_text())
    refused = st["core"]["messages_implausible"]
    assert 0.95 * sent <= refused <= sent, (refused, sent, st["codec"])
    flags = [v for v in st["verdicts"] if v["kind"] == "SENSOR" and v["subject"] == SPOOFED
             and v["state"] == "DETECTED"]
    assert flags and flags[0]["t_s"] - started_s <= 1.0, (started_s, st["verdicts"])
    result = rerun(out / "run.tlog")
    assert result.identical, [(f.uav, f.verdict, f.why) for f in result.followers]
    rmse = rmse_per_uav(out, 3.0)
    assert all(r < 1.0 for r in rmse), rmse


def test_a_recorded_estimate_from_the_far_future_sizes_nothing(tmp_path) -> None:
    """A forged FLEET_ESTIMATE stamped far ahead that reached the recorder: the scorer
    sized its arrays by it before (t = 1e6 s: 10^7 steps, 8.6 GB; here 1e5 s, which
    asked for under 1 GB); now the truth bounds them."""
    from fleettrack.evaluation.runlog import load_run
    from fleettrack.mavlink import codec as mc
    from fleettrack.mavlink import ids
    from fleettrack.mavlink.geo import Home
    from sim.records import header_msgs

    text = (ROOT / "scenarios" / "nominal.toml").read_text().replace("uavs = 8", "uavs = 4") \
        .replace("score_from_s = 20.0", "score_from_s = 0.0")
    sc = load_scenario_text(tmp_path, text)
    home = Home(sc.home.lat_deg, sc.home.lon_deg, sc.home.alt_m)
    ground = mc.Codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT)
    out = bytearray()
    t_us = 10**15

    def put(codec: mc.Codec, msg) -> None:
        nonlocal t_us
        t_us += 1000
        out.extend(t_us.to_bytes(8, "big") + codec.encode(msg))

    for m in header_msgs({"scenario": "four", "scenario_toml": text, "seed": 1}):
        put(ground, m)
    P = np.eye(4)
    for k in range(10):
        t = (k + 1) * sc.dt_s
        x = np.array([8.0 * t, 6.0 * t, 8.0, 6.0])
        put(ground, mc.truth_msg(t, x, home))
        for uav in range(1, 5):
            put(mc.Codec(uav, ids.COMPANION_COMPONENT),
                mc.estimate_to_msg(Estimate(uav, t, FINAL_STAGE, x + 0.1, P)))
    put(mc.Codec(SPOOFED, ids.COMPANION_COMPONENT),
        mc.estimate_to_msg(Estimate(SPOOFED, 1e5, FINAL_STAGE, np.zeros(4), P)))
    path = tmp_path / "run.tlog"
    path.write_bytes(bytes(out))
    run = load_run(path)
    assert run.est_x.shape[0] == 10 and run.truth.shape[0] == 10
    np.testing.assert_allclose(run.est_x[:, SPOOFED - 1, 0], 8.0 * sc.dt_s * np.arange(1, 11)
                               + 0.1)  # its real estimates, not the forged one


def load_scenario_text(tmp_path, text: str):
    p = tmp_path / "four.toml"
    p.write_text(text)
    return load_scenario(p)


def test_one_observation_per_instant_refuses_a_contested_instant_whole():
    from fleettrack.core.admission import OneObservationPerInstant

    g = OneObservationPerInstant()
    var = (9.0, 9.0)
    assert g.take(0.1, (1.0, 2.0), var) and g.take(0.1, (1.0, 2.0), var)  # a repeat
    assert not g.take(0.1, (11.0, 2.0), var) and g.contested(0.1)
    assert not g.take(0.1, (1.0, 2.0), var)  # the real one too, from now on
    assert g.take(0.1, (11.0, 2.0), var, source="target")  # another source's instant
    assert g.take(0.2, (1.0, 2.0), var) and not g.contested(0.2)
    assert not g.take(0.2, (1.0, 2.0), (1.0, 1.0))  # a different variance differs too
    g.forget(0.15)
    assert not g.contested(0.1) and g.take(0.1, (5.0, 5.0), var) and g.contested(0.2)


def _gated_ring(rng: np.random.Generator, sensor_test: str = "prediction") -> list:
    """Three followers on a ring with the gate on (CI, one round), ten honest steps in:
    each follower's next step begun, its neighbours' first-round messages returned."""
    from fleettrack.core.fdi import FdiConfig
    from fleettrack.core.follower import Follower, FollowerConfig, FusionConfig
    from fleettrack.core.models import ConstantVelocity
    from tests.conftest import Scene, observe

    fusion = FusionConfig(rule="ci", iterations=1)
    fdi = FdiConfig(neighbour_gate_alpha=1e-6, sensor_test=sensor_test)
    x0, P0 = np.array([0.0, 0.0, 8.0, 6.0]), np.diag([100.0, 100.0, 9.0, 9.0])
    scene = Scene([Follower(FollowerConfig(uav=i, n=3, model=ConstantVelocity(0.01), dt_s=0.1,
                                           fusion=fusion, fdi=fdi), x0, P0, 0.0)
                   for i in (1, 2, 3)])
    for k in range(1, 11):
        scene.step(k * 0.1, {i: observe(rng, k * 0.1) for i in (1, 2, 3)})
    t = 1.1
    return [f.begin_step(t, observe(rng, t)).message for f in scene.followers] + [scene]


def _far(m: Estimate) -> Estimate:
    x = m.x.copy()
    x[0] += 50.0
    return dataclasses.replace(m, x=x, P=m.P / 10.0)


def test_the_gate_refuses_a_neighbour_the_others_outvote():
    _, m2, m3, scene = _gated_ring(np.random.default_rng(29))
    f1 = scene.followers[0]
    assert not m2.information and f1.counters.messages_inconsistent == 0
    heard = f1.counters.messages_in
    f1.receive(_far(m2))  # doubted: it does not complete the round
    assert not f1.round_complete()
    f1.receive(m3)
    assert not f1.round_complete()  # 2's own message is still awaited
    f1.advance()  # (its round timed out): 3 agrees, 2 does not: 2 is refused
    assert f1.counters.messages_inconsistent == 1 and f1.counters.messages_in == heard + 1
    assert f1.admission.rejected[2] == 1 and f1.admission.rejected[3] == 0


def test_a_follower_that_disagrees_with_most_of_its_neighbours_refuses_no_one():
    _, m2, m3, scene = _gated_ring(np.random.default_rng(29))
    f1 = scene.followers[0]
    heard = f1.counters.messages_in
    f1.receive(_far(m2))
    f1.receive(_far(m3))
    assert f1.round_complete() is False
    f1.advance()  # both doubted: the suspect is its own estimate
    assert f1.counters.messages_inconsistent == 0 and f1.counters.messages_in == heard + 2
    assert not any(f1.admission.rejected.values())
    f1.receive(dataclasses.replace(_far(m2), stage=FINAL_STAGE))
    assert f1.counters.messages_inconsistent == 0  # nor its neighbours' finals that step
    before = f1.neighbour_finals[2]
    # but a final stamped after that step is no part of the vote: refused, not kept (50 m
    # the other way: its estimate took the two it let through)
    x = m2.x.copy()
    x[0] -= 50.0
    f1.receive(dataclasses.replace(m2, x=x, P=m2.P / 10.0, stage=FINAL_STAGE,
                                   t_s=m2.t_s + 0.2))
    assert f1.counters.messages_inconsistent == 1 and f1.admission.rejected[2] == 1
    assert f1.neighbour_finals[2] is before


def test_a_tie_refuses_from_fusion_but_keeps_the_sensor_tests_evidence():
    """One neighbour doubted, one agreeing: the doubted first-round message is refused
    (counted, its sender flagged, not fused) but the neighbour observation test still
    reads the observation it carries; the doubted final is refused and not kept."""
    _, m2, m3, scene = _gated_ring(np.random.default_rng(29), "neighbours")
    f1 = scene.followers[0]
    before = f1.neighbour_finals[2]
    f1.receive(_far(m2))
    f1.receive(m3)
    f1.advance()
    assert f1.admission.tied and not f1.admission.outvoted
    assert f1.counters.messages_inconsistent == 1 and f1.admission.rejected[2] == 1
    seen = f1._round_obs  # the neighbours' observations the sensor test read
    assert [o is not None for o in seen] == [True, True]
    # refused from fusion: the estimate did not move 50 m towards the doubted one
    assert f1.final is not None and abs(f1.final.x[0] - m3.x[0]) < 5.0
    final = dataclasses.replace(_far(m2), stage=FINAL_STAGE)
    f1.receive(final)
    assert f1.counters.messages_inconsistent == 2 and f1.admission.rejected[2] == 2
    assert f1.neighbour_finals[2] is before  # a forger's final never becomes the last


def test_a_forgery_beside_the_real_message_is_refused_and_kept_from_the_sensor_test():
    """A second message in a neighbour's name, inconsistent, beside the real ones of both
    neighbours: no tie (none doubted of those heard, two agree), so the forgery is refused
    and its final is not kept either."""
    _, m2, m3, scene = _gated_ring(np.random.default_rng(29))
    f1 = scene.followers[0]
    before = f1.neighbour_finals[2]
    f1.receive(_far(m2))
    f1.receive(m2)
    f1.receive(m3)
    assert f1.round_complete()
    f1.advance()
    assert not f1.admission.tied and not f1.admission.outvoted
    assert f1.counters.messages_inconsistent == 1
    f1.receive(dataclasses.replace(_far(m2), stage=FINAL_STAGE))
    assert f1.counters.messages_inconsistent == 2
    assert f1.neighbour_finals[2] is before


def test_a_contested_instant_is_settled_by_the_prediction():
    from fleettrack.core.admission import OneObservationPerInstant, innovation2
    from fleettrack.core.models import ConstantVelocity

    model = ConstantVelocity(0.01)
    x, P = np.array([0.0, 0.0, 1.0, 0.0]), np.diag([0.5, 0.5, 0.1, 0.1])
    var = (9.0, 9.0)

    def fits(t_s: float):
        return lambda c: innovation2(model, x, P, 1.0, t_s, c)

    assert fits(1.1)(((0.1, 0.0), var)) < 1e-6  # where the prediction puts it
    assert 10.0 < fits(1.1)(((10.1, 0.0), var)) < 11.0  # 10 m off, 3.3 sigma
    g = OneObservationPerInstant()
    contests = [(1.1, [(20.1, 0.0), (0.1, 0.0), (20.1, 0.0)], "kept", (0.1, 0.0)),  # real last
                (1.2, [(0.2, 0.0), (20.2, 0.0), (20.2, 5.0)], "kept", (0.2, 0.0)),  # real first
                (1.3, [(10.3, 0.0), (-10.0, 0.0)], "none", None),
                (1.4, [(0.4, 0.0), (1.4, 0.0)], "several", None),
                # 10 m off is beyond the keep quantile but not beyond the refute one: the
                # prediction cannot rule the forgery out, the instant is refused
                (1.5, [(0.5, 0.0), (10.5, 0.0)], "several", None)]
    for t_s, copies, _, _ in contests:
        taken = [g.take(t_s, z, var) for z in copies]
        assert taken[0] and not any(taken[1:])  # the first, until contested
        assert g.contested(t_s)
    assert [t for _, t in g.unsettled(1.3)] == [1.1, 1.2, 1.3]
    for t_s, _, case, kept in contests:
        copy, how = g.settle(t_s, fits(t_s))
        assert how == case and copy == (None if kept is None else (kept, var))
    assert not g.unsettled(2.0)
    assert not g.take(1.1, (0.1, 0.0), var)  # settled: a later copy is refused
    assert g.take(1.6, (0.6, 0.0), var) and not g.unsettled(2.0)  # no contest: no settling


def test_an_instant_with_too_many_copies_is_refused_whole():
    from fleettrack.core.admission import OneObservationPerInstant

    g = OneObservationPerInstant()
    var = (9.0, 9.0)
    for i in range(OneObservationPerInstant.MAX_COPIES + 3):
        g.take(1.0, (float(i), 0.0), var)
    assert g.settle(1.0, lambda c: 0.0 if c[0] == (0.0, 0.0) else 100.0) == (None, "several")


def _finals_ahead(world: World, ahead: int = 3, every: int = 6) -> Ahead:
    """What the live forger (`benchmarks/bench_spoof.py`) sends between steps: finals in
    every follower's both neighbours' names, of the truth OFFSET_M off with a small
    covariance, stamped `ahead` steps ahead of the follower's step (aimed at the next
    step by a clock ahead of it), only after every `every`-th step (the forger's clock
    stalls now and then, so a forged final is still the newest one steps later, and the
    sensor test predicts it to the follower's step)."""
    sc = world.scenario
    sides = [sc.graph.neighbours(i) for i in range(1, sc.n_uavs + 1)]

    def forgeries(k: int) -> list[tuple[int, Message]]:
        if world.t_s[k] < FORGE_FROM_S or k % every or k + ahead >= world.steps:
            return []
        x = np.array(world.truth[0, k + ahead], dtype=float)
        x[:2] += OFFSET_M / np.sqrt(2.0)
        P = np.eye(x.shape[0]) * 0.1
        return [(i, Estimate(j, float(world.t_s[k + ahead]), FINAL_STAGE, x.copy(), P))
                for i, nb in enumerate(sides, 1) for j in nb]

    return forgeries


@pytest.mark.heavy
def test_the_gate_refuses_forged_finals_stamped_steps_ahead(gated_world, clean):
    """The live attack on every follower: believable finals in both neighbours' names,
    stamped a few steps ahead. The gate tests them as it tests every estimate (the own
    estimate predicted to their time): all refused, their senders flagged, and no
    follower's RMSE moves by more than 5 % (unrefused, they become the neighbours' last
    finals, mislead the sensor test into isolating the follower's own sensor, and with
    it isolated the gate no longer asks: the fleet is carried off)."""
    flight = _fly(gated_world, None, ahead=_finals_ahead(gated_world))
    assert flight.forged > 0
    assert sum(f.counters.messages_inconsistent for f in flight.followers) == flight.forged
    assert np.all(np.abs(flight.rmse / clean.rmse - 1.0) <= 0.05), (flight.rmse, clean.rmse)
    for f in flight.followers:
        assert all(e.t_s <= f.t_s for e in f.neighbour_finals.values())
    flags = {v.reporter for v in flight.verdicts if v.kind is FaultKind.SENSOR
             and v.subject != v.reporter and v.state is VerdictState.DETECTED
             and v.t_s - FORGE_FROM_S <= 1.0}
    assert flags == set(range(1, gated_world.scenario.n_uavs + 1))
