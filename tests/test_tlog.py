"""The tlog layer against real captures (oracle: an independent framing walk and pymavlink's
own mavlogdump) and against synthetic files built with the writer (garbage, cut tails,
MAVLink 1 + 2, signed packets, bad CRCs), plus property tests: write-then-read round-trips,
and no mutation of a file makes the reader crash, lose track of a byte, or invent a message.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as apm
from pymavlink.dialects.v20 import common

from fleettrack.tlog import (
    BAD_CRC,
    UNKNOWN_MSGID,
    TlogCounters,
    TlogParser,
    TlogRecord,
    TlogWriter,
    is_zero_fix,
    iter_tlog,
    read_tlog,
)

REPO = Path(__file__).resolve().parents[1]
DATA_DIR = Path(__file__).resolve().parents[2] / "shared" / "data"
SMALL = DATA_DIR / "ardusub_small.tlog"
BUG = DATA_DIR / "ardusub_pymavlink_bug_2023-04-18_11-03-34.tlog"

# what /work/shared/data/README.md says is inside
EXPECTED = {
    SMALL.name: {"records": 35_916, "bad_crc": 4},
    BUG.name: {"records": 52_103, "bad_crc": 1_967},
}

needs_data = pytest.mark.skipif(
    not (SMALL.is_file() and BUG.is_file()),
    reason=f"real captures not found in {DATA_DIR} (they live beside the repo, in "
    "../shared/data; see that folder's README.md)",
)


# -- helpers ---------------------------------------------------------------------------


def independent_record_count(data: bytes) -> int:
    """The oracle: walk the file by its own header lengths, nothing else."""
    pos = count = 0
    while pos + 8 < len(data):
        magic = data[pos + 8]
        length = data[pos + 9]
        if magic == 0xFD:
            plen = 12 + length + (13 if data[pos + 10] & 1 else 0)
        elif magic == 0xFE:
            plen = 8 + length
        else:
            raise AssertionError(f"real capture does not frame at offset {pos}")
        pos += 8 + plen
        count += 1
    assert pos == len(data), "real capture ends inside a record"
    return count


def make_mav(sysid: int = 1, compid: int = 1, *, key: bytes | None = None) -> Any:
    mav = apm.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.link_id = 3
        mav.signing.timestamp = 1_000_000
        mav.signing.sign_outgoing = True
    return mav


def sample_messages() -> list[Any]:
    return [
        apm.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
        apm.MAVLink_attitude_message(1234, 0.1, -0.2, 3.0, 0.01, 0.02, 0.03),
        apm.MAVLink_global_position_int_message(5000, 473_977_420, 85_455_940, 500_000, 20_000,
                                                10, -5, 0, 9000),
        apm.MAVLink_global_position_int_message(5100, 0, 0, 0, 0, 0, 0, 0, 0),  # zero fix
        apm.MAVLink_statustext_message(6, b"hello tlog"),
        apm.MAVLink_ahrs2_message(0.1, 0.2, 0.3, 4.0, 0, 0),  # ardupilotmega only
    ]


def pack(msg: Any, mav: Any, *, v1: bool = False) -> bytes:
    raw = bytes(msg.pack(mav, force_mavlink1=v1))
    mav.seq = (mav.seq + 1) % 256
    return raw


def write_file(path: Path, records: list[tuple[int, bytes]]) -> None:
    with TlogWriter(path, flush_interval_s=0.5) as writer:
        for t_us, raw in records:
            writer.write(t_us, raw)


def accounted_bytes(records: list[TlogRecord], counters: TlogCounters) -> int:
    return sum(8 + len(r.raw) for r in records) + counters.skipped_bytes + counters.tail_bytes


def read_bytes(data: bytes, **kw: Any) -> tuple[list[TlogRecord], TlogCounters]:
    counters = TlogCounters()
    return list(iter_tlog(data, counters=counters, **kw)), counters


def parse_in_chunks(data: bytes, sizes: list[int], **kw: Any
                    ) -> tuple[list[TlogRecord], TlogCounters]:
    parser = TlogParser(**kw)
    out: list[TlogRecord] = []
    pos = i = 0
    while pos < len(data):
        size = sizes[i % len(sizes)]
        out += parser.feed(data[pos : pos + size])
        pos += size
        i += 1
    out += parser.close()
    return out, parser.counters


def same_records(a: list[TlogRecord], b: list[TlogRecord]) -> bool:
    return [(r.t_us, r.raw, r.error, r.signed) for r in a] == [
        (r.t_us, r.raw, r.error, r.signed) for r in b
    ]


# -- real captures ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def captures() -> dict[str, Any]:
    return {p.name: read_tlog(p) for p in (SMALL, BUG)}


@pytest.fixture(scope="module")
def mavlogdump_output() -> dict[str, list[dict[str, Any]]]:
    """pymavlink's own reading of each capture (run concurrently: ~3 s each)."""
    env = {k: v for k, v in os.environ.items() if k != "MAV_IGNORE_CRC"}
    procs = {
        p.name: subprocess.Popen(
            [sys.executable, "-m", "pymavlink.tools.mavlogdump", "--format", "json",
             "--robust", "--show-source", str(p)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
        )
        for p in (SMALL, BUG)
    }
    out: dict[str, list[dict[str, Any]]] = {}
    for name, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 0, stderr.decode(errors="replace")
        out[name] = [json.loads(line) for line in stdout.splitlines() if line.strip()]
    return out


@pytest.mark.heavy
@needs_data
@pytest.mark.parametrize("path", [SMALL, BUG], ids=lambda p: p.stem[:16])
def test_real_capture_frames_like_an_independent_walk(path: Path, captures: dict) -> None:
    counters = captures[path.name].counters
    assert counters.records == independent_record_count(path.read_bytes())
    assert counters.records == EXPECTED[path.name]["records"]
    assert counters.bad_crc == EXPECTED[path.name]["bad_crc"]
    assert counters.decoded == counters.records - counters.bad_crc
    assert counters.skipped_bytes == 0 and not counters.truncated_tail
    assert counters.unknown_msgid == 0
    assert counters.mavlink2 == counters.records and counters.signed == 0
    assert accounted_bytes(captures[path.name].records, counters) == path.stat().st_size


@needs_data
def test_real_bad_crcs_are_the_known_ones(captures: dict) -> None:
    small_bad = [r for r in captures[SMALL.name].records if r.error == BAD_CRC]
    assert sorted(r.msgid for r in small_bad) == [259, 260, 262, 269]
    assert {(r.sysid, r.compid) for r in small_bad} == {(1, 100)}
    assert all(r.msg is None for r in small_bad)
    bug_bad = Counter((r.msgid, r.compid) for r in captures[BUG.name].records
                      if r.error == BAD_CRC)
    assert bug_bad[(132, 194)] > 1_900  # DISTANCE_SENSOR from component 194, framing intact


@needs_data
@pytest.mark.slow  # runs mavlogdump.py on both captures (~8 s)
@pytest.mark.io
@pytest.mark.parametrize("path", [SMALL, BUG], ids=lambda p: p.stem[:16])
def test_valid_messages_match_mavlogdump(path: Path, captures: dict,
                                         mavlogdump_output: dict) -> None:
    dumped = mavlogdump_output[path.name]
    theirs = [d for d in dumped if d["meta"]["type"] != "BAD_DATA"]
    ours = [r for r in captures[path.name].records if r.ok]
    assert sum(d["meta"]["type"] == "BAD_DATA" for d in dumped) == EXPECTED[path.name]["bad_crc"]
    assert Counter(r.msg_type for r in ours) == Counter(d["meta"]["type"] for d in theirs)
    assert [(r.msg_type, r.sysid, r.compid) for r in ours] == [
        (d["meta"]["type"], d["meta"]["srcSystem"], d["meta"]["srcComponent"]) for d in theirs
    ]
    for r, d in zip(ours, theirs, strict=True):
        assert r.t_us / 1e6 == pytest.approx(d["meta"]["timestamp"], abs=2e-6)
    spot_types = {"GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "HEARTBEAT",
                  "GPS_RAW_INT", "SYS_STATUS", "VFR_HUD"}
    checked = 0
    for r, d in zip(ours, theirs, strict=True):
        if r.msg_type in spot_types:
            mine = r.msg.to_dict()
            del mine["mavpackettype"]
            assert json.loads(json.dumps(mine)) == d["data"], r.msg_type
            checked += 1
    assert checked > 1000


@needs_data
def test_zero_fixes_are_reported_not_dropped(captures: dict) -> None:
    gpi = [r for r in captures[BUG.name].records if r.msg_type == "GLOBAL_POSITION_INT"]
    assert len(gpi) == 938 and all(is_zero_fix(r.msg) for r in gpi)
    small_gpi = [r for r in captures[SMALL.name].records if r.msg_type == "GLOBAL_POSITION_INT"]
    assert len(small_gpi) == 792


@pytest.mark.slow  # the real capture in 64 chunks (~1.2 s)
@needs_data
def test_incremental_parser_agrees_with_whole_file_walk(captures: dict) -> None:
    data = SMALL.read_bytes()
    rng = random.Random(7)
    records, counters = parse_in_chunks(data, [rng.randint(1, 5000) for _ in range(64)])
    assert same_records(records, captures[SMALL.name].records)
    assert counters == captures[SMALL.name].counters
    prefix = data[:20_000]
    tiny, _ = parse_in_chunks(prefix, [1, 2, 3, 5, 7])
    whole, _ = read_bytes(prefix)
    assert same_records(tiny, whole)


def fast_walk(data: bytes) -> tuple[list[bytes], int]:
    """The fast walk's records (frame bytes) and cut tail, or FrameError."""
    from fleettrack.mavlink import framing

    tail = [0]
    raws = [data[s:e] for s, e, *_ in framing.iter_tlog_frames(data, tail)]
    return raws, tail[0]


@needs_data
def test_the_fast_walk_is_the_parsers_walk_on_real_captures(captures: dict) -> None:
    """Oracle for the fast path (`framing.iter_tlog_frames`, which `runlog.load_run` and
    `check_one_run` hop with): on clean framing it gives the parser's records, bad CRCs
    included, byte for byte."""
    for path in (SMALL, BUG):
        raws, tail = fast_walk(path.read_bytes())
        assert raws == [bytes(r.raw) for r in captures[path.name].records] and tail == 0


def test_the_fast_walk_is_the_parsers_walk_or_refuses(tmp_path: Path) -> None:
    """On MAVLink 1 + 2, signed packets and a cut last record, the fast walk gives the
    parser's records and tail; on garbage between records it refuses (FrameError), so its
    callers fall back on the parser, never read other records than it."""
    from fleettrack.mavlink.framing import FrameError

    key = bytes(range(32))
    raws = [pack(m, make_mav(3, 1, key=key if i % 3 == 0 else None), v1=(i % 4 == 1))
            for i, m in enumerate(sample_messages()[:5] * 4)]
    path = tmp_path / "mixed.tlog"
    write_file(path, [(1000 * (i + 1), raw) for i, raw in enumerate(raws)])
    data = path.read_bytes()
    for cut in (0, 1, 9, 15):
        whole = data[:len(data) - cut]
        records, counters = read_bytes(whole)
        assert fast_walk(whole) == ([bytes(r.raw) for r in records], counters.tail_bytes)
    with pytest.raises(FrameError):
        fast_walk(data[:40] + b"junk" + data[40:])


# -- synthetic files -------------------------------------------------------------------


def test_garbage_between_records_is_skipped_and_counted(tmp_path: Path) -> None:
    mav = make_mav()
    msgs = sample_messages()
    path = tmp_path / "garbage.tlog"
    garbage = [
        b"junk",
        b"\x00" * 8 + b"\xfd\x40\x00 not a packet, though it starts like one",
        b"\xfe\xfe\xfd\xfd\x01\x02",
        bytes(random.Random(3).randbytes(300)),
    ]
    expected_raws = []
    for i, g in enumerate(garbage):
        with TlogWriter(path) as w:
            for j, m in enumerate(msgs):
                raw = pack(m, mav)
                w.write(1_700_000_000_000_000 + 1000 * (10 * i + j), raw)
                expected_raws.append(raw)
        with path.open("ab") as fh:
            fh.write(g)
    records, counters = read_bytes(path.read_bytes())
    assert [r.raw for r in records] == expected_raws
    assert all(r.ok for r in records)
    assert counters.skipped_bytes + counters.tail_bytes == sum(map(len, garbage))
    assert counters.resyncs >= 3
    assert counters.records == counters.decoded == len(expected_raws)


@pytest.mark.parametrize("cut", [1, 2, 5, 10, 20, 30, 37, 40])
def test_truncated_tail_is_reported(tmp_path: Path, cut: int) -> None:
    mav = make_mav()
    raws = [pack(m, mav) for m in sample_messages()[:3]]
    path = tmp_path / "cut.tlog"
    write_file(path, [(1_000_000 * (i + 1), raw) for i, raw in enumerate(raws)])
    data = path.read_bytes()
    last_len = 8 + len(raws[-1])
    assert cut < last_len
    records, counters = read_bytes(data[:-cut])
    assert [r.raw for r in records] == raws[:-1]
    assert counters.truncated_tail and counters.tail_bytes == last_len - cut
    assert counters.skipped_bytes == 0
    streamed, scount = parse_in_chunks(data[:-cut], [3])
    assert same_records(streamed, records) and scount == counters


def test_mavlink1_and_2_mixed(tmp_path: Path) -> None:
    mav = make_mav(7, 42)
    msgs = sample_messages()[:5]  # all have ids < 256: MAVLink 1 can carry them
    raws = [pack(m, mav, v1=(i % 2 == 0)) for i, m in enumerate(msgs * 3)]
    path = tmp_path / "mixed.tlog"
    write_file(path, [(10 * i, raw) for i, raw in enumerate(raws)])
    cap = read_tlog(path)
    assert [r.raw for r in cap.records] == raws
    assert [r.mavlink_version for r in cap.records] == [1 if i % 2 == 0 else 2
                                                        for i in range(len(raws))]
    assert (cap.counters.mavlink1, cap.counters.mavlink2) == (8, 7)
    assert [r.msg_type for r in cap.records] == [m.get_type() for m in msgs * 3]
    assert {(r.sysid, r.compid) for r in cap.records} == {(7, 42)}


def test_signed_packets_are_parsed_and_flagged(tmp_path: Path) -> None:
    signer = make_mav(2, 191, key=b"\x42" * 32)
    plain = make_mav(3, 1)
    msgs = sample_messages()
    raws = []
    for i, m in enumerate(msgs):
        raws.append(pack(m, signer if i % 2 else plain))
    path = tmp_path / "signed.tlog"
    write_file(path, [(1000 * i, raw) for i, raw in enumerate(raws)])
    cap = read_tlog(path)
    assert [r.raw for r in cap.records] == raws
    assert [r.signed for r in cap.records] == [bool(i % 2) for i in range(len(msgs))]
    assert all(r.ok for r in cap.records)
    for r, m in zip(cap.records, msgs, strict=True):
        assert r.msg.get_type() == m.get_type()
        if r.signed:
            assert r.raw[2] & 0x01 and len(r.raw) == 12 + r.raw[1] + 13
    assert cap.counters.signed == len(msgs) // 2


def test_bad_crc_keeps_framing_and_yields_no_message(tmp_path: Path) -> None:
    mav = make_mav()
    raws = [pack(m, mav) for m in sample_messages()]
    broken = bytearray(raws[2])
    broken[12] ^= 0xFF  # a payload byte: the frame is intact, the CRC is not
    raws[2] = bytes(broken)
    path = tmp_path / "crc.tlog"
    write_file(path, [(1000 * i, raw) for i, raw in enumerate(raws)])
    cap = read_tlog(path)
    assert [r.raw for r in cap.records] == raws
    assert [r.error for r in cap.records] == [None, None, BAD_CRC, None, None, None]
    assert cap.records[2].msg is None and cap.records[2].msgid == 33
    assert (cap.counters.bad_crc, cap.counters.decoded) == (1, 5)


def test_dialect_is_the_callers_choice(tmp_path: Path) -> None:
    mav = make_mav()
    ahrs2 = pack(sample_messages()[-1], mav)
    hb = pack(sample_messages()[0], mav)
    path = tmp_path / "dialect.tlog"
    write_file(path, [(1, hb), (2, ahrs2), (3, hb)])
    with_common = read_tlog(path, dialect=common)
    assert [r.error for r in with_common.records] == [None, UNKNOWN_MSGID, None]
    assert with_common.counters.unknown_msgid == 1
    with_apm = read_tlog(path, dialect="pymavlink.dialects.v20.ardupilotmega")
    assert [r.msg_type for r in with_apm.records] == ["HEARTBEAT", "AHRS2", "HEARTBEAT"]
    with pytest.raises(TypeError, match="not a pymavlink-generated"):
        read_tlog(path, dialect=json)


def test_empty_and_tiny_inputs(tmp_path: Path) -> None:
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    assert read_tlog(empty).records == []
    for data in (b"", b"\x00", b"\x00" * 7, b"\x00" * 8 + b"\xfd"):
        records, counters = read_bytes(data)
        assert records == [] and accounted_bytes(records, counters) == len(data)


# -- writer ----------------------------------------------------------------------------


def test_writer_flushes_on_interval_and_close(tmp_path: Path) -> None:
    now = [0.0]
    path = tmp_path / "flush.tlog"
    raw = pack(sample_messages()[0], make_mav())
    w = TlogWriter(path, flush_interval_s=1.0, clock=lambda: now[0])
    w.write(1, raw)
    w.write(2, raw)
    assert path.stat().st_size == 0  # within the interval: still pending
    now[0] = 1.5
    w.write(3, raw)
    assert path.stat().st_size == 3 * (8 + len(raw))
    w.write(4, raw)
    w.close()
    w.close()  # idempotent
    assert [r.t_us for r in read_tlog(path).records] == [1, 2, 3, 4]
    with pytest.raises(ValueError, match="closed"):
        w.write(5, raw)


def test_writer_rejects_what_is_not_one_packet(tmp_path: Path) -> None:
    raw = pack(sample_messages()[0], make_mav())
    with TlogWriter(tmp_path / "bad.tlog") as w:
        with pytest.raises(ValueError, match="expected 0xFD or 0xFE"):
            w.write(1, b"\x00" + raw[1:])
        with pytest.raises(ValueError, match="one whole packet"):
            w.write(1, raw + raw)
        with pytest.raises(ValueError, match="t_us"):
            w.write(-1, raw)
        attitude = sample_messages()[1]
        with pytest.raises(ValueError, match="too short"):
            w.write(1, bytes(attitude.get_msgbuf()))  # never packed: pymavlink's buffer is empty
        attitude.pack(make_mav())
        w.write(2, bytes(attitude.get_msgbuf()))
    assert [r.msg_type for r in read_tlog(tmp_path / "bad.tlog").records] == ["ATTITUDE"]


@pytest.mark.io
def test_writer_killed_mid_stream_leaves_whole_records(tmp_path: Path) -> None:
    """SIGKILL a process writing as fast as it can: the file holds whole records only."""
    path = tmp_path / "killed.tlog"
    child = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(REPO)!r})
        from pymavlink.dialects.v20 import ardupilotmega as apm
        from fleettrack.tlog import TlogWriter
        mav = apm.MAVLink(None, 1, 1)
        raw = bytes(apm.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(mav))
        with TlogWriter({str(path)!r}, flush_interval_s=0) as w:
            print("ready", flush=True)
            i = 0
            while True:
                w.write(i, raw)
                i += 1
    """)
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE)
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == b"ready"
    deadline = time.monotonic() + 10
    while path.stat().st_size < 20_000 and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    proc.stdout.close()
    cap = read_tlog(path)
    assert cap.counters.records > 100
    assert (cap.counters.skipped_bytes, cap.counters.truncated_tail) == (0, False)
    assert [r.t_us for r in cap.records] == list(range(cap.counters.records))


# -- properties ------------------------------------------------------------------------

int32 = st.integers(-(2**31), 2**31 - 1)
finite = st.floats(allow_nan=False, allow_infinity=False, width=32)
message_st = st.one_of(
    st.builds(apm.MAVLink_heartbeat_message, st.integers(0, 255), st.integers(0, 255),
              st.integers(0, 255), st.integers(0, 2**32 - 1), st.integers(0, 255),
              st.integers(0, 3)),
    st.builds(apm.MAVLink_attitude_message, st.integers(0, 2**32 - 1), finite, finite, finite,
              finite, finite, finite),
    st.builds(apm.MAVLink_global_position_int_message, st.integers(0, 2**32 - 1), int32, int32,
              int32, int32, st.integers(-(2**15), 2**15 - 1), st.integers(-(2**15), 2**15 - 1),
              st.integers(-(2**15), 2**15 - 1), st.integers(0, 2**16 - 1)),
    st.builds(apm.MAVLink_ahrs2_message, finite, finite, finite, finite, int32, int32),
)
packet_st = st.tuples(
    st.integers(0, 2**64 - 1),  # t_us
    message_st,
    st.integers(1, 255),  # sysid
    st.sampled_from(["v2", "v1", "signed"]),
)


def _build(packets: list[tuple[int, Any, int, str]]) -> list[tuple[int, bytes, Any]]:
    out = []
    for t_us, msg, sysid, kind in packets:
        v1 = kind == "v1" and msg.id < 256
        mav = make_mav(sysid, 1, key=b"\x07" * 32 if kind == "signed" else None)
        out.append((t_us, pack(msg, mav, v1=v1), msg))
    return out


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(packet_st, max_size=25))
def test_property_write_then_read_round_trips(packets: list) -> None:
    built = _build(packets)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rt.tlog"
        write_file(path, [(t, raw) for t, raw, _ in built])
        cap = read_tlog(path)
    assert [(r.t_us, r.raw) for r in cap.records] == [(t, raw) for t, raw, _ in built]
    assert all(r.ok for r in cap.records)
    for rec, (_, _, msg) in zip(cap.records, built, strict=True):
        assert rec.msg.get_type() == msg.get_type()
        assert rec.msg.to_dict() == msg.to_dict()
    assert cap.counters.skipped_bytes == 0 and not cap.counters.truncated_tail


_BASE = _build([(1_700_000_000_000_000 + 50_000 * i, m, 1 + i % 3, k) for i, (m, k) in
                enumerate([(m, k) for m in sample_messages() for k in ("v2", "v1", "signed")])])
_BASE_BYTES = b"".join(t.to_bytes(8, "big") + raw for t, raw, _ in _BASE)


def _crc_covered(raw: bytes) -> bytes:
    """The packet without its signature: the signature is outside the CRC and is not
    verified at this layer (there is no key here), so a flipped signature byte still reads."""
    return raw[:-13] if raw[0] == 0xFD and raw[2] & 1 else raw


_BASE_RAWS = {_crc_covered(raw) for _, raw, _ in _BASE}

mutation_st = st.lists(
    st.tuples(st.sampled_from(["flip", "insert", "delete", "truncate"]),
              st.integers(0, len(_BASE_BYTES) - 1), st.binary(min_size=1, max_size=20)),
    min_size=1, max_size=8,
)


def _crc_ok(raw: bytes) -> bool:
    """The frame's X.25 checksum, computed here, independently of the reader."""
    from pymavlink.generator.mavcrc import x25crc

    end = len(raw) - 13 if raw[0] == 0xFD and raw[2] & 1 else len(raw)
    crc = x25crc(raw[1:end - 2])
    crc.accumulate(bytes([apm.mavlink_map[_msgid(raw)].crc_extra]))
    return crc.crc == int.from_bytes(raw[end - 2:end], "little")


def _msgid(raw: bytes) -> int:
    return raw[5] if raw[0] == 0xFE else int.from_bytes(raw[7:10], "little")


# A payload changed, and its CRC happens to fit (1 in 65,536): what no reader can tell
# from what was written. Hypothesis found it once; it stays as a case.
@example([("delete", 0, b"\x00" * 4), ("delete", 0, b"\x00" * 4),
          ("insert", 131, b"\xd9\x032\xf3\x00")], 1)
@settings(max_examples=150, deadline=None)
@given(mutation_st, st.integers(1, 64))
def test_property_mutations_never_crash_lose_bytes_or_invent(mutations: list, chunk: int) -> None:
    data = bytearray(_BASE_BYTES)
    for op, at, blob in mutations:
        at = min(at, max(len(data) - 1, 0))
        if op == "flip" and data:
            data[at] ^= blob[0] or 0x55
        elif op == "insert":
            data[at:at] = blob
        elif op == "delete":
            del data[at : at + len(blob)]
        elif op == "truncate":
            del data[at:]
    records, counters = read_bytes(bytes(data))
    assert accounted_bytes(records, counters) == len(data)
    assert counters.records == len(records) == (counters.decoded + counters.bad_crc
                                                 + counters.unknown_msgid + counters.undecodable)
    # never a message that was not written, but where a damaged frame's CRC still fits
    assert all(_crc_covered(r.raw) in _BASE_RAWS or _crc_ok(r.raw) for r in records if r.ok)
    streamed, scounters = parse_in_chunks(bytes(data), [chunk])
    assert same_records(streamed, records) and scounters == counters
