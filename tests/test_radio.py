"""The radio (`core.radio`): the scenario's [radio], the queue's arithmetic, bursty loss,
the wire sizes the Monte Carlo engine uses held to the codec's frames, and the live hub
deciding every message as the Monte Carlo engine does."""

from __future__ import annotations

import dataclasses
import random
import tomllib

import numpy as np
import pytest

from fleettrack.core.follower import Follower
from fleettrack.core.link import LiveFaults
from fleettrack.core.radio import LATE, OK, QUEUE, RadioQueues, RadioSpec, gilbert_elliott
from fleettrack.core.types import FINAL_STAGE, Contribution, Estimate, Observation
from fleettrack.evaluation.batch import RADIO_COUNTS, run_batch
from fleettrack.evaluation.consistency import scale_warning
from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.evaluation.reference import final_flags
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids, wiresize
from fleettrack.rules.relay.core import RelayMessage
from fleettrack.scenario import ScenarioError, parse_scenario
from fleettrack.scenario.spec import FaultSpec
from fleettrack.scenario.world import generate
from fleettrack.sim.hub import Dropped, Hub

BASE = """
name = "radio"
[run]
duration_s = {duration}
score_from_s = 0.0
[fleet]
uavs = {n}
[fusion]
rule = "{rule}"
{radio}
"""


def scenario(radio: str = "[radio]", n: int = 8, rule: str = "icf", duration: float = 3.0):
    return parse_scenario(tomllib.loads(BASE.format(radio=radio, n=n, rule=rule,
                                                    duration=duration)))


# -- the scenario's [radio] ------------------------------------------------------------


def test_no_radio_section_is_no_radio_and_the_world_is_unchanged():
    plain = scenario(radio="")
    assert plain.radio is None
    ideal = scenario(radio="[radio]\ncapacity_bps = 1e9")
    a, b = generate(plain, 3, 5), generate(ideal, 3, 5)
    assert np.array_equal(a.link_ok, b.link_ok) and np.array_equal(a.z, b.z)
    summary = evaluate(plain, 2, 1)
    assert "radio" not in summary


def test_radio_defaults_and_fields():
    sc = scenario("[radio]\ncapacity_bps = 64000\nchannel = \"link\"\nmtu_bytes = 100\n"
                  "overhead_bytes = 12\nqueue_bytes = 2000\nlatency_ms = 5\n"
                  "p_good_to_bad = 0.1\np_bad_to_good = 0.5\nloss_bad = 0.9")
    r = sc.radio
    assert r is not None and r.capacity_bps == 64000 and r.channel == "link"
    assert (r.mtu_bytes, r.overhead_bytes, r.queue_bytes, r.latency_ms) == (100, 12, 2000, 5.0)
    assert r.queue_ms == pytest.approx(100.0)  # a step, by default
    d = scenario().radio
    assert d == RadioSpec(queue_ms=d.queue_ms) and d.capacity_bps == 250_000


@pytest.mark.parametrize("radio, message", [
    ("capacity_bps = 0", "radio.capacity_bps: must be > 0.0"),
    ("channel = \"mesh\"", "radio.channel: 'mesh' is not one of shared, link"),
    ("channel = \"link\"\nshare = \"fleet\"", "radio.share: only channel \"shared\""),
    ("loss_bad = 1.5", "radio.loss_bad: must be <= 1.0"),
    ("p_good_to_bad = 0.1\np_bad_to_good = 0", "radio.p_bad_to_good: must be > 0"),
    ("latency_ms = 100", "radio.latency_ms: 100 ms is not shorter than the step"),
    ("mtu = 200", "radio.mtu: unknown field"),
    ("mtu_bytes = 8", "radio.mtu_bytes: must be in 16..65535"),
])
def test_a_wrong_radio_field_is_one_line_naming_it(radio, message):
    with pytest.raises(ScenarioError) as err:
        scenario("[radio]\n" + radio)
    assert message in str(err.value) and "\n" not in str(err.value)


# -- the queue ---------------------------------------------------------------------------


def test_air_time_queue_and_lateness():
    # 10 Hz, 1 round: slots of 50 ms; 8000 bit/s on its own link: 1000 bytes/s
    spec = RadioSpec(capacity_bps=8000.0, channel="link", mtu_bytes=100, overhead_bytes=10,
                     queue_ms=0.0)
    q = RadioQueues(spec, np.array([2, 2]), 0.1, 1)
    out, delay = q.offer(0, 0, np.array([[30, 90]]))
    assert out.tolist() == [[OK, LATE]]  # 40 ms in time; 100 ms: after its slot
    assert delay[0] == pytest.approx([0.040, 0.100])
    out, delay = q.offer(0, 1, np.array([[30, 0]]))  # 50 ms later: 0's queue is empty
    assert out[0, 0] == OK and delay[0, 0] == pytest.approx(0.040)
    assert delay[0, 1] == pytest.approx(0.050)  # 1 waits the 50 ms still in its queue
    bounded = RadioQueues(RadioSpec(capacity_bps=8000.0, channel="link", queue_bytes=100,
                                    queue_ms=0.0), np.array([2]), 0.1, 1)
    assert bounded.offer(0, 0, 80)[0][0, 0] == LATE  # 80 ms: late, but it left
    assert bounded.offer(0, 1, 80)[0][0, 0] == QUEUE  # 30 bytes still there + 80 > 100
    assert bounded.dropped[QUEUE].sum() == 1 and bounded.dropped[LATE].sum() == 1
    assert bounded.sent.sum() == 2 and bounded.bytes.sum() == 160


def test_a_shared_channel_divides_the_air_rate():
    degrees = np.array([2] * 8)
    fleet = RadioQueues(RadioSpec(), degrees, 0.1, 3)
    near = RadioQueues(RadioSpec(share="neighbours"), degrees, 0.1, 3)
    own = RadioQueues(RadioSpec(channel="link"), degrees, 0.1, 3)
    assert fleet.rate[0] == pytest.approx(250e3 / 8 / 8)
    assert near.rate[0] == pytest.approx(250e3 / 8 / 3)
    assert own.rate[0] == pytest.approx(250e3 / 8)


def test_gilbert_elliott_loses_in_bursts_at_its_stationary_rate():
    spec = RadioSpec(p_good_to_bad=0.05, p_bad_to_good=0.25, loss_good=0.01, loss_bad=0.8)
    lost = gilbert_elliott(spec, np.random.default_rng(3), 20_000, (4, 2))
    bad = 0.05 / (0.05 + 0.25)
    assert lost.mean() == pytest.approx((1 - bad) * 0.01 + bad * 0.8, rel=0.05)
    after_loss = lost[1:][lost[:-1]].mean()
    assert after_loss > 2 * lost.mean()  # bursts: a loss is followed by more
    assert not gilbert_elliott(RadioSpec(), np.random.default_rng(3), 100, (2,)).any()


def test_bursty_loss_is_in_the_world_alike_for_a_run_alone_or_among_others():
    sc = scenario("[radio]\ncapacity_bps = 1e9\np_good_to_bad = 0.1\np_bad_to_good = 0.3\n"
                  "loss_bad = 1.0")
    many, one = generate(sc, 3, 9), generate(sc, 1, 9, first_run=2)
    assert np.array_equal(many.link_ok[2], one.link_ok[0])
    assert 0.1 < 1 - many.link_ok.mean() < 0.4
    plain = generate(scenario(radio=""), 3, 9)
    assert np.array_equal(plain.z, many.z)  # the other draws as without a radio


# -- the wire sizes ------------------------------------------------------------------------


def test_estimate_frames_are_the_codecs():
    c = mc.Codec(3, ids.COMPANION_COMPONENT)
    round_msg = Contribution(3, 0.2, 1, 4, tuple(float(v + 1) for v in range(14)))
    final = Estimate(3, 0.2, FINAL_STAGE, np.ones(4), np.eye(4))
    small = Estimate(3, 0.2, FINAL_STAGE, np.ones(2), np.eye(2))
    for m, flags in ((round_msg, 0), (final, mc.EstimateFlags.OBSERVATION_USED),
                     (small, mc.EstimateFlags.LOC_ACTIVE)):
        assert len(c.encode_estimate(m, flags)) == wiresize.estimate_frame_bytes()
    signed = mc.Codec(3, ids.COMPANION_COMPONENT, signing_key=bytes(32))
    assert len(signed.encode_estimate(final, 1, now_s=1e9)) == wiresize.estimate_frame_bytes(
        signed=True)


@pytest.mark.parametrize("n, records", [(8, 1), (8, 12), (8, 13), (8, 40), (64, 9),
                                        (64, 10), (64, 400), (99, 2)])
def test_relay_frames_are_the_codecs(n, records):
    rng = random.Random(n * 1000 + records)
    obs = tuple(sorted({((rng.randrange(1, n + 1), 50 - rng.randrange(0, 11)),
                         (rng.uniform(-500, 500), rng.uniform(-500, 500), 25.0, 25.0))
                        for _ in range(records)}))
    m = RelayMessage(1, 5.1, 0, tuple(rng.randrange(40, 51) for _ in range(n)), obs)
    frames = mc.Codec(1, ids.COMPANION_COMPONENT).encode_parts(m, 0.1)
    assert sum(map(len, frames)) == wiresize.relay_frames_bytes(n, len(obs))
    rx = mc.Codec(ids.GROUND_SYSTEM, 0, light_estimates=True)
    for raw in frames:
        (part,) = rx.decode(raw)
        assert len(raw) == wiresize.relay_part_bytes(part.n_known, part.n_obs)


def _core_bytes(sc, K: int) -> np.ndarray:
    """(N,) bytes each follower's messages take on the wire, encoded by the codec, when the
    per-follower core flies the World's run 0 (`reference.run_reference`, with the wire)."""
    world = generate(sc, 1, 4)
    N, rounds = sc.n_uavs, sc.fusion.rounds
    x0, P0 = sc.prior()
    followers = [Follower(sc.follower_config(i + 1), x0, P0, 0.0) for i in range(N)]
    codecs = [mc.Codec(i + 1, ids.COMPANION_COMPONENT) for i in range(N)]
    sides = [sc.graph.neighbours(i + 1) for i in range(N)]
    sent = np.zeros(N)

    def deliver(k: int, stage: int, messages: list) -> None:
        for i, m in enumerate(messages):
            flags = final_flags(followers[i]) if m.is_final else 0
            for raw in codecs[i].encode_round(m, flags, sc.dt_s):
                sent[i] += len(raw)
        for i, f in enumerate(followers):
            for side, j in enumerate(sides[i]):
                if world.link_ok[0, k, stage, i, side]:
                    f.receive(messages[j - 1])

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
    return sent


@pytest.mark.parametrize("rule, n, loc", [("icf", 8, False), ("relay", 8, False),
                                          ("relay", 12, False), ("relay", 8, True)])
def test_the_monte_carlo_bytes_are_the_wires(rule, n, loc):
    sc = scenario("[radio]\ncapacity_bps = 1e9", n=n, rule=rule, duration=1.5)
    if loc:  # follower 3 sees nothing for a while: its observations are in no message
        sc = dataclasses.replace(sc, faults=(FaultSpec("loc", (3,), 0.3, 0.9),))
    result = run_batch(generate(sc, 1, 4))
    assert result.radio is not None
    counts = dict(zip(RADIO_COUNTS, result.radio, strict=True))
    assert counts["bytes"][0].tolist() == _core_bytes(sc, sc.steps).tolist()
    assert counts["queue"].sum() == counts["late"].sum() == 0


# -- the live hub decides as the Monte Carlo engine ------------------------------------------


def test_the_hub_drops_what_the_monte_carlo_engine_drops():
    # 8 followers sharing 64 kbit/s, neighbourhoods of 3: a FLEET_ESTIMATE takes 51 ms
    # (slots of 25 ms): late, and the queue (bounded at 60 ms) drops some
    sc = scenario("[radio]\ncapacity_bps = 64000\nshare = \"neighbours\"\nqueue_ms = 60\n"
                  "p_good_to_bad = 0.2\np_bad_to_good = 0.5\nloss_bad = 0.7", duration=2.0)
    world = generate(sc, 1, 11)
    result = run_batch(world)
    batch = dict(zip(RADIO_COUNTS, result.radio, strict=True))
    # a final's flags as its follower had them (a byte of its size): the engine's states
    flagged = result.sensor[:, 0] | result.loc[:, 0] | result.cn[:, 0].any(axis=-1)  # (K, N)
    hub = Hub.for_run(sc, world.link_ok[0], 11, LiveFaults())
    codec = {i: mc.Codec(i, ids.COMPANION_COMPONENT) for i in range(1, 9)}
    for i in range(1, 9):
        hub.join(i, 0.0)
    dropped: list[Dropped] = []
    for k in range(sc.steps):
        hub.begin_step(k)
        t = (k + 1) * sc.dt_s
        for stage in (*range(sc.fusion.rounds), FINAL_STAGE):
            for i in range(1, 9):
                if stage == FINAL_STAGE:
                    raw = codec[i].encode_estimate(Estimate(i, t, stage, np.ones(4), np.eye(4)),
                                                   int(flagged[k, i - 1]))
                else:
                    raw = codec[i].encode_estimate(Contribution(i, t, stage, 4, (1.0,) * 14))
                out = hub.route(i, i, stage, round(t * 1e6), raw, t) or []
                dropped += [a for a in out if isinstance(a, Dropped)]
        hub.end_step()
    q = hub.radio.queues
    assert q.dropped[QUEUE][0].tolist() == batch["queue"][0].tolist()
    assert q.dropped[LATE][0].tolist() == batch["late"][0].tolist()
    assert q.bytes[0].tolist() == batch["bytes"][0].tolist()
    assert batch["queue"].sum() > 0 and batch["late"].sum() > 0
    # every message a neighbour did not get is a Dropped, with its reason
    reasons = {r: sum(a.reason == r for a in dropped) for r in ("queue", "late", "loss")}
    assert reasons["queue"] == hub.drops["queue"] and reasons["late"] == hub.drops["late"]
    assert hub.forwarded + len(dropped) == 8 * 2 * sc.steps * (sc.fusion.rounds + 1)
    assert reasons["loss"] > 0  # the bursts, from the world
    stats = hub.radio.stats(sc.steps * sc.dt_s)
    assert 2 * stats["queue_drops"] == hub.drops["queue"]  # each sender's, on both links
    assert len(stats["bytes_per_s_per_link"]) == 16


def test_every_message_is_counted_on_a_channel_too_small():
    """250 kbit/s shared by all eight followers: ICF's 136-byte messages take 35 ms of
    the follower's share, longer than a round's 25 ms: every one is late, and counted."""
    summary = evaluate(scenario("[radio]\ncapacity_bps = 250000", duration=2.0), 2, 1)
    r = summary["radio"]
    assert r["messages"] == 2 * 8 * 20 * 4
    assert r["queue_drops"] + r["late"] == r["messages"]
    # three rounds of 136 bytes; every final flags CN (nothing comes in): 136 too
    assert r["bytes_per_follower_per_step"] == pytest.approx(4 * 136, abs=1)
    assert wiresize.estimate_frame_bytes() == 136


def test_icf_beyond_its_consistent_size_is_warned_of():
    assert scale_warning("icf", 8) is None and scale_warning("relay", 64) is None
    text = scale_warning("icf", 16)
    assert text is not None and "1.43 at N = 16" in text and "\n" not in text



# -- the engine's radio against the per-follower core's ----------------------------------------


@pytest.mark.heavy
@pytest.mark.parametrize("rule, radio", ids=("icf", "relay"), argvalues=[
    ("icf", "capacity_bps = 100000\nshare = \"neighbours\"\nqueue_bytes = 300\n"
            "p_good_to_bad = 0.1\np_bad_to_good = 0.5\nloss_bad = 0.6"),
    # relay messages grow with what they carry: the larger ones come late
    ("relay", "capacity_bps = 200000\nshare = \"neighbours\"\nqueue_ms = 30"),
])
def test_the_engine_equals_the_core_behind_a_radio(rule, radio):
    from tests.test_batch import check_against_reference

    sc = scenario("[radio]\n" + radio, rule=rule, duration=4.0)
    if rule == "relay":
        sc = dataclasses.replace(sc, fdi=dataclasses.replace(sc.fdi, sensor_test="prediction"))
    batch = check_against_reference(sc, runs=2)
    counts = dict(zip(RADIO_COUNTS, batch.radio, strict=True))
    if rule == "icf":  # 33 ms a message, in slots of 25 ms: late, and the queue overflows
        assert counts["queue"].sum() > 0 and counts["late"].sum() > 0
    else:  # the first steps' small messages in time, the full window's late
        assert 0 < counts["late"].sum() < counts["messages"].sum()


@pytest.mark.io
def test_up_warns_of_icf_beyond_its_consistent_size_before_it_starts(tmp_path):
    from fleettrack.launch_checks import check_spec
    from fleettrack.launcher import FleetSpec, free_base_port
    from fleettrack.scenario import load_scenario
    from tests.conftest import SCENARIO_DIR

    for stem, warned in (("nominal-16", True), ("nominal", False), ("relay-16", False)):
        sc = load_scenario(SCENARIO_DIR / f"{stem}.toml")
        spec = FleetSpec(scenario=SCENARIO_DIR / f"{stem}.toml", n=sc.n_uavs,
                         out_dir=tmp_path / stem, base_port=free_base_port(sc.n_uavs),
                         gcs=None, mqtt_url=None)
        lines = [w for w in check_spec(spec, sc) if "icf is consistent up to" in w]
        assert len(lines) == warned, (stem, lines)
