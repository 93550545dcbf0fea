"""The dialect, the generated module and the sans-IO codec."""

from __future__ import annotations

import math
import random
import struct
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleettrack.core.types import FINAL_STAGE, Estimate, FaultKind, Verdict, VerdictState
from fleettrack.mavlink import ids
from fleettrack.mavlink.codec import (
    SIGNING_EPOCH_UNIX_S,
    Codec,
    DropReason,
    EstimateFlags,
    FaultAction,
    FaultLabelState,
    FaultSource,
    counters_msg,
    dialect,
    drop_msg,
    estimate_flags,
    estimate_from_msg,
    estimate_to_msg,
    fault_command_msg,
    fault_label_msg,
    follow_target_msg,
    global_position_int_msg,
    message_from_msg,
    observation_from_follow_target,
    observation_from_global_position_int,
    s_to_usec,
    signing_timestamp,
    sync_msg,
    truth_from_msg,
    truth_msg,
    usec_to_s,
    verdict_from_msg,
    verdict_to_msg,
)
from fleettrack.mavlink.geo import Home
from fleettrack.mavlink.regenerate import (
    DIALECT_XML,
    GENERATED_DIR,
    message_definitions_dir,
    regenerate,
)

KEY = bytes(range(32))
NOW = 1_750_000_000.0  # a Unix time, seconds
HOME = Home(47.397742, 8.545594, 488.0)

finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e12, max_value=1e12)
f32 = st.floats(allow_nan=False, allow_infinity=False, width=32)
u8 = st.integers(0, 255)
# No per-example deadline: the machine is shared with other test runs.
relaxed = settings(deadline=None)

times = st.floats(min_value=0.0, max_value=1e6, allow_nan=False)


def roundtrip(msg, tx: Codec | None = None, rx: Codec | None = None):
    tx = tx or Codec(1, 191)
    rx = rx or Codec(2, 191)
    [out] = rx.decode(tx.encode(msg))
    assert out.get_type() == msg.get_type()
    return out


# --- dialect and generated module ---


def _message_ids(xml: Path) -> dict[int, str]:
    return {int(m.get("id")): m.get("name") for m in ET.parse(xml).getroot().iter("message")}


@pytest.mark.heavy
def test_generated_module_is_up_to_date(tmp_path: Path) -> None:
    regenerate(tmp_path)
    for name in ("fleettrack.py", "light.py", "__init__.py"):
        fresh = (tmp_path / name).read_text(encoding="utf-8")
        committed = (GENERATED_DIR / name).read_text(encoding="utf-8")
        assert fresh == committed, f"generated/{name} is stale: run `make dialect`"


STANDARD_ADDED = {300: "PROTOCOL_VERSION"}
"""MAVLink's own messages the shipped definitions lack, defined in our XML as upstream."""


def test_dialect_ids_in_range_and_not_in_common() -> None:
    ours = _message_ids(DIALECT_XML)
    assert {i: ours.pop(i) for i in STANDARD_ADDED} == STANDARD_ADDED
    assert ours and all(42100 <= i <= 42119 for i in ours)
    defs = message_definitions_dir()
    for base in ("common.xml", "standard.xml", "minimal.xml"):
        theirs = _message_ids(defs / base)
        assert not set(ours) & set(theirs), base
        assert not set(ours.values()) & set(theirs.values()), base
    for msgid, name in ours.items():
        assert dialect.mavlink_map[msgid].msgname == name


def test_dialect_enums_prefixed_and_everything_described() -> None:
    root = ET.parse(DIALECT_XML).getroot()
    assert [i.text for i in root.iter("include")] == ["common.xml"]
    for enum in root.iter("enum"):
        assert enum.get("name").startswith("FLEETTRACK_")
        assert (enum.findtext("description") or "").strip()
        for entry in enum.iter("entry"):
            assert entry.get("name").startswith(enum.get("name") + "_")
            assert (entry.findtext("description") or "").strip()
    for msg in root.iter("message"):
        assert (msg.findtext("description") or "").strip(), msg.get("name")
        for field in msg.iter("field"):
            assert (field.text or "").strip(), f"{msg.get('name')}.{field.get('name')}"


@pytest.mark.parametrize(
    ("enum_name", "py_enum"),
    [
        ("FLEETTRACK_FAULT_KIND", FaultKind),
        ("FLEETTRACK_VERDICT_STATE", VerdictState),
        ("FLEETTRACK_FAULT_LABEL_STATE", FaultLabelState),
        ("FLEETTRACK_FAULT_SOURCE", FaultSource),
        ("FLEETTRACK_DROP_REASON", DropReason),
        ("FLEETTRACK_FAULT_ACTION", FaultAction),
        ("FLEETTRACK_ESTIMATE_FLAGS", EstimateFlags),
    ],
)
def test_python_enums_match_dialect(enum_name: str, py_enum: type) -> None:
    wire = {
        e.name.removeprefix(enum_name + "_"): v
        for v, e in dialect.enums[enum_name].items()
        if not e.name.endswith("_ENUM_END")
    }
    ours = {m.name: int(m) for m in py_enum if int(m) != 0}  # type: ignore[attr-defined]
    assert ours == wire


def test_ids_conventions() -> None:
    assert ids.AUTOPILOT_COMPONENT == dialect.MAV_COMP_ID_AUTOPILOT1
    assert ids.COMPANION_COMPONENT == dialect.MAV_COMP_ID_ONBOARD_COMPUTER
    assert ids.SENSOR_COMPONENT == dialect.MAV_COMP_ID_CAMERA
    assert ids.GROUND_COMPONENT == dialect.MAV_COMP_ID_MISSIONPLANNER
    assert ids.companion(3) == ids.Endpoint(3, 191)
    assert ids.sensor(8) == ids.Endpoint(8, 100)
    assert ids.autopilot(1) == ids.Endpoint(1, 1)
    assert ids.Endpoint(100, 1) == ids.TARGET and ids.Endpoint(250, 190) == ids.GROUND
    assert ids.fleet_systems(8) == frozenset({1, 2, 3, 4, 5, 6, 7, 8, 100, 250})
    for bad in (0, 100, 250):
        with pytest.raises(ValueError):
            ids.uav_system(bad)


# --- round trips of every dialect message ---


def _estimate(dim: int, data: st.DataObject, uav: int, stage: int) -> Estimate:
    x = np.array(data.draw(st.lists(finite, min_size=dim, max_size=dim)))
    upper = data.draw(
        st.lists(finite, min_size=dim * (dim + 1) // 2, max_size=dim * (dim + 1) // 2)
    )
    P = np.zeros((dim, dim))
    P[np.triu_indices(dim)] = upper
    P = np.triu(P) + np.triu(P, 1).T
    t_s = data.draw(times)
    return Estimate(uav=uav, t_s=t_s, stage=stage, x=x, P=P)


@relaxed
@given(data=st.data(), dim=st.sampled_from([2, 4]), uav=st.integers(1, 255), stage=u8, flags=u8)
def test_estimate_roundtrip_exact(data, dim, uav, stage, flags) -> None:
    est = _estimate(dim, data, uav, stage)
    out = roundtrip(estimate_to_msg(est, flags))
    back = estimate_from_msg(out)
    assert back.uav == uav and back.stage == stage
    assert back.t_s == usec_to_s(s_to_usec(est.t_s))
    assert abs(back.t_s - est.t_s) <= 0.5e-6 + 1e-9  # quantised to 1 µs
    assert np.array_equal(back.x, est.x) and np.array_equal(back.P, est.P)
    assert estimate_flags(out) == flags
    assert list(out.x[dim:]) == [0.0] * (4 - dim)
    assert list(out.cov[len(np.triu_indices(dim)[0]) :]) == [0.0] * (10 - dim * (dim + 1) // 2)


def test_estimate_cov_layout() -> None:
    P = np.arange(16.0).reshape(4, 4)
    P = np.triu(P) + np.triu(P, 1).T
    est = Estimate(uav=1, t_s=0.1, stage=FINAL_STAGE, x=np.zeros(4), P=P)
    assert list(estimate_to_msg(est).cov) == [0, 1, 2, 3, 5, 6, 7, 10, 11, 15]
    est2 = Estimate(uav=1, t_s=0.1, stage=0, x=np.zeros(2), P=np.array([[4.0, 1.0], [1.0, 9.0]]))
    assert list(estimate_to_msg(est2).cov) == [4, 1, 9] + [0] * 7
    with pytest.raises(ValueError):
        estimate_to_msg(Estimate(uav=1, t_s=0, stage=0, x=np.zeros(3), P=np.eye(3)))


@relaxed
@given(
    t=times,
    reporter=u8,
    kind=st.sampled_from(FaultKind),
    state=st.sampled_from(VerdictState),
    subject=u8,
    peer=u8,
    stat=f32,
)
def test_verdict_roundtrip(t, reporter, kind, state, subject, peer, stat) -> None:
    v = Verdict(t, reporter, kind, state, subject, peer, stat)
    back = verdict_from_msg(roundtrip(verdict_to_msg(v)))
    assert back == Verdict(usec_to_s(s_to_usec(t)), reporter, kind, state, subject, peer, stat)


def test_verdict_statistic_inf_is_clipped() -> None:
    v = Verdict(1.0, 1, FaultKind.SENSOR, VerdictState.DETECTED, 1, 0, math.inf)
    assert math.isfinite(verdict_from_msg(roundtrip(verdict_to_msg(v))).statistic)


homes = st.builds(
    Home,
    st.floats(-80, 80),
    st.floats(-180, 180),
    st.floats(-400, 5000),
)


@relaxed
@given(t=times, x=st.lists(finite, min_size=4, max_size=4), home=homes)
def test_truth_roundtrip(t, x, home) -> None:
    back = truth_from_msg(roundtrip(truth_msg(t, x, home)))
    assert back.x == tuple(x) and back.t_s == usec_to_s(s_to_usec(t))
    assert abs(back.home.lat_deg - home.lat_deg) <= 0.6e-7
    assert abs(back.home.lon_deg - home.lon_deg) <= 0.6e-7
    assert back.home.alt_m == pytest.approx(home.alt_m, abs=1e-3)


@relaxed
@given(
    t=times,
    idx=st.integers(0, 65535),
    kind=st.sampled_from(FaultKind),
    state=st.sampled_from(FaultLabelState),
    uav=u8,
    peer=u8,
    source=st.sampled_from(FaultSource),
    mag=f32,
    detail=st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=24),
)
def test_fault_label_roundtrip(t, idx, kind, state, uav, peer, source, mag, detail) -> None:
    msg = fault_label_msg(
        t, idx, kind, state, uav, peer=peer, source=source, magnitude=mag, detail=detail
    )
    out = roundtrip(msg)
    assert (out.time_usec, out.fault_index, out.kind, out.state) == (s_to_usec(t), idx, kind, state)
    assert (out.uav, out.peer, out.source, out.magnitude) == (uav, peer, source, mag)
    assert out.detail == detail.rstrip("\x00")


@relaxed
@given(t=times, stage=u8)
def test_sync_roundtrip(t, stage) -> None:
    out = roundtrip(sync_msg(t, stage))
    assert (out.time_usec, out.stage) == (s_to_usec(t), stage)


@relaxed
@given(t=times, src=u8, dst=u8, msgid=st.integers(0, 2**24 - 1), reason=st.sampled_from(DropReason))
def test_drop_roundtrip(t, src, dst, msgid, reason) -> None:
    out = roundtrip(drop_msg(t, src, dst, msgid, reason))
    assert (out.time_usec, out.src, out.dst, out.msgid, out.reason) == (
        s_to_usec(t),
        src,
        dst,
        msgid,
        reason,
    )


@relaxed
@given(t=times, uav=u8, c=st.lists(st.integers(0, 2**32 - 1), min_size=6, max_size=6))
def test_counters_roundtrip(t, uav, c) -> None:
    names = ("received", "dropped", "rejected", "bad_crc", "unknown", "published")
    out = roundtrip(counters_msg(t, uav, **dict(zip(names, c, strict=True))))
    assert out.uav_id == uav and [getattr(out, n) for n in names] == c


@relaxed
@given(
    t=times,
    action=st.sampled_from(FaultAction),
    kind=st.sampled_from(FaultKind),
    uav=u8,
    peer=u8,
    vx=f32,
    vy=f32,
)
def test_fault_command_roundtrip(t, action, kind, uav, peer, vx, vy) -> None:
    msg = fault_command_msg(t, action, kind, uav, peer=peer, value_x=vx, value_y=vy)
    out = roundtrip(msg)
    assert (out.action, out.kind, out.uav, out.peer, out.value_x, out.value_y) == (
        action,
        kind,
        uav,
        peer,
        vx,
        vy,
    )


def test_protocol_version_is_the_standard_frame() -> None:
    """Field for field as upstream MAVLink: the frame's CRC is the one any MAVLink 2
    library computes with the standard CRC extra (217), over the standard 22 bytes."""
    from pymavlink.generator.mavcrc import x25crc

    msg = dialect.MAVLink_protocol_version_message(200, 100, 200, list(range(8)), [0] * 8)
    raw = Codec(1, 1).encode(msg)
    assert raw[0] == 0xFD and int.from_bytes(raw[7:10], "little") == 300
    payload_len = raw[1]
    assert payload_len <= 22  # the trailing zeros truncated, as MAVLink 2 does
    crc = x25crc(raw[1:10 + payload_len])
    crc.accumulate(bytes([217]))
    assert int.from_bytes(raw[10 + payload_len:12 + payload_len], "little") == crc.crc
    back = roundtrip(msg)
    assert (back.version, back.min_version, back.max_version) == (200, 100, 200)
    assert list(back.spec_version_hash) == list(range(8))


def test_every_dialect_message_has_a_roundtrip_test() -> None:
    tested = {"FLEET_ESTIMATE", "FLEET_VERDICT", "FLEET_TRUTH", "FLEET_FAULT_LABEL"}
    tested |= {"FLEET_DROP", "FLEET_COUNTERS", "FLEET_FAULT_COMMAND", "FLEET_SYNC"}
    tested |= {"FLEET_LINKS"}  # tests/test_range_live.py
    tested |= {"FLEET_RELAY"}  # tests/test_relay_wire.py
    tested |= {"FLEET_LAGSUM"}  # tests/test_lagsum_wire.py
    tested |= {"FLEET_ESTIMATE_PACKED"}  # tests/test_encoding.py
    tested |= {"FLEET_DETECTIONS", "FLEET_TARGET_TRUTH", "FLEET_TRACK"}  # tests/test_mtlive.py
    tested |= {"FLEET_SCAN_RELAY"}  # tests/test_mtrelay_live.py
    tested |= {"PROTOCOL_VERSION"}  # below
    assert set(_message_ids(DIALECT_XML).values()) == tested


# --- geodetic conversions ---

offsets = st.floats(-5000, 5000)


@relaxed
@given(home=homes, e=offsets, n=offsets)
def test_home_enu_roundtrip(home, e, n) -> None:
    lat, lon, alt = home.from_enu(e, n, 0.0)
    e2, n2, u2 = home.to_enu(lat, lon, alt)
    assert e2 == pytest.approx(e, abs=1e-6) and n2 == pytest.approx(n, abs=1e-6)
    assert u2 == pytest.approx(0.0, abs=1e-6)


def test_home_validates() -> None:
    for args in ((91.0, 0.0), (0.0, 181.0), (math.nan, 0.0), (0.0, 0.0, math.inf)):
        with pytest.raises(ValueError):
            Home(*args)


@relaxed
@given(
    home=homes,
    e=offsets,
    n=offsets,
    t=st.integers(0, 10**9),
    var=st.tuples(st.floats(0.125, 1e4, width=32), st.floats(0.125, 1e4, width=32)),
)
def test_follow_target_observation_roundtrip(home, e, n, t, var) -> None:
    """degE7 quantisation: 1e-7 deg is ~1.1 cm, so within 1 cm per axis."""
    t_s = t / 1000
    lat, lon, alt = home.from_enu(e, n, 0.0)
    msg = follow_target_msg(t_s, lat, lon, alt, var)
    sensor = ids.sensor(3)
    out = roundtrip(msg, tx=Codec(sensor.system, sensor.component))
    assert out.get_srcSystem() == 3 and out.get_srcComponent() == 100
    assert out.est_capabilities & 1 and list(out.attitude_q) == [1, 0, 0, 0]
    obs = observation_from_follow_target(out, home)
    assert obs.t_s == t_s
    assert obs.z_m[0] == pytest.approx(e, abs=0.01) and obs.z_m[1] == pytest.approx(n, abs=0.01)
    assert obs.var_m2 == var
    assert list(out.position_cov) == [var[1], var[0], max(var)]  # NED: north, east, down


def test_follow_target_details() -> None:
    msg = follow_target_msg(1.2345, 47.0, 8.0, 500.0, (4.0, 9.0), vel_ned_mps=(6.0, 8.0, 0.0))
    assert msg.timestamp == 1234 or msg.timestamp == 1235
    assert msg.est_capabilities == 0b11 and list(msg.vel) == [6.0, 8.0, 0.0]
    assert msg.lat == 470_000_000 and msg.lon == 80_000_000
    with pytest.raises(ValueError):
        follow_target_msg(0.0, 91.0, 0.0, 0.0, (1.0, 1.0))
    with pytest.raises(ValueError):
        follow_target_msg(0.0, 0.0, 0.0, 0.0, (0.0, 1.0))
    unknown_cov = dialect.MAVLink_follow_target_message(
        0, 1, 0, 0, 0.0, [0] * 3, [0] * 3, [1, 0, 0, 0], [0] * 3, [0.0] * 3, 0
    )
    with pytest.raises(ValueError):
        observation_from_follow_target(unknown_cov, HOME)
    obs = observation_from_follow_target(unknown_cov, Home(0, 0, 0), default_var_m2=(9.0, 9.0))
    assert obs.var_m2 == (9.0, 9.0) and obs.z_m == pytest.approx((0.0, 0.0), abs=1e-9)


@relaxed
@given(home=homes, e=offsets, n=offsets, t=st.integers(0, 2**32 - 1))
def test_global_position_int_observation(home, e, n, t) -> None:
    lat, lon, alt = home.from_enu(e, n, 0.0)
    msg = global_position_int_msg(t / 1000, lat, lon, alt, vel_ned_mps=(6.0, 8.0, 0.0))
    out = roundtrip(msg, tx=Codec(ids.TARGET_SYSTEM, ids.TARGET_COMPONENT))
    obs = observation_from_global_position_int(out, home, (9.0, 9.0))
    assert obs.t_s == t / 1000
    # degE7 in lat/lon, mm in altitude
    assert obs.z_m[0] == pytest.approx(e, abs=0.01) and obs.z_m[1] == pytest.approx(n, abs=0.01)
    assert (out.vx, out.vy, out.vz) == (600, 800, 0)


# --- framing: chunks, several packets, bad input ---


def _packets(codec: Codec, count: int) -> list[bytes]:
    out = []
    for k in range(count):
        est = Estimate(uav=1, t_s=k * 0.1, stage=k % 256, x=np.full(4, k + 0.5), P=np.eye(4) * k)
        out.append(codec.encode(estimate_to_msg(est)))
        out.append(codec.encode(codec.mav.heartbeat_encode(6, 8, 0, 0, 4)))
    return out


def test_several_packets_per_datagram() -> None:
    pkts = _packets(Codec(1, 191), 5)
    rx = Codec(2, 191)
    msgs = rx.decode(b"".join(pkts))
    assert [m.get_type() for m in msgs] == ["FLEET_ESTIMATE", "HEARTBEAT"] * 5
    assert [m.get_seq() for m in msgs] == list(range(10))
    assert rx.counters.decoded == 10 and rx.counters.dropped == 0 and rx.counters.received == 1


@pytest.mark.parametrize("seed", range(5))
def test_stream_in_odd_sized_chunks(seed: int) -> None:
    pkts = _packets(Codec(1, 191), 20)
    stream = b"".join(pkts)
    rng = random.Random(seed)
    rx = Codec(2, 191)
    msgs = []
    i = 0
    while i < len(stream):
        step = rng.choice([1, 2, 3, 5, 7, 13, 31, 97, 301])
        msgs += rx.feed(stream[i : i + step])
        i += step
    assert len(msgs) == 40 and rx.counters.dropped == 0
    assert [m.get_seq() for m in msgs] == list(range(40))


def test_stream_resyncs_after_garbage() -> None:
    pkts = _packets(Codec(1, 191), 3)
    stream = pkts[0] + b"\x00\xfd\x30\x00garbage" + pkts[1][:-4] + b"".join(pkts[2:])
    rx = Codec(2, 191)
    msgs = []
    for k in range(0, len(stream), 3):
        msgs += rx.feed(stream[k : k + 3])
    assert len(msgs) == len(pkts) - 1  # the damaged one is lost, the others found
    assert rx.counters.dropped >= 1


def test_datagram_split_in_two_is_dropped_cleanly() -> None:
    pkt = _good()
    rx = Codec(2, 191)
    assert rx.decode(pkt[:7]) == [] and rx.decode(pkt[7:]) == []
    assert rx.counters.truncated == 1 and rx.counters.bad_frame == 1
    assert len(rx.decode(pkt)) == 1  # state left clean


def _good() -> bytes:
    return Codec(1, 191).encode(Codec(1, 191).mav.heartbeat_encode(6, 8, 0, 0, 4))


def _frame_v2(msgid: int, payload: bytes, crc: int = 0x1234) -> bytes:
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 1, 1, msgid & 0xFFFF, msgid >> 16)
    return hdr + payload + struct.pack("<H", crc)


def _corrupt_crc() -> bytes:
    pkt = bytearray(_good())
    pkt[12] ^= 0x55
    return bytes(pkt)


def _nan_estimate() -> bytes:
    msg = dialect.MAVLink_fleet_estimate_message(1, 1, 255, 4, 0, [math.nan, 0, 0, 0], [0.0] * 10)
    return Codec(1, 191).encode(msg)


def _inf_cov_estimate() -> bytes:
    msg = dialect.MAVLink_fleet_estimate_message(1, 1, 255, 2, 0, [0.0] * 4, [math.inf] + [0.0] * 9)
    return Codec(1, 191).encode(msg)


def _bad_dim_estimate() -> bytes:
    msg = dialect.MAVLink_fleet_estimate_message(1, 1, 255, 3, 0, [0.0] * 4, [0.0] * 10)
    return Codec(1, 191).encode(msg)


def _follow_target(lat: int, lon: int, cov: float = 1.0) -> bytes:
    msg = dialect.MAVLink_follow_target_message(
        5, 1, lat, lon, 0.0, [0] * 3, [0] * 3, [1, 0, 0, 0], [0] * 3, [cov] * 3, 0
    )
    return Codec(3, 100).encode(msg)


def _bad_verdict_kind() -> bytes:
    return Codec(1, 191).encode(dialect.MAVLink_fleet_verdict_message(1, 1, 9, 1, 1, 0, 0.0))


def _gpi_bad_lon() -> bytes:
    msg = dialect.MAVLink_global_position_int_message(1, 0, 1_800_000_001, 0, 0, 0, 0, 0, 0)
    return Codec(100, 1).encode(msg)


BAD_INPUTS = {
    "truncated": lambda: _good()[:-3],
    "truncated_header": lambda: b"\xfd\x09",
    "bad_crc": _corrupt_crc,
    "unknown_msgid": lambda: _frame_v2(42119, b"\x01\x02\x03"),
    "bad_frame": lambda: b"hello, world",
    "bad_frame_iflags": lambda: b"\xfd\x01\x80" + bytes(10),
    "bad_value_nan": _nan_estimate,
    "bad_value_inf": _inf_cov_estimate,
    "bad_value_dim": _bad_dim_estimate,
    "bad_value_lat": lambda: _follow_target(900_000_001, 0),
    "bad_value_lon": lambda: _follow_target(0, -1_800_000_001),
    "bad_value_cov": lambda: _follow_target(0, 0, math.nan),
    "bad_value_kind": _bad_verdict_kind,
    "bad_value_gpi": _gpi_bad_lon,
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_counted_and_next_packet_decodes(case: str) -> None:
    counter = {"truncated_header": "truncated", "bad_frame_iflags": "bad_frame"}.get(case, case)
    counter = "bad_value" if counter.startswith("bad_value") else counter
    bad = BAD_INPUTS[case]()
    rx = Codec(2, 191)
    assert rx.decode(bad) == []
    assert getattr(rx.counters, counter) == 1 and rx.counters.dropped == 1, rx.counters
    # the next datagram decodes
    assert [m.get_type() for m in rx.decode(_good())] == ["HEARTBEAT"]
    # and so does a valid packet after the bad one in the same datagram
    rx2 = Codec(2, 191)
    assert [m.get_type() for m in rx2.decode(bad + _good())] == ["HEARTBEAT"]
    assert rx2.counters.dropped == 1, rx2.counters
    if counter != "truncated":  # followed by more bytes, a cut frame reads as a bad CRC
        assert getattr(rx2.counters, counter) == 1, rx2.counters


def test_unknown_msgid_between_valid_packets_skipped_whole() -> None:
    rx = Codec(2, 191)
    data = _good() + _frame_v2(42999, b"\xfd" * 20) + _frame_v2(42998, b"\x01") + _good()
    assert len(rx.decode(data)) == 2
    assert rx.counters.unknown_msgid == 2 and rx.counters.dropped == 2


@settings(max_examples=200, deadline=None)
@given(junk=st.binary(max_size=600))
def test_random_bytes_never_raise(junk: bytes) -> None:
    rx = Codec(2, 191)
    for m in rx.decode(junk):
        assert isinstance(m, dialect.MAVLink_message)
    rx.feed(junk)
    assert [m.get_type() for m in rx.decode(_good())] == ["HEARTBEAT"]


@relaxed
@given(data=st.data())
def test_random_corruption_of_valid_stream(data) -> None:
    pkts = _packets(Codec(1, 191), 3)
    blob = bytearray(b"".join(pkts))
    for _ in range(data.draw(st.integers(1, 5))):
        blob[data.draw(st.integers(0, len(blob) - 1))] = data.draw(u8)
    rx = Codec(2, 191)
    msgs = rx.decode(bytes(blob))
    assert len(msgs) <= len(pkts)
    assert [m.get_type() for m in rx.decode(_good())] == ["HEARTBEAT"]


def test_seeded_random_datagrams_yield_nothing() -> None:
    rng = random.Random(1234)
    rx = Codec(2, 191)
    for _ in range(300):
        assert rx.decode(rng.randbytes(rng.randint(0, 400))) == []
    assert rx.counters.decoded == 0 and rx.counters.dropped > 0


def test_mavlink1_accepted_without_signing() -> None:
    tx = Codec(1, 191)
    msg = tx.mav.heartbeat_encode(6, 8, 0, 0, 4)
    v1 = msg.pack(tx.mav, force_mavlink1=True)
    assert v1[0] == 0xFE
    assert [m.get_type() for m in Codec(2, 191).decode(v1)] == ["HEARTBEAT"]
    signed_rx = Codec(2, 191, signing_key=KEY)
    assert signed_rx.decode(v1) == [] and signed_rx.counters.unsigned == 1


def test_encode_is_mavlink2_with_ids_and_sequence() -> None:
    tx = Codec(7, 191)
    pkts = [tx.encode(tx.mav.heartbeat_encode(6, 8, 0, 0, 4)) for _ in range(300)]
    assert all(p[0] == 0xFD and p[2] == 0 for p in pkts)  # v2, unsigned
    assert [p[4] for p in pkts] == [k % 256 for k in range(300)]
    assert {(p[5], p[6]) for p in pkts} == {(7, 191)}


def test_foreign_system_rejected() -> None:
    rx = Codec(2, 191, allowed_systems=frozenset({1, 2, 100, 250}))
    assert len(rx.decode(_good())) == 1
    stranger = Codec(42, 1).encode(Codec(42, 1).mav.heartbeat_encode(6, 8, 0, 0, 4))
    assert rx.decode(stranger + _good()) and rx.counters.foreign_system == 1


def test_local_errors_raise() -> None:
    with pytest.raises(ValueError):
        Codec(0, 1)
    with pytest.raises(ValueError):
        Codec(1, 1, signing_key=b"short")
    with pytest.raises(ValueError):
        Codec(1, 1).encode(dialect.MAVLink_fleet_drop_message(0, 300, 1, 1, 1, 0))
    with pytest.raises(ValueError):
        s_to_usec(-1.0)
    with pytest.raises(ValueError):
        fault_label_msg(0, 0, FaultKind.CN, FaultLabelState.START, 1, detail="x" * 25)


# --- signing ---


def _signed_pair(link_id: int = 0) -> tuple[Codec, Codec]:
    return Codec(1, 191, signing_key=KEY, link_id=link_id), Codec(2, 191, signing_key=KEY)


def _hb(codec: Codec, now_s: float | None = NOW) -> bytes:
    return codec.encode(codec.mav.heartbeat_encode(6, 8, 0, 0, 4), now_s=now_s)


def test_signed_accepted_and_timestamp_from_caller() -> None:
    tx, rx = _signed_pair(link_id=7)
    pkt = _hb(tx)
    assert pkt[2] & 0x01 and len(pkt) == 10 + pkt[1] + 2 + 13
    assert pkt[-13] == 7
    ts = int.from_bytes(pkt[-12:-6], "little")
    assert ts == signing_timestamp(NOW) == int((NOW - SIGNING_EPOCH_UNIX_S) * 100_000)
    [m] = rx.decode(pkt, now_s=NOW)
    assert m._signed and m._link_id == 7
    # same caller time: timestamps still increase, so the receiver accepts them
    more = [_hb(tx) for _ in range(5)] + [_hb(tx, now_s=None)]
    assert [int.from_bytes(p[-12:-6], "little") for p in more] == list(range(ts + 1, ts + 7))
    assert len(rx.decode(b"".join(more), now_s=NOW)) == 6
    assert rx.counters.dropped == 0


def test_signing_rejects_unsigned_wrong_key_and_replay() -> None:
    tx, rx = _signed_pair()
    assert rx.decode(_good(), now_s=NOW) == [] and rx.counters.unsigned == 1
    wrong = Codec(1, 191, signing_key=bytes(32))
    assert rx.decode(_hb(wrong), now_s=NOW) == [] and rx.counters.bad_signature == 1
    pkt = _hb(tx)
    assert len(rx.decode(pkt, now_s=NOW)) == 1
    assert rx.decode(pkt, now_s=NOW) == [] and rx.counters.replayed == 1
    assert len(rx.decode(_hb(tx), now_s=NOW)) == 1  # the stream goes on


def test_signing_replay_of_older_packet_and_stale_stream() -> None:
    tx, rx = _signed_pair()
    old, new = _hb(tx), _hb(tx)
    assert len(rx.decode(new, now_s=NOW)) == 1
    assert rx.decode(old, now_s=NOW) == [] and rx.counters.replayed == 1
    # a new stream more than a minute behind the receiver's clock is a replay
    late = Codec(3, 191, signing_key=KEY)
    assert rx.decode(_hb(late, now_s=NOW - 61), now_s=NOW) == [] and rx.counters.replayed == 2
    ok = Codec(4, 191, signing_key=KEY)
    assert len(rx.decode(_hb(ok, now_s=NOW - 59), now_s=NOW)) == 1
    # streams are per (system, component, link)
    other_link = Codec(1, 191, signing_key=KEY, link_id=1)
    assert len(rx.decode(_hb(other_link, now_s=NOW), now_s=NOW)) == 1


def test_forged_packet_does_not_lock_out_stream() -> None:
    tx, rx = _signed_pair()
    forged = bytearray(_hb(tx, now_s=NOW + 3600))
    forged[-1] ^= 0xFF
    assert rx.decode(bytes(forged), now_s=NOW) == [] and rx.counters.bad_signature == 1
    tx2 = Codec(1, 191, signing_key=KEY)
    assert len(rx.decode(_hb(tx2, now_s=NOW), now_s=NOW)) == 1


def test_tampered_payload_with_fixed_crc_is_bad_signature() -> None:
    """An attacker can recompute the CRC, not the signature."""
    tx, rx = _signed_pair()
    msg = tx.mav.heartbeat_encode(6, 8, 0, 0, 4)
    pkt = bytearray(tx.encode(msg, now_s=NOW))
    plen = pkt[1]
    pkt[10] ^= 0x01  # payload byte
    crc = dialect.x25crc(bytes(pkt[1 : 10 + plen]))
    crc.accumulate(struct.pack("B", msg.crc_extra))
    pkt[10 + plen : 12 + plen] = struct.pack("<H", crc.crc)
    assert rx.decode(bytes(pkt), now_s=NOW) == [] and rx.counters.bad_signature == 1


def test_signed_unsigned_receiver_accepts_signed() -> None:
    tx, _ = _signed_pair()
    assert len(Codec(2, 191).decode(_hb(tx))) == 1


@pytest.mark.parametrize("n", [2, 4])
@pytest.mark.parametrize("information", [False, True])
def test_encode_estimate_equals_encoding_the_message(n, information):
    rng = np.random.default_rng(11)
    A = rng.standard_normal((n, n))
    est = Estimate(uav=3, t_s=12.3, stage=1 if information else 255, x=rng.standard_normal(n),
                   P=A @ A.T + np.eye(n), information=information)
    a, b = Codec(3, 191), Codec(3, 191)
    for flags in (0, int(EstimateFlags.LOC_ACTIVE)):
        assert a.encode_estimate(est, flags) == b.encode(estimate_to_msg(est, flags))
    back = estimate_from_msg(Codec(4, 191).decode(a.encode_estimate(est))[0])
    assert back.information == information
    assert np.array_equal(back.x, est.x) and np.array_equal(back.P, est.P)


def test_estimate_from_a_decoded_message_skips_only_the_second_check():
    rng = np.random.default_rng(3)
    A = rng.standard_normal((4, 4))
    est = Estimate(uav=2, t_s=1.5, stage=0, x=rng.standard_normal(4), P=A @ A.T,
                   information=True)
    msg = Codec(4, 191).decode(Codec(2, 191).encode_estimate(est))[0]
    a, b = estimate_from_msg(msg), estimate_from_msg(msg, decoded=True)
    for e in (a, b):
        assert (e.uav, e.t_s, e.stage, e.information) == (2, 1.5, 0, True)
        assert np.array_equal(e.x, est.x) and np.array_equal(e.P, est.P)
    # an undecoded message is still checked
    msg.x = [math.nan, 0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="non-finite"):
        estimate_from_msg(msg)


def test_encode_estimate_signed_equals_encoding_the_message():
    key = bytes(range(32))
    est = Estimate(uav=3, t_s=2.0, stage=255, x=np.arange(4.0), P=np.eye(4))
    a, b = Codec(3, 191, signing_key=key), Codec(3, 191, signing_key=key)
    for now in (1.8e9, 1.8e9, 1.8e9 + 5):
        assert a.encode_estimate(est, now_s=now) == b.encode(estimate_to_msg(est), now_s=now)
    assert a.signing_timestamp == b.signing_timestamp
    msgs = Codec(4, 191, signing_key=key).decode(a.encode_estimate(est, now_s=1.8e9 + 6),
                                                 now_s=1.8e9 + 6)
    assert len(msgs) == 1 and msgs[0].get_signed()


def _estimates(dims: tuple[int, ...] = (4,), signing_key: bytes | None = None) -> list[bytes]:
    rng = np.random.default_rng(len(dims))
    tx = Codec(3, 191, signing_key=signing_key)
    out = []
    for dim in dims:
        for stage, information in ((0, True), (2, True), (FINAL_STAGE, False)):
            A = rng.standard_normal((dim, dim))
            est = Estimate(3, 4.2, stage, rng.standard_normal(dim), A @ A.T + np.eye(dim),
                           information=information)
            out.append(tx.encode_estimate(est, int(EstimateFlags.CN_ACTIVE), now_s=1.8e9))
    return out


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_fast_path_counts_as_the_general_scanner(case: str) -> None:
    """decode's loop for clean frames hands over to `_scan` at the first oddity: the
    messages and counters are those of `_scan` over the whole datagram."""
    bad = BAD_INPUTS[case]()
    good = _estimates()
    for data in (good[0] + bad + good[1], bad + good[0], good[0] + good[1] + bad):
        fast, slow = Codec(2, 191), Codec(2, 191)
        got = fast.decode(data)
        slow.counters.received += 1
        want, _, _ = slow._scan(data, final=True, in_bad_run=False, now_s=None)
        assert [m.get_msgbuf() for m in got] == [m.get_msgbuf() for m in want]
        assert fast.counters == slow.counters


@pytest.mark.parametrize("signed", [False, True])
def test_light_estimates_are_the_messages_fields(signed: bool) -> None:
    key = bytes(range(32)) if signed else None
    frames = _estimates((4, 2), key)
    data = b"".join(frames) + _nan_estimate() + _good() + _inf_cov_estimate()
    full = Codec(2, 191, signing_key=key)
    light = Codec(2, 191, signing_key=key, light_estimates=True)
    a, b = full.decode(data, now_s=1.8e9), light.decode(data, now_s=1.8e9)
    assert full.counters == light.counters
    assert [m.get_type() for m in a] == [m.get_type() for m in b]
    assert len(b) == (6 if signed else 7)  # signed: the unsigned heartbeat is refused too
    pairs = [(m, f) for m, f in zip(a, b, strict=True) if m.get_type() == "FLEET_ESTIMATE"]
    assert len(pairs) == 6
    for m, f in pairs:
        assert type(f).__name__ == "EstimateFrame"
        for name in ("time_usec", "uav_id", "stage", "dim", "flags"):
            assert getattr(f, name) == getattr(m, name)
        assert list(f.x) == m.x and list(f.cov) == m.cov
        assert (f.get_srcSystem(), f.get_srcComponent(), f.get_seq(), f.get_signed()) == (
            m.get_srcSystem(), m.get_srcComponent(), m.get_seq(), m.get_signed())
        assert bytes(f.get_msgbuf()) == bytes(m.get_msgbuf())
        e, g = estimate_from_msg(m), estimate_from_msg(f, decoded=True)
        assert (e.uav, e.t_s, e.stage, e.information) == (g.uav, g.t_s, g.stage, g.information)
        assert np.array_equal(e.x, g.x) and np.array_equal(e.P, g.P)


@pytest.mark.parametrize("n", [2, 4])
def test_contribution_goes_on_the_wire_in_information_form(n):
    from fleettrack.core import fusion
    from fleettrack.core.types import Contribution

    rng = np.random.default_rng(n)
    A = rng.standard_normal((n, n))
    v, V = rng.standard_normal(n), A @ A.T + np.eye(n)
    c = Contribution(3, 7.5, 2, n, fusion.pack_information(v, V))
    a, b = Codec(3, 191), Codec(3, 191)
    raw = a.encode_estimate(c, int(EstimateFlags.LOC_ACTIVE))
    assert raw == b.encode(estimate_to_msg(c, int(EstimateFlags.LOC_ACTIVE)))
    for rx in (Codec(4, 191), Codec(4, 191, light_estimates=True)):
        (msg,) = rx.decode(raw)
        assert msg.flags & EstimateFlags.INFORMATION_FORM
        back = message_from_msg(msg, decoded=True)
        assert isinstance(back, Contribution) and back.values == c.values
        assert (back.uav, back.t_s, back.stage, back.dim) == (3, 7.5, 2, n)
    # finals, and rounds in covariance form (CI, older peers), stay estimates
    final = Estimate(3, 7.5, FINAL_STAGE, v, V)
    (msg,) = Codec(4, 191).decode(a.encode_estimate(final))
    back = message_from_msg(msg)
    assert isinstance(back, Estimate) and np.array_equal(back.P, V) and not back.information


def _tick_frames(key: bytes | None) -> list[bytes]:
    """A lockstep tick's messages: an observation and a LOCAL_POSITION_NED, some bad."""
    home = Home(47.0, 8.0, 400.0)
    sensor, ap = Codec(2, 100, signing_key=key), Codec(2, 1, signing_key=key)
    out = []
    for k in range(3):
        lat, lon, alt = home.from_enu(10.0 * k, -3.5 * k, 0.0)
        out.append(sensor.encode(follow_target_msg(0.1 * k, lat, lon, alt, (0.25, 0.5),
                                                   vel_ned_mps=(1.0, -2.0, 0.0)), now_s=1.8e9))
        out.append(ap.encode(dialect.MAVLink_local_position_ned_message(
            100 * k, 1.5 * k, -2.25, -30.0, 0.5, 0.25, 0.0), now_s=1.8e9))
    bad_crc = bytearray(out[1])
    bad_crc[12] ^= 0x55
    bad_sig = bytearray(out[3])
    bad_sig[-1] ^= 0x01
    return [*out, bytes(bad_crc), bytes(bad_sig), _follow_target(900_000_001, 0)]


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_light_frames_are_the_messages_fields(signed: bool) -> None:
    """`light_ids`: FOLLOW_TARGET and LOCAL_POSITION_NED as `LightFrame`s with pymavlink's
    values; a bad CRC, a bad signature or a bad value is refused and counted the same."""
    from fleettrack.mavlink.codec import TICK_MESSAGES

    key = bytes(range(32)) if signed else None
    frames = _tick_frames(key)
    for batched in (True, False):  # one datagram, and one frame a datagram
        full = Codec(2, 191, signing_key=key)
        light = Codec(2, 191, signing_key=key, light_ids=TICK_MESSAGES)
        for data in [b"".join(frames)] if batched else frames:
            a, b = full.decode(data, now_s=1.8e9), light.decode(data, now_s=1.8e9)
            assert full.counters == light.counters
            assert [m.get_type() for m in a] == [m.get_type() for m in b]
            for m, f in zip(a, b, strict=True):
                _same_light_frame(m, f)
        c = light.counters  # the bad ones were there, and refused (as by `full`: above)
        assert c.decoded == 6 and c.bad_crc >= 1
        assert (c.bad_value, c.unsigned, c.bad_signature) == ((0, 1, 1) if signed else (1, 0, 0))


def _same_light_frame(m, f) -> None:
    from fleettrack.mavlink.codec import LightFrame

    assert isinstance(f, LightFrame) and f.get_msgId() == m.get_msgId()
    for name in m.get_fieldnames():
        want = getattr(m, name)
        assert getattr(f, name) == (tuple(want) if isinstance(want, list) else want)
    assert (f.get_srcSystem(), f.get_srcComponent(), f.get_seq(), f.get_signed()) == (
        m.get_srcSystem(), m.get_srcComponent(), m.get_seq(), m.get_signed())
    assert bytes(f.get_msgbuf()) == bytes(m.get_msgbuf())
    if m.get_type() == "FOLLOW_TARGET":
        home = Home(47.0, 8.0, 400.0)
        assert observation_from_follow_target(f, home) == observation_from_follow_target(m, home)


def test_a_light_frame_is_asked_only_of_a_message_that_has_one() -> None:
    """`light_ids` names messages with a generated light class: any other id is refused in
    one line that says where to add it, before the codec exists."""
    from fleettrack.mavlink.codec import TICK_MESSAGES, light_decoder

    assert all(light_decoder(i) is not None for i in TICK_MESSAGES)
    with pytest.raises(ValueError, match="LIGHT_MESSAGES"):
        Codec(2, 191, light_ids=frozenset({dialect.MAVLINK_MSG_ID_HEARTBEAT}))
