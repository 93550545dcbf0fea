"""The number encoding (`fusion.encoding`): the rounding and the inflation
(`core.encoding`), FLEET_ESTIMATE_PACKED on the wire (`mavlink.encoding`), the Monte
Carlo engine against the core and the wire, and the budget choosing rounds and encoding."""

from __future__ import annotations

import dataclasses
import tomllib

import numpy as np
import pytest

from fleettrack.core import encoding as enc
from fleettrack.core import fusion
from fleettrack.core.budget import fit_encoding
from fleettrack.core.follower import Follower, FusionConfig
from fleettrack.core.radio import RadioSpec
from fleettrack.core.types import FINAL_STAGE, Contribution, Estimate, Observation
from fleettrack.evaluation.batch import RADIO_COUNTS, run_batch
from fleettrack.evaluation.reference import final_flags
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import encoding as packed
from fleettrack.mavlink import ids, wiresize
from fleettrack.scenario import ScenarioError, parse_scenario
from fleettrack.scenario.world import generate

PACKED = ("float32", "quantized", "float16")
RNG = np.random.default_rng(27)


def _estimate(info: bool, n: int = 4, far_m: float = 700.0) -> Estimate | Contribution:
    x = np.concatenate([RNG.uniform(-far_m, far_m, 2), RNG.uniform(-9, 9, n - 2)])
    A = RNG.normal(size=(n, n))
    P = A @ A.T * 0.2 + np.eye(n) * 0.3
    if info:
        v, V = fusion.to_information(x, 8 * P)
        return Contribution(3, 12.3, 1, n, fusion.pack_information(v, V))
    return Estimate(3, 12.3, FINAL_STAGE, x, P)


def _as_xP(m: Estimate | Contribution) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(m, Contribution):
        return fusion.from_information(*fusion.unpack_information(m.values, m.dim))
    return m.x, m.P


@pytest.mark.parametrize("encoding", PACKED)
@pytest.mark.parametrize("info", [True, False], ids=["information", "covariance"])
@pytest.mark.parametrize("n", [2, 4])
def test_the_wire_decodes_what_the_engines_receivers_read(encoding, info, n):
    """Packed, framed, decoded by the codec and unpacked: the core's `through`, to the
    bit, in a frame of the length the Monte Carlo engine counts."""
    tx, rx = mc.Codec(3, ids.COMPANION_COMPONENT), mc.Codec(4, ids.COMPANION_COMPONENT)
    for _ in range(20):
        m = _estimate(info, n)
        (raw,) = packed.encode_round(tx, m, 0, 0.1, encoding)
        # MAVLink 2 trims a zero last byte: a byte shorter, one frame in 256
        assert len(raw) in (wiresize.estimate_bytes(encoding, n),
                            wiresize.estimate_bytes(encoding, n) - 1)
        (got,) = rx.decode(raw)
        back, want = packed.unpack(got), enc.through(m, encoding)
        assert type(back) is type(want)
        if isinstance(want, Contribution):
            assert back.values == want.values
        else:
            assert np.array_equal(back.x, want.x) and np.array_equal(back.P, want.P)
            assert back.stage == FINAL_STAGE and back.uav == 3 and back.t_s == 12.3


def test_frame_sizes():
    assert wiresize.estimate_bytes("float64", 4) == wiresize.estimate_frame_bytes() == 136
    assert [wiresize.estimate_bytes(e, 4) for e in PACKED] == [81, 62, 55]
    assert [wiresize.estimate_bytes(e, 2) for e in PACKED] == [45, 40, 37]


@pytest.mark.parametrize("encoding", PACKED)
def test_the_inflation_covers_the_rounding(encoding):
    """The received covariance is never smaller than the sent one (an information matrix
    never larger), and the mean moves by at most half a step per entry."""
    for info in (True, False):
        for _ in range(50):
            m = _estimate(info)
            x, P = _as_xP(m)
            rx, rP = _as_xP(enc.through(m, encoding))
            assert np.linalg.eigvalsh(rP - P).min() > 0
            _, _, sx, _ = enc.sent(m)
            xr, hx = enc.round_vector(sx, encoding, (0,))
            assert np.all(np.abs(xr - sx) <= hx) and np.allclose(rx, xr, rtol=0, atol=1e-9)
            # and not by much: the added variance is of the order of the steps
            assert np.trace(rP) < np.trace(P) * 1.01 + 4 * float(hx.max())


def test_float64_is_untouched_and_float16_steps_are_relative():
    m = _estimate(False)
    assert enc.through(m, "float64") is m
    x = np.array([1000.0, -0.5, 3.0, 0.0])
    r, h = enc.round_vector(x, "float16", (0,))
    assert h[0] == pytest.approx(0.25) and h[3] == 0.0 and r[3] == 0.0  # 0.25 m at 1 km
    assert h[1] < 1e-3
    r, h = enc.round_vector(x, "quantized", (0,))
    assert np.all(h == 5e-4) and np.all(np.abs(r - x) <= 5e-4)


def test_a_packed_estimate_with_a_bad_number_is_counted_and_dropped():
    tx, rx = mc.Codec(3, ids.COMPANION_COMPONENT), mc.Codec(4, ids.COMPANION_COMPONENT)
    msg = packed.pack(_estimate(False), "float32")
    msg.data[:4] = list(np.float32(np.nan).tobytes())
    assert rx.decode(tx.encode(msg)) == [] and rx.counters.bad_value == 1
    msg = packed.pack(_estimate(False), "float16")
    msg.encoding = 9
    assert rx.decode(tx.encode(msg)) == [] and rx.counters.bad_value == 2
    with pytest.raises(ValueError, match="beyond"):
        enc.round_vector(np.array([3e6, 0.0]), "quantized", (0,))


BASE = """
name = "enc"
[run]
duration_s = {duration}
score_from_s = 0.0
[fleet]
uavs = {n}
[fusion]
rule = "{rule}"
iterations = {iterations}
{fusion}
[radio]
capacity_bps = {capacity}
channel = "shared"
share = "fleet"
"""


def scenario(fusion: str = "", rule: str = "icf", n: int = 8, iterations: int = 3,
             duration: float = 3.0, capacity: float = 1e9):
    return parse_scenario(tomllib.loads(BASE.format(
        fusion=fusion, rule=rule, n=n, iterations=iterations, duration=duration,
        capacity=capacity)))


def test_the_key_is_checked_in_one_line():
    assert scenario().fusion.encoding == "float64"
    with pytest.raises(ScenarioError, match="fusion.encoding: 'float8' is not one of"):
        scenario('encoding = "float8"')
    with pytest.raises(ScenarioError, match="fusion.encoding: 'float16' is for the rules"):
        scenario('encoding = "float16"', rule="relay")
    with pytest.raises(ValueError, match="fusion.encoding"):
        FusionConfig(encoding="half")  # type: ignore[arg-type]


def _wire_run(sc, K: int) -> tuple[np.ndarray, np.ndarray]:
    """Run 0 of the World with the per-follower core, every message through the codec
    in the scenario's encoding: (N,) bytes each follower sent, (K, N, 4) finals."""
    world = generate(sc, 1, 4)
    N, rounds = sc.n_uavs, sc.fusion.rounds
    x0, P0 = sc.prior()
    followers = [Follower(sc.follower_config(i + 1), x0, P0, 0.0) for i in range(N)]
    codecs = [mc.Codec(i + 1, ids.COMPANION_COMPONENT) for i in range(N)]
    rx = mc.Codec(ids.GROUND_SYSTEM, 0)
    sides = [sc.graph.neighbours(i + 1) for i in range(N)]
    sent = np.zeros(N)
    finals = np.empty((K, N, 4))

    def deliver(k: int, stage: int, messages: list) -> None:
        heard = []
        for i, m in enumerate(messages):
            flags = final_flags(followers[i]) if m.is_final else 0
            (raw,) = packed.encode_round(codecs[i], m, flags, sc.dt_s, sc.fusion.encoding)
            sent[i] += len(raw)
            (got,) = rx.decode(raw)
            heard.append(packed.unpack(got) if sc.fusion.encoding != "float64"
                         else mc.message_from_msg(got))
        for i, f in enumerate(followers):
            for side, j in enumerate(sides[i]):
                if world.link_ok[0, k, stage, i, side]:
                    f.receive(heard[j - 1])

    for k in range(K):
        t = float(world.t_s[k])
        messages = []
        for i, f in enumerate(followers):
            z = world.z[0, k, i]
            obs = (Observation(t, (float(z[0]), float(z[1])), tuple(world.var_m2[i]))
                   if world.delivered[0, k, i] else None)
            messages.append(f.begin_step(t, obs).message)
        for stage in range(rounds):
            deliver(k, stage, messages)
            messages = [f.advance() for f in followers]
        deliver(k, rounds, messages)
        finals[k] = [m.x for m in messages]
    return sent, finals


@pytest.mark.parametrize("rule, encoding", [("icf", "float32"), ("icf", "float16"),
                                            ("ci", "quantized"), ("local", "float16")])
def test_the_monte_carlo_engine_is_the_wire(rule, encoding):
    """The engine's bytes are the codec's frames', each encoding's; its estimates are
    the core's fed what the codec decodes (trimmed frames aside: a byte each)."""
    sc = scenario(f'encoding = "{encoding}"', rule=rule, iterations=1 if rule != "icf" else 3,
                  duration=1.0)
    result = run_batch(generate(sc, 1, 4), record=True)
    assert result.radio is not None and result.x is not None
    counts = dict(zip(RADIO_COUNTS, result.radio, strict=True))
    sent, finals = _wire_run(sc, sc.steps)
    messages = counts["messages"][0]
    assert np.all(counts["bytes"][0] - sent >= 0)
    assert np.all(counts["bytes"][0] - sent <= messages / 32)  # a zero last byte: rare
    per_message = wiresize.estimate_bytes(encoding, 4)
    assert counts["bytes"][0].tolist() == (messages * per_message).tolist()
    np.testing.assert_allclose(result.x[:, 0], finals, rtol=1e-9, atol=1e-9)
    if rule != "local":  # the rounding reaches the estimates: not vacuous
        plain = run_batch(generate(dataclasses.replace(
            sc, fusion=dataclasses.replace(sc.fusion, encoding="float64")), 1, 4), record=True)
        assert plain.x is not None and not np.allclose(plain.x, result.x, rtol=0, atol=1e-12)


@pytest.mark.parametrize("rule, encoding", [
    ("icf", "quantized"), pytest.param("ci", "float16", marks=pytest.mark.slow)])
def test_the_engine_equals_the_core_with_an_encoding(rule, encoding):
    """The oracle test (tests/test_batch.py) with an encoding, behind radio.toml's radio."""
    from tests.test_batch import check_against_reference
    from tests.test_batch import scenario as shipped

    sc = shipped("radio", 3.0)
    sc = dataclasses.replace(sc, fusion=dataclasses.replace(
        sc.fusion, rule=rule, encoding=encoding, iterations=3 if rule == "icf" else 1))
    check_against_reference(sc, runs=2)


def test_the_budget_takes_the_most_rounds_then_the_finest_numbers():
    spec = RadioSpec(capacity_bps=250_000.0, channel="shared", share="fleet")
    degrees = np.full(8, 2)  # 31.25 kbit/s a follower: 3.9 bytes a ms
    sizes = {e: ((lambda r, e=e: wiresize.estimate_bytes(e, 4)), wiresize.estimate_bytes(e, 4))
             for e in enc.ENCODINGS}
    # up to 3 rounds in 25 ms slots: float32's 81 bytes (20.7 ms) fit, and are finer
    c = fit_encoding(spec, degrees, 0.1, 3, sizes)
    assert (c.rounds, c.encoding, c.fits) == (3, "float32", True)
    # up to 6 (14.3 ms slots): only float16's 55 bytes (14.1 ms) fit
    c = fit_encoding(spec, degrees, 0.1, 6, sizes)
    assert (c.rounds, c.encoding, c.fits) == (6, "float16", True)
    # one round (50 ms): doubles fit, the finest
    assert fit_encoding(spec, degrees, 0.1, 1, sizes).encoding == "float64"
    # nothing fits: the least overrun, the smallest numbers
    slow = dataclasses.replace(spec, capacity_bps=20_000.0)
    c = fit_encoding(slow, degrees, 0.1, 3, sizes)
    assert (c.rounds, c.encoding, c.fits) == (1, "float16", False)


def test_the_scenarios_budget_sets_rounds_and_encoding_and_says_so():
    # doubles unless coarser numbers are allowed: as without an encoding
    sc = scenario('budget = "radio"', iterations=3, capacity=250_000.0)
    assert (sc.fusion.iterations, sc.fusion.encoding) == (1, "float64")
    # fusion.encoding is the coarsest it may take: float32 fits all three rounds
    sc = scenario('budget = "radio"\nencoding = "quantized"', iterations=3, capacity=250_000.0)
    assert (sc.fusion.iterations, sc.fusion.encoding) == (3, "float32")
    assert "3 rounds per step (asked: up to 3), encoding float32" in sc.budget.describe()
    # six rounds asked: quantized's 62 bytes fit five, float16's 55 six
    sc = scenario('budget = "radio"\nencoding = "quantized"', iterations=6, capacity=250_000.0)
    assert (sc.fusion.iterations, sc.fusion.encoding) == (5, "quantized")
    sc = scenario('budget = "radio"\nencoding = "float16"', iterations=6, capacity=250_000.0)
    assert (sc.fusion.iterations, sc.fusion.encoding) == (6, "float16")
    # a rule of fixed rounds: its encoding is still chosen
    # (100 kbit/s by 8, one round's 50 ms slots: float32's 81 bytes take 51.8 ms)
    sc = scenario('budget = "radio"\nencoding = "float16"', rule="ci", iterations=1,
                  capacity=100_000.0)
    assert sc.fusion.encoding == "quantized" and sc.budget.fits
    # a rule whose messages are not estimates keeps doubles
    sc = scenario('budget = "radio"', rule="relay", iterations=2, capacity=1e7)
    assert sc.fusion.encoding == "float64"


def test_report_draws_a_line_per_rule_and_encoding(tmp_path):
    from fleettrack.report.budget import TABLE, _unique, budget_report, load_rows
    from fleettrack.sweep.table import write

    rows = [{"cell": i, "fleet.uavs": 8, "fusion": "{}", "rule": rule, "encoding": e,
             "runs": 2, "seed": 1, "bytes_per_s_per_follower": b, "ratio_to_centralized": q,
             "nees": 1.0, "rounds": r, "dropped_or_late_fraction": 0.0}
            for i, (rule, e, r, b, q) in enumerate([
                ("icf", "float64", 1, 2710.0, 1.14), ("icf", "float32", 1, 1620.0, 1.14),
                ("icf", "float32", 3, 3240.0, 1.03), ("relay", "float64", 1, 4792.0, 1.05)])]
    _, csv_path = write(rows, tmp_path)
    lines = {r["line"] for r in _unique(load_rows(csv_path))}
    assert lines == {"icf float64", "icf float32", "relay float64"}
    text = budget_report(csv_path, tmp_path / "rep")[TABLE].read_text()
    assert "| 8 | icf | float32 | 3 | 3,240 | 1.030 | 1.00 | 0.0% |" in text


def test_the_engine_refuses_an_encoding_with_the_neighbour_gate_in_one_line():
    from fleettrack.evaluation.batch import unsupported

    sc = scenario('encoding = "float32"')
    gated = dataclasses.replace(sc, fdi=dataclasses.replace(sc.fdi, neighbour_gate_alpha=0.01))
    assert unsupported(sc) is None
    why = unsupported(gated)
    assert why is not None and why.startswith("fusion.encoding 'float32' with fdi.neighbour_gate")
    with pytest.raises(ValueError, match="neighbour_gate"):
        run_batch(generate(gated, 1, 1))
