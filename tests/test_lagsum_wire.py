"""FLEET_LAGSUM on the wire: the frames pymavlink parses carry the core's lagsum round
messages (float32), and the bytes on the wire are the model's count (`wire_bytes`, and
`entries_bytes` for a fault-free window: what the figures use)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fleettrack.core.follower import Follower, FusionConfig
from fleettrack.core.topology import TopologySpec
from fleettrack.core.types import Observation
from fleettrack.mavlink import framing
from fleettrack.rules.lagsum import wire as lagsum_wire
from fleettrack.rules.lagsum.core import LagSumMessage
from fleettrack.rules.relay.core import max_delay
from fleettrack.scenario import load_scenario
from fleettrack.scenario.world import generate
from tests.conftest import SCENARIO_DIR


def round_messages(n: int, spec: TopologySpec, rounds: int, steps: int
                   ) -> list[LagSumMessage]:
    """Every round message of a fault-free fleet of `n`, step by step, by hand."""
    sc = load_scenario(SCENARIO_DIR / "nominal.toml")
    sc = dataclasses.replace(sc, duration_s=steps * sc.dt_s, n_uavs=n, topology=spec,
                             radius_m=4.0 * n, fusion=FusionConfig("lagsum", rounds))
    world = generate(sc, 1, 3)
    x0, P0 = sc.prior()
    fleet = [Follower(sc.follower_config(i + 1), x0, P0, 0.0) for i in range(n)]
    out: list[LagSumMessage] = []
    for k in range(world.steps):
        t = float(world.t_s[k])
        sent = []
        for i, f in enumerate(fleet):
            z = world.z[0, k, i]
            sent.append(f.begin_step(t, Observation(t, (float(z[0]), float(z[1])),
                                                    tuple(world.var_m2[i]))).message)
        for _ in range(rounds):
            out.extend(m for m in sent if isinstance(m, LagSumMessage))
            for i, f in enumerate(fleet):
                for j in sc.graph.neighbours(i + 1):
                    f.receive(sent[j - 1])
            sent = [f.advance() for f in fleet]
    return out


def parse(frames: list[bytes]) -> list:
    mav = framing.dialect.MAVLink(None)
    got = []
    for fr in frames:
        got.extend(mav.parse_buffer(fr) or [])
    return got


@pytest.mark.parametrize(("n", "spec", "layout"), [
    (25, TopologySpec("ring-k", 2), lagsum_wire.SHARED),
    (17, TopologySpec("ring"), lagsum_wire.SHARED | lagsum_wire.FOLDED)])
def test_frames_carry_the_message_and_its_bytes_are_the_models(
        n: int, spec: TopologySpec, layout: int) -> None:
    """Both of a scenario's layouts: ring-k's entries of own and run sums, the ring's of
    the two runs' with the own folded in (seven to a part)."""
    rounds = 1
    sc = dataclasses.replace(load_scenario(SCENARIO_DIR / "nominal.toml"), n_uavs=n,
                             topology=spec)
    D = max_delay(sc.graph.hops(), rounds)
    assert lagsum_wire.PER_PART[layout] < D + 1  # more than one part
    assert lagsum_wire.graph_layout(sc.graph.hops()) == layout
    dt = sc.dt_s
    msgs = round_messages(n, spec, rounds, 3 * (D + 1))
    steady = 0
    for msg in msgs:
        assert lagsum_wire.layout_of(msg) == layout
        frames = lagsum_wire.frames(msg, dt, 7, msg.uav, 1)
        parsed = parse(frames)
        assert [m.get_type() for m in parsed] == ["FLEET_LAGSUM"] * len(frames)
        assert sum(len(f) for f in frames) == lagsum_wire.wire_bytes(msg, dt)
        back = lagsum_wire.from_parts(
            [((m.time_usec, m.part, m.parts, m.uav_id, m.stage, m.first_lag, m.n_entries),
              bytes(m.data)) for m in parsed], dt)
        assert (back.uav, back.stage, back.first) == (msg.uav, msg.stage, msg.first)
        assert [r[0][0] for r in back.runs] == [r[0][0] for r in msg.runs]
        assert [r[1][0] for r in back.runs] == [r[1][0] for r in msg.runs]
        np.testing.assert_allclose(back.numbers(), msg.numbers(), rtol=1e-6, atol=1e-9)
        assert [lagsum_wire.unpack(f) for f in frames] == [
            (h, d) for h, d in ((lagsum_wire.HEADER.unpack_from(p),
                                 p[lagsum_wire.HEADER.size:])
                                for p in lagsum_wire.payloads(msg, dt))]
        if len(msg.own) == D + 1 and msg.stage == 0:  # a full window
            steady += 1
            assert lagsum_wire.wire_bytes(msg, dt) == lagsum_wire.entries_bytes(
                D + 1, layout=layout)
    assert steady >= n


@pytest.mark.heavy
@pytest.mark.parametrize("loc", [False, True])
def test_the_monte_carlo_radio_counts_the_wires_bytes(loc: bool) -> None:
    """Behind a radio the batch engine counts each follower's FLEET_LAGSUM frames as the
    wire has them (their zero tails trimmed where no one a run covers used an observation,
    as at the start and under a follower's LOC), and decides them as the per-follower core
    does (`check_against_reference`: the core offers its frames' bytes to the same
    radio)."""
    from fleettrack.evaluation.batch import RADIO_COUNTS, run_batch
    from fleettrack.scenario.spec import FaultSpec
    from tests.test_batch import check_against_reference

    sc = load_scenario(SCENARIO_DIR / "radio.toml")
    sc = dataclasses.replace(sc, duration_s=2.0, n_uavs=11, radius_m=44.0,
                             fusion=FusionConfig("lagsum", 1))
    if loc:
        sc = dataclasses.replace(sc, faults=(FaultSpec("loc", (3, 4), 0.0, 1.2),))
    counts = dict(zip(RADIO_COUNTS, run_batch(generate(sc, 1, 4)).radio, strict=True))
    assert counts["bytes"][0].tolist() == core_bytes(sc).tolist()
    check_against_reference(sc, runs=2)


def core_bytes(sc) -> np.ndarray:
    """Each follower's bytes over the run of the World's run 0, fault free links, by hand:
    its lagsum frames (`wire_bytes`) and its finals (the codec's)."""
    from fleettrack.evaluation.reference import final_flags
    from fleettrack.mavlink import codec as mc
    from fleettrack.mavlink import ids

    world = generate(sc, 1, 4)
    N, rounds = sc.n_uavs, sc.fusion.rounds
    x0, P0 = sc.prior()
    fleet = [Follower(sc.follower_config(i + 1), x0, P0, 0.0) for i in range(N)]
    codecs = [mc.Codec(i + 1, ids.COMPANION_COMPONENT) for i in range(N)]
    sent = np.zeros(N, dtype=np.int64)

    def deliver(k: int, stage: int, messages: list) -> None:
        for i, m in enumerate(messages):
            if isinstance(m, LagSumMessage):
                sent[i] += lagsum_wire.wire_bytes(m, sc.dt_s)
            else:
                sent[i] += sum(map(len, codecs[i].encode_round(m, final_flags(fleet[i]),
                                                               sc.dt_s)))
        for i, f in enumerate(fleet):
            for side, j in enumerate(sc.graph.neighbours(i + 1)):
                if world.link_ok[0, k, stage, i, side]:
                    f.receive(messages[j - 1])

    for k in range(world.steps):
        t = float(world.t_s[k])
        messages = []
        for i, f in enumerate(fleet):
            z = world.z[0, k, i]
            obs = (Observation(t, (float(z[0]), float(z[1])), tuple(world.var_m2[i]))
                   if world.delivered[0, k, i] else None)
            messages.append(f.begin_step(t, obs).message)
        for stage in range(rounds):
            deliver(k, stage, messages)
            messages = [f.advance() for f in fleet]
        deliver(k, rounds, messages)
    return sent


def _float32(msg: LagSumMessage) -> LagSumMessage:
    """`msg` as the wire carries it: its time in µs, its sums in float32."""
    from fleettrack.mavlink.values import s_to_usec, usec_to_s

    def f(info):
        return tuple(float(v) for v in np.float32(info))
    return dataclasses.replace(
        msg, t_s=usec_to_s(s_to_usec(msg.t_s)), own=tuple(f(o) for o in msg.own),
        runs=tuple(((r[0], f(r[1])), (left[0], f(left[1]))) for r, left in msg.runs))


@pytest.mark.parametrize("signed", [False, True])
@pytest.mark.parametrize("light", [False, True])
def test_the_codec_sends_and_takes_back_lagsum_messages(signed: bool, light: bool) -> None:
    """`encode_round` cuts a message into FLEET_LAGSUM parts (signed when the fleet is) in
    datagrams; a receiving codec, light or pymavlink's, gives parts that reassemble into
    the message as float32 has it, and its bytes are the model's count."""
    from fleettrack.mavlink import codec as mc
    from fleettrack.mavlink import ids

    n, rounds = 21, 1
    key = bytes(range(32)) if signed else None
    msgs = round_messages(n, TopologySpec("ring-k", 2), rounds, 12)
    tx = {u: mc.Codec(u, ids.COMPANION_COMPONENT, signing_key=key) for u in range(1, n + 1)}
    rx = mc.Codec(1, ids.COMPANION_COMPONENT, signing_key=key, light_estimates=light)
    asm = mc.RelayAssembler(prefix="lagsum")
    whole = 0
    for msg in msgs:
        datagrams = tx[msg.uav].encode_round(msg, 0, 0.1, now_s=1.8e9)
        assert sum(map(len, datagrams)) == lagsum_wire.wire_bytes(msg, 0.1, signed)
        parts = [p for d in datagrams for p in rx.decode(d, now_s=1.8e9)]
        assert {type(p) is lagsum_wire.LagSumFrame for p in parts} == {light}
        assert all(p.get_signed() == signed for p in parts)
        assert sum(lagsum_wire.part_bytes(p) for p in parts) == lagsum_wire.wire_bytes(msg, 0.1)
        got = None
        for p in parts:
            got = asm.add(p.uav_id, p.time_usec, p.stage, p.part, p.parts, p)
        assert got is not None
        assert lagsum_wire.message_from_parts(got, n, 0.1) == _float32(msg)
        whole += 1
    assert whole == len(msgs) and rx.counters.decoded == sum(
        len(lagsum_wire.payloads(m, 0.1)) for m in msgs)
    assert asm.counters == {}


def test_a_bad_lagsum_part_is_counted_and_dropped_and_a_good_message_is_taken() -> None:
    """A companion takes a whole, coherent message; a part whose checksum fails, whose
    header is not coherent, or a message naming a run longer than the fleet or a number
    that cannot be, is counted (codec or `lagsum_malformed`) and dropped, never fused."""
    from companion.tracking import Tracking
    from fleettrack.mavlink import codec as mc
    from fleettrack.mavlink import ids

    sc = dataclasses.replace(load_scenario(SCENARIO_DIR / "nominal.toml"),
                             fusion=FusionConfig("lagsum", 3))
    tr = Tracking(sc, 2, free=False)
    tr.step(0.1, 0.0)
    rx = mc.Codec(2, ids.COMPANION_COMPONENT, light_estimates=True)
    tx = mc.Codec(1, ids.COMPANION_COMPONENT)
    info = (1.0, 2.0, 0.5, 0.25)

    def message(run: int, value: float = 1.0, stage: int = 0) -> LagSumMessage:
        return LagSumMessage(1, 0.1, stage, 0, (info,),
                             (((run, (value, value, 1.0, 1.0)), (0, (0.0,) * 4)),))

    def feed(raw: bytes) -> bool:
        return any([tr.neighbour(p, 0.0) for p in rx.decode(raw)])

    bad_crc = bytearray(tx.encode_round(message(1), 0, 0.1)[0])
    bad_crc[-1] ^= 0xFF
    assert not feed(bytes(bad_crc)) and rx.counters.bad_crc == 1
    payload = bytearray(lagsum_wire.payloads(message(1), 0.1)[0])
    payload[14] = 3  # first_lag of part 0: not where part 0 begins
    assert not feed(lagsum_wire.frame(bytes(payload), 0, 1, ids.COMPANION_COMPONENT))
    assert rx.counters.bad_value == 1
    payload = bytearray(lagsum_wire.payloads(message(1), 0.1)[0])
    payload[lagsum_wire.HEADER.size] = 4  # part 0's layout byte: no such layout
    assert not feed(lagsum_wire.frame(bytes(payload), 0, 1, ids.COMPANION_COMPONENT))
    assert rx.counters.bad_value == 2
    assert not feed(tx.encode_round(message(sc.n_uavs), 0, 0.1)[0])  # longer than the fleet
    assert not feed(tx.encode_round(message(1, float("nan"), stage=1), 0, 0.1)[0])
    assert tr.counters["lagsum_malformed"] == 2
    assert tr.counters["neighbour_messages"] == 0
    assert feed(tx.encode_round(message(1, stage=2), 0, 0.1)[0])
    assert tr.counters["neighbour_messages"] == 1


@pytest.mark.parametrize("folded", [False, True])
def test_sums_of_two_variances_go_whole_and_come_back(folded: bool) -> None:
    """A message whose sums differ between the axes (a sensor with two variances) goes in
    the four-number layout, three entries (five folded) to a part, and comes back whole;
    one whose sums agree takes three numbers a sum."""
    two, one = (1.0, 2.0, 0.5, 0.25), (1.0, 2.0, 0.5, 0.5)
    entries = 11

    def message(info: tuple[float, ...]) -> LagSumMessage:
        own = (0.0,) * 4 if folded else info
        return LagSumMessage(3, 1.2, 1, 1, (own,) * entries,
                             (((2, info), (1, info)),) * entries, folded)

    fold = lagsum_wire.FOLDED if folded else 0
    for info, layout in ((two, fold), (one, fold | lagsum_wire.SHARED)):
        msg = message(info)
        assert lagsum_wire.layout_of(msg) == layout
        payloads = lagsum_wire.payloads(msg, 0.1)
        assert len(payloads) == -(-entries // lagsum_wire.PER_PART[layout])
        assert payloads[0][lagsum_wire.HEADER.size] == layout  # part 0 names it
        back = lagsum_wire.from_parts([(lagsum_wire.HEADER.unpack_from(p),
                                        p[lagsum_wire.HEADER.size:]) for p in payloads], 0.1)
        assert back == _float32(msg)
        assert lagsum_wire.wire_bytes(msg, 0.1) == lagsum_wire.entries_bytes(
            entries, layout=layout)
