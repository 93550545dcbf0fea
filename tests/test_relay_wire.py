"""FLEET_RELAY: a relay round message on the wire, cut into parts and made whole again.

The codec (parts, datagrams, light decoding), the assembler (any order, a part lost, a
malformed part), the hub (a whole message routed once, lost whole) and the companion's
tracking protocol (a message missing a part is a message lost, as in the core).
"""

from __future__ import annotations

import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleettrack.core.link import LinkEmulator
from fleettrack.core.types import FINAL_STAGE
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import framing, ids
from fleettrack.rules.relay.core import RelayMessage
from fleettrack.scenario import parse_scenario
from fleettrack.sim.hub import Dropped, Forward, Hub
from tests.conftest import SCENARIO_DIR

DT = 0.1


def _f32(v: float) -> float:
    return float(np.float32(v))


def relay_message(n: int, window: int, k: int, rng: random.Random, uav: int = 1,
                  stage: int = 0, fill: float = 1.0) -> RelayMessage:
    """A message of step k in a fleet of n: a `fill` share of the n x window observations."""
    obs = []
    for j in range(1, n + 1):
        for s in range(max(0, k - window + 1), k + 1):
            if rng.random() < fill:
                obs.append(((j, s), (rng.uniform(-2000, 2000), rng.uniform(-2000, 2000),
                                     rng.choice([9.0, 2.25, 16.0]), rng.uniform(0.5, 30.0))))
    known = tuple(rng.choice([-1, k, k - 1, max(-1, k - rng.randrange(0, 300))])
                  for _ in range(n))
    known = tuple(k if j == uav - 1 else v for j, v in enumerate(known))
    return RelayMessage(uav, (k + 1) * DT, stage, known, tuple(sorted(obs)))


def expected_back(m: RelayMessage) -> RelayMessage:
    """What the wire gives back: z and variances as float32; a known step more than 254
    steps back (or none) as -1."""
    k = round(m.t_s / DT) - 1
    known = tuple(-1 if s < 0 or k - s >= 255 else s for s in m.known)
    obs = tuple((key, tuple(_f32(v) for v in val)) for key, val in m.obs)
    t_s = mc.usec_to_s(mc.s_to_usec(m.t_s))  # time travels in µs, as every message's
    return RelayMessage(m.uav, t_s, m.stage, known, obs)  # type: ignore[arg-type]


def through_wire(m: RelayMessage, n: int, rng: random.Random | None = None
                 ) -> tuple[RelayMessage | None, mc.Codec, mc.RelayAssembler]:
    """Encode, batch into datagrams, (shuffle the datagrams), decode, assemble."""
    tx = mc.Codec(m.uav, ids.COMPANION_COMPONENT)
    rx = mc.Codec(99, ids.COMPANION_COMPONENT, light_estimates=True)
    datagrams = tx.encode_round(m, 0, DT)
    assert all(len(d) <= framing.DATAGRAM_BUDGET for d in datagrams)
    if rng is not None:
        rng.shuffle(datagrams)
    asm = mc.RelayAssembler()
    whole = None
    for d in datagrams:
        for p in rx.decode(d):
            got = asm.add(p.uav_id, p.time_usec, p.stage, p.part, p.parts, p)
            if got is not None:
                assert whole is None
                whole = got
    return (None if whole is None else mc.relay_from_parts(whole, n, DT)), rx, asm


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 99), window=st.integers(1, 20), k=st.integers(0, 2000),
       stage=st.integers(0, 20), fill=st.floats(0.0, 1.0), seed=st.integers(0, 2**32 - 1))
def test_any_relay_message_round_trips_through_its_parts(n, window, k, stage, fill, seed):
    rng = random.Random(seed)
    m = relay_message(n, window, k, rng, uav=rng.randint(1, n), stage=stage, fill=fill)
    back, rx, asm = through_wire(m, n, rng)
    assert back == expected_back(m)
    assert rx.counters.dropped == 0 and not asm.counters


def test_ninety_nine_followers_full_window_in_parts_and_datagrams():
    """N = 99 on the ring, 3 rounds: D = 16, 99 x 17 observations: 130 parts of at most 255
    payload bytes, in five datagrams of at most 8 KiB; parts in reverse order still work."""
    rng = random.Random(3)
    m = relay_message(99, 17, 400, rng)
    assert len(m.obs) == 99 * 17
    frames = mc.Codec(1, ids.COMPANION_COMPONENT).encode_parts(m, DT)
    first = (framing.RELAY_DATA_LEN - 99) // framing.RELAY_RECORD.size
    assert len(frames) == 1 + -(-(len(m.obs) - first) // framing.RELAY_PER_PART) == 130
    assert max(len(f) for f in frames) <= framing.MAX_FRAME_LEN
    rx = mc.Codec(2, ids.COMPANION_COMPONENT, light_estimates=True)
    asm = mc.RelayAssembler()
    parts = [p for f in reversed(frames) for p in rx.decode(f)]
    wholes = [w for p in parts
              if (w := asm.add(p.uav_id, p.time_usec, p.stage, p.part, p.parts, p))]
    assert len(wholes) == 1 and mc.relay_from_parts(wholes[0], 99, DT) == expected_back(m)
    assert len(mc.batch(frames)) == 5


def test_an_empty_message_is_one_short_part_and_pymavlink_reads_it():
    m = RelayMessage(2, 0.1, 1, (-1, 0, -1), ())
    (frame,) = mc.Codec(2, ids.COMPANION_COMPONENT).encode_parts(m, DT)
    assert len(frame) < 40  # MAVLink 2 drops the unused data
    # pymavlink's own decoder (a codec without light messages) gives its message object,
    # which relay_from_parts reads as well
    (msg,) = mc.Codec(1, 191).decode(frame)
    assert msg.get_type() == "FLEET_RELAY" and (msg.part, msg.parts, msg.n_obs) == (0, 1, 0)
    assert mc.relay_from_parts([msg], 3, DT) == m
    mav = mc.dialect.MAVLink(None)
    assert mav.parse_char(bytearray(frame)).get_type() == "FLEET_RELAY"


def test_what_does_not_fit_the_wire_is_refused_at_the_sender():
    tx = mc.Codec(1, ids.COMPANION_COMPONENT)
    with pytest.raises(ValueError, match="not within 254 steps"):
        tx.encode_parts(RelayMessage(1, 100.0, 0, (5,), (((1, 300), (1.0, 1.0, 1.0, 1.0)),)), DT)
    with pytest.raises(ValueError, match="after the message's step"):
        tx.encode_parts(RelayMessage(1, 0.1, 0, (3,), ()), DT)
    with pytest.raises(ValueError, match="too large"):
        tx.encode_parts(RelayMessage(1, 0.1, 0, (0,), (((1, 0), (1e39, 1.0, 1.0, 1.0)),)), DT)
    with pytest.raises(ValueError, match="not finite"):
        tx.encode_parts(RelayMessage(1, 0.1, 0, (0,), (((1, 0), (np.nan, 1.0, 1.0, 1.0)),)), DT)
    with pytest.raises(ValueError, match="cannot encode FLEET_RELAY"):
        tx.encode_parts(RelayMessage(1, 0.1, 0, (0,), (((256, 0), (1.0, 1.0, 1.0, 1.0)),)), DT)


# -- malformed and lost parts: counted and dropped, never raised -----------------------


def _parts(m: RelayMessage, system: int | None = None) -> list[bytes]:
    return mc.Codec(system or m.uav, ids.COMPANION_COMPONENT).encode_parts(m, DT)


def _forged(time_usec: int, part: int, parts: int, uav: int, n_known: int, n_obs: int,
            data: bytes, stage: int = 0) -> bytes:
    payload = framing.RELAY_HEADER.pack(time_usec, part, parts, uav, stage, n_known, n_obs)
    payload += data + bytes(framing.RELAY_DATA_LEN - len(data))
    return framing.relay_frame(payload, 0, uav, ids.COMPANION_COMPONENT)


def test_malformed_parts_are_counted_and_dropped():
    """The codec refuses parts whose counts are incoherent (`bad_value`); the numbers are
    read when the message is whole, by the follower that fuses it (the hub only forwards):
    a NaN or a zero variance makes the message malformed there."""
    rx = mc.Codec(1, ids.COMPANION_COMPONENT, light_estimates=True)
    rec = framing.RELAY_RECORD.pack
    bad = [
        _forged(100_000, 2, 2, 3, 0, 0, b""),  # part index beyond the count
        _forged(100_000, 1, 3, 3, 4, 0, b"\0" * 4),  # known lags outside part 0
        _forged(100_000, 0, 1, 3, 4, 20, b"\0" * 4),  # counts overrun the data
        _forged(100_000, 0, 1, 3, 0, 0, b"", stage=FINAL_STAGE),  # a relay part is no final
    ]
    for frame in bad:
        assert rx.decode(frame) == []
    assert rx.counters.bad_value == len(bad)
    for values in ((float("nan"), 0.0, 9.0, 9.0), (0.0, 0.0, 0.0, 9.0),
                   (0.0, float("inf"), 9.0, 9.0), (0.0, 0.0, 9.0, float("nan"))):
        (p,) = rx.decode(_forged(100_000, 0, 1, 3, 1, 1, b"\0" + rec(0, 1, *values)))
        with pytest.raises(ValueError, match="observation"):
            mc.relay_from_parts([p], 1, DT)
    good = _parts(RelayMessage(3, 0.1, 0, (-1, -1, 0), ()))[0]
    broken = bytearray(good)
    broken[-1] ^= 0xFF
    assert rx.decode(bytes(broken)) == [] and rx.counters.bad_crc == 1
    assert rx.decode(good[:-5]) == [] and rx.counters.truncated == 1


def test_assembler_counts_what_it_cannot_use():
    asm = mc.RelayAssembler()
    assert asm.add(2, 100, 0, 0, 3, "a") is None
    assert asm.add(2, 100, 0, 0, 3, "a") is None  # a duplicate
    assert asm.add(2, 100, 0, 1, 4, "b") is None  # a count that disagrees: message gone
    assert asm.add(2, 100, 0, 2, 3, "c") is None
    assert asm.add(2, 100, 0, 0, 1, "d") == ["d"]  # another stage's one-part message
    assert asm.add(2, 200, 1, 0, 2, "e") is None  # the sender moved on: 100/0 incomplete
    assert asm.add(2, 100, 0, 1, 3, "f") is None  # a part of an older step
    assert asm.add(2, 200, 1, 1, 2, "g") == ["e", "g"]
    assert asm.add(2, 300, 0, 1, 1, "h") is None  # part 1 of a one-part message
    assert asm.counters == {"relay_duplicate_part": 1, "relay_malformed": 2,
                            "relay_incomplete": 1, "relay_stale_part": 1}


def test_parts_naming_followers_or_steps_the_fleet_has_not_are_refused():
    rng = random.Random(5)
    m = relay_message(4, 3, 10, rng)
    rx = mc.Codec(9, 191, light_estimates=True)
    parts = [p for f in _parts(m) for p in rx.decode(f)]
    with pytest.raises(ValueError, match="known lags in a fleet of 3"):
        mc.relay_from_parts(parts, 3, DT)
    odd = RelayMessage(1, 0.3, 0, (2, 2), (((7, 2), (1.0, 1.0, 1.0, 1.0)),))
    parts = [p for f in _parts(odd) for p in rx.decode(f)]
    with pytest.raises(ValueError, match="observation of follower 7"):
        mc.relay_from_parts(parts, 2, DT)


# -- the hub: one logical message per (sender, step, stage) ----------------------------


def _hub(ok: bool = True, n: int = 4) -> Hub:
    link_ok = np.full((10, 2, n, 2), ok)
    hub = Hub(n, LinkEmulator(link_ok, n, 1), DT, True)
    for i in range(1, n + 1):
        hub.join(i, 0.0)
    hub.begin_step(0)
    return hub


def _hub_parts(m: RelayMessage) -> list[tuple[mc.RelayFrame, bytes]]:
    rx = mc.Codec(ids.GROUND_SYSTEM, 0, light_estimates=True)
    return [(p, bytes(p.get_msgbuf())) for f in _parts(m) for p in rx.decode(f)]


def test_hub_routes_a_whole_relay_message_once_and_its_parts_together():
    rng = random.Random(7)
    hub = _hub()
    m1 = relay_message(4, 2, 0, rng, uav=1, fill=1.0)
    m3 = relay_message(4, 2, 0, rng, uav=3, fill=1.0)
    p1, p3 = _hub_parts(m1), _hub_parts(m3)
    assert len(p1) == 1  # 8 observations: one part; make it three with a bigger fleet
    big = relay_message(4, 2, 0, rng, uav=1)
    big = RelayMessage(1, big.t_s, 0, big.known, tuple(
        ((j, 0), (1.0, 2.0, 9.0, 9.0)) for j in range(1, 5)) * 8)
    pb = _hub_parts(big)
    assert len(pb) == 3
    for p, raw in pb[:-1]:
        assert hub.route_part(1, p, raw, 0.1) == []  # not whole yet: nothing decided
    assert hub.forwarded == 0 and 1 not in hub._stage_seen.get(0, set())
    out1 = hub.route_part(1, pb[-1][0], pb[-1][1], 0.1)
    assert out1 == [] and hub.forwarded == 2  # 2 and 4 wait for their other neighbour
    out3 = hub.route_part(3, p3[0][0], p3[0][1], 0.1)
    whole = b"".join(raw for _, raw in pb)
    assert Forward(2, whole) in out3 and Forward(4, whole) in out3  # back to back
    assert Forward(2, p3[0][1]) in out3
    assert framing.split_frames(whole) == [raw for _, raw in pb]
    assert p1  # (m1 unused: the bigger message stood in for it)


def test_hub_loses_a_relay_message_whole_on_a_cut_link():
    hub = _hub(ok=False)
    rng = random.Random(8)
    out = []
    for i in range(1, 5):
        for p, raw in _hub_parts(relay_message(4, 2, 0, rng, uav=i)):
            out += hub.route_part(i, p, raw, 0.1) or []
    drops = [a for a in out if isinstance(a, Dropped)]
    assert len(drops) == 8  # one per (sender, neighbour), recorded as FLEET_RELAY's
    assert {a.msgid for a in drops} == {framing.MSG_FLEET_RELAY}
    assert not any(isinstance(a, Forward) for a in out)
    p, raw = _hub_parts(relay_message(4, 2, 0, rng, uav=2))[0]
    assert hub.route_part(3, p, raw, 0.1) is None and hub.drops["foreign"] == 1


# -- the companion: a message missing a part is a message lost -------------------------


def _tracking(n: int = 4):
    from companion.tracking import Emit, Tracking

    sc = parse_scenario({"fleet": {"uavs": n, "radius_m": 16.0},
                         "fusion": {"rule": "relay", "iterations": 1}})
    tr = Tracking(sc, 2, free=False)
    tr.tick(0.1, 0.0)
    assert any(isinstance(o, Emit) for o in tr.drain())
    return tr


def test_a_relay_message_missing_a_part_is_not_fused():
    """Follower 2 (neighbours 1 and 3) gets 1's message whole and 3's without its middle
    part: 3's is lost (as in the core when the link drops it), 1's is fused."""
    tr = _tracking()
    m1 = RelayMessage(1, 0.1, 0, (0, -1, -1, -1), (((1, 0), (1.0, 2.0, 9.0, 9.0)),) * 1)
    many = tuple(((j, 0), (1.0 + j, 2.0, 9.0, 9.0)) for j in (3, 4)) * 14  # 28: 3 parts
    m3 = RelayMessage(3, 0.1, 0, (-1, -1, 0, 0), many)
    rx = mc.Codec(2, ids.COMPANION_COMPONENT, light_estimates=True)
    p1 = [p for f in _parts(m1) for p in rx.decode(f)]
    p3 = [p for f in _parts(m3) for p in rx.decode(f)]
    assert len(p3) == 3
    assert tr.neighbour(p1[0], 0.0)
    assert not tr.neighbour(p3[0], 0.0) and not tr.neighbour(p3[2], 0.0)
    f = tr.follower
    assert not f.round_complete()  # still waiting for 3
    inbox = f._round.inbox[0]
    assert set(inbox) == {1} and inbox[1] == expected_back(m1)
    tr.grace((0.1, -1))  # the round's timer: fuse what came
    assert not f.in_step
    # the missing part, late: the message is whole, but its round is over (stale)
    tr.tick(0.2, 0.1)
    stale = tr.follower.counters.messages_stale
    assert tr.neighbour(p3[1], 0.2) and tr.follower.counters.messages_stale == stale + 1
    assert 3 not in tr.follower._round.inbox.get(0, {})


def test_a_relay_part_naming_a_follower_outside_the_fleet_is_counted():
    tr = _tracking()
    bad = RelayMessage(1, 0.1, 0, (0, -1, -1, -1), (((9, 0), (1.0, 2.0, 9.0, 9.0)),))
    rx = mc.Codec(2, ids.COMPANION_COMPONENT, light_estimates=True)
    (p,) = [p for f in _parts(bad) for p in rx.decode(f)]
    assert not tr.neighbour(p, 0.0)
    assert tr.counters["relay_malformed"] == 1 and 1 not in tr.follower._round.inbox.get(0, {})


def test_relay_flies_live_and_the_shipped_scenario_is_nominal_16_with_relay():
    from fleettrack.scenario import load_scenario
    from fleettrack.scenario.checks import check_live

    sc = load_scenario(SCENARIO_DIR / "relay-16.toml")
    nominal = load_scenario(SCENARIO_DIR / "nominal-16.toml")
    check_live(sc)
    assert sc.fusion.rule == "relay" and sc.fdi.sensor_test == "prediction"
    assert (sc.n_uavs, sc.radius_m, sc.duration_s, sc.seed) == (
        nominal.n_uavs, nominal.radius_m, nominal.duration_s, nominal.seed)


def test_after_a_clock_reset_relay_messages_of_the_new_run_are_taken():
    """The simulator restarted (its clock went back): the assembler forgets the old run's
    steps, or every part of the new run would look older than the last one seen."""
    tr = _tracking()
    rx = mc.Codec(2, ids.COMPANION_COMPONENT, light_estimates=True)
    tr.tick(5.0, 0.1)
    late = RelayMessage(1, 5.0, 0, (49, -1, -1, -1), ())
    (p,) = [p for f in _parts(late) for p in rx.decode(f)]
    assert tr.neighbour(p, 0.1)
    for t in (0.1, 0.2, 0.3):  # the clock went back (three ticks in a row): a new run
        tr.tick(t, 0.2 + t)
    assert tr.counters["clock_resets"] == 1
    now = RelayMessage(1, tr.follower.t_s, 0, (2, -1, -1, -1), ())
    (q,) = [p for f in _parts(now) for p in rx.decode(f)]
    assert tr.neighbour(q, 0.6) and 1 in tr.follower._round.inbox[0]
    assert tr.counters["relay_stale_part"] == 0
