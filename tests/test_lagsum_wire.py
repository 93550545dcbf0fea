"""FLEET_LAGSUM on the wire: the frames pymavlink parses carry the core's lagsum round
messages (float32), and the bytes on the wire are the model's count (`wire_bytes`, and
`entries_bytes` for a fault-free window: what the figures use)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fleettrack.core.follower import Follower, FusionConfig
from fleettrack.core.rules.lagsum import LagSumMessage
from fleettrack.core.rules.relay import max_delay
from fleettrack.core.topology import TopologySpec
from fleettrack.core.types import Observation
from fleettrack.mavlink import framing, lagsum_wire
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


def test_frames_carry_the_message_and_its_bytes_are_the_models() -> None:
    n, rounds = 21, 1
    spec = TopologySpec("ring-k", 2)
    sc = dataclasses.replace(load_scenario(SCENARIO_DIR / "nominal.toml"), n_uavs=n,
                             topology=spec)
    D = max_delay(sc.graph.hops(), rounds)
    assert D + 1 > lagsum_wire.PER_PART  # more than one part
    dt = sc.dt_s
    msgs = round_messages(n, spec, rounds, 3 * (D + 1))
    steady = 0
    for msg in msgs:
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
            assert lagsum_wire.wire_bytes(msg, dt) == lagsum_wire.entries_bytes(D + 1)
    assert steady >= n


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
