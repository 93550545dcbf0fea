"""The fast framing gives pymavlink's bytes and pymavlink's messages, for every message."""

from __future__ import annotations

import random
import struct

import pytest

from fleettrack.mavlink import framing
from fleettrack.mavlink.codec import Codec, Packed, _NullFile
from fleettrack.mavlink.generated import fleettrack as dialect

INT_RANGES = {
    "int8_t": (-(1 << 7), (1 << 7) - 1), "uint8_t": (0, (1 << 8) - 1),
    "int16_t": (-(1 << 15), (1 << 15) - 1), "uint16_t": (0, (1 << 16) - 1),
    "int32_t": (-(1 << 31), (1 << 31) - 1), "uint32_t": (0, (1 << 32) - 1),
    "int64_t": (-(1 << 63), (1 << 63) - 1), "uint64_t": (0, (1 << 64) - 1),
}


def _value(rng: random.Random, ftype: str, zeros: bool) -> object:
    if zeros and rng.random() < 0.5:
        return 0.0 if ftype in ("float", "double") else 0
    if ftype == "float":
        return struct.unpack("<f", struct.pack("<f", rng.uniform(-1e6, 1e6)))[0]
    if ftype == "double":
        return rng.uniform(-1e12, 1e12)
    lo, hi = INT_RANGES[ftype]
    return rng.randint(lo, hi)


def random_message(cls: type, rng: random.Random, zeros: bool = False) -> object:
    """An instance with random field values (`zeros`: about half of them zero)."""
    args = []
    lengths = [cls.array_lengths[cls.ordered_fieldnames.index(n)] for n in cls.fieldnames]
    for ftype, alen in zip(cls.fieldtypes, lengths, strict=True):
        if alen > 1:
            args.append([_value(rng, ftype, zeros) for _ in range(alen)])
        else:
            args.append(_value(rng, ftype, zeros))
    return cls(*args)


def _fields(m: object) -> dict:
    return {name: getattr(m, name) for name in m.fieldnames}


LAYOUT_IDS = sorted(framing.LAYOUTS)


def test_every_message_without_a_string_has_a_layout():
    string_free = {i for i, c in dialect.mavlink_map.items() if "char" not in c.fieldtypes}
    assert set(framing.LAYOUTS) == string_free
    assert dialect.MAVLINK_MSG_ID_FLEET_ESTIMATE in framing.LAYOUTS
    assert dialect.MAVLINK_MSG_ID_STATUSTEXT not in framing.LAYOUTS


@pytest.mark.parametrize("zeros", [False, True], ids=["random", "trailing-zeros"])
def test_pack_and_unpack_equal_pymavlink_for_every_message(zeros):
    rng = random.Random(7)
    mav = dialect.MAVLink(_NullFile(), 42, 191)
    rx = dialect.MAVLink(_NullFile(), 1, 1)
    for msgid in LAYOUT_IDS:
        layout = framing.LAYOUTS[msgid]
        for seq in (0, 200):
            msg = random_message(layout.cls, rng, zeros)
            mav.seq = seq
            want = bytes(msg.pack(mav))
            got = framing.frame(layout, msg, seq, 42, 191)
            assert got == want, layout.cls.msgname
            theirs = rx.decode(bytearray(want))
            ours = layout.message(got, signed=False)
            assert type(ours) is type(theirs)
            assert _fields(ours) == _fields(theirs), layout.cls.msgname
            assert ours == theirs  # pymavlink's own comparison: type, crc, seq, ids, fields
            h1, h2 = ours.get_header(), theirs.get_header()
            assert vars(h1) == vars(h2)
            assert bytes(ours.get_msgbuf()) == want
            assert ours.get_type() == theirs.get_type()
            assert ours.get_fieldnames() == theirs.get_fieldnames()


def test_signed_frames_equal_pymavlink():
    rng = random.Random(3)
    key = bytes(range(32))
    mav = dialect.MAVLink(_NullFile(), 9, 100)
    mav.signing.secret_key = key
    mav.signing.link_id = 4
    mav.signing.sign_outgoing = True
    rx = dialect.MAVLink(_NullFile(), 1, 1)
    for msgid in LAYOUT_IDS[:40]:
        layout = framing.LAYOUTS[msgid]
        msg = random_message(layout.cls, rng)
        ts = mav.signing.timestamp = rng.randint(1, 1 << 40)
        want = bytes(msg.pack(mav))
        got = framing.frame(layout, msg, mav.seq, 9, 100, (key, 4, ts))
        assert got == want, layout.cls.msgname
        ours = layout.message(got, signed=True)
        assert ours.get_link_id() == 4
        assert _fields(ours) == _fields(rx.decode(bytearray(want))), layout.cls.msgname


def _random_args(cls: type, rng: random.Random, zeros: bool) -> list:
    lengths = [cls.array_lengths[cls.ordered_fieldnames.index(n)] for n in cls.fieldnames]
    return [[_value(rng, t, zeros) for _ in range(n)] if n > 1 else _value(rng, t, zeros)
            for t, n in zip(cls.fieldtypes, lengths, strict=True)]


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_packed_arguments_encode_to_pymavlinks_bytes(signed):
    """`Packed(cls, *args)` through `Codec.encode` gives the bytes pymavlink packs of
    `cls(*args)`, signed too, for every message without arrays; those with arrays refuse."""
    rng = random.Random(11)
    key = bytes(range(32)) if signed else None
    mav = dialect.MAVLink(_NullFile(), 9, 191)
    if key is not None:
        mav.signing.secret_key, mav.signing.link_id, mav.signing.sign_outgoing = key, 0, True
    ours = Codec(9, 191, signing_key=key)
    tried = 0
    for msgid in LAYOUT_IDS:
        layout = framing.LAYOUTS[msgid]
        for zeros in (False, True):
            args = _random_args(layout.cls, rng, zeros)
            packed = Packed(layout.cls, *args)
            if any(layout.cls.array_lengths):
                with pytest.raises(ValueError, match="array"):
                    ours.encode(packed)
                continue
            mav.seq = ours._tx.seq
            if key is not None:
                mav.signing.timestamp = ours.signing_timestamp
            want = bytes(layout.cls(*args).pack(mav))
            got = ours.encode(packed, now_s=1.8e9 if signed else None)
            if key is not None:  # the same timestamp: ours took it from now_s
                mav.signing.timestamp = int.from_bytes(got[-12:-6], "little")
                mav.seq = got[4]
                want = bytes(layout.cls(*args).pack(mav))
            assert got == want, layout.cls.msgname
            back = layout.message(got, signed=signed)
            assert _fields(back) == _fields(packed.message()), layout.cls.msgname
            tried += 1
    assert tried > 50
    sp = dialect.MAVLink_set_position_target_local_ned_message
    with pytest.raises(ValueError, match="cannot encode"):  # a value that misfits its field
        ours.encode(Packed(sp, 1, 300, *[0] * 14))
    with pytest.raises(ValueError, match="cannot encode"):  # too few arguments
        ours.encode(Packed(sp, 1, 2))


def test_bad_checksum_and_length_raise_frame_error():
    layout = framing.LAYOUTS[dialect.MAVLINK_MSG_ID_HEARTBEAT]
    msg = dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    raw = bytearray(framing.frame(layout, msg, 0, 1, 1))
    raw[-1] ^= 0xFF
    with pytest.raises(framing.FrameError, match="CRC"):
        layout.message(bytes(raw), signed=False)
    with pytest.raises(framing.FrameError, match="length"):
        layout.message(bytes(raw[:-1]), signed=False)


def test_codec_uses_the_fast_path_and_still_reads_strings_and_v1():
    tx, rx = Codec(5, 191), Codec(6, 191)
    est = dialect.MAVLink_fleet_estimate_message(123, 5, 1, 4, 0, [1.0, 2.0, 3.0, 4.0],
                                                 [float(i) for i in range(10)])
    text = dialect.MAVLink_statustext_message(4, b"hello", 0, 0)
    data = tx.encode(est) + tx.encode(text)
    v1 = dialect.MAVLink(_NullFile(), 7, 1)
    data += bytes(dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(v1, force_mavlink1=True))
    msgs = rx.decode(data)
    assert [m.get_type() for m in msgs] == ["FLEET_ESTIMATE", "STATUSTEXT", "HEARTBEAT"]
    assert msgs[0].x == [1.0, 2.0, 3.0, 4.0] and msgs[0].get_seq() == 0
    assert msgs[1].text == "hello" and msgs[1].get_seq() == 1
    assert msgs[2].get_srcSystem() == 7


# --------------------------------------------------------------------------- captures


def _capture(rng: random.Random, n: int = 300) -> tuple[bytes, list[object]]:
    """A recorder-style tlog (timestamp + frame, record after record) of random messages,
    MAVLink 2 signed and unsigned, and the messages in it."""
    v2 = dialect.MAVLink(_NullFile(), srcSystem=3, srcComponent=191)
    v2s = dialect.MAVLink(_NullFile(), srcSystem=4, srcComponent=1)
    v2s.signing.secret_key = bytes(range(32))
    v2s.signing.sign_outgoing = True
    v2s.signing.timestamp = 1
    classes = [dialect.mavlink_map[i] for i in (
        framing.MSG_FLEET_ESTIMATE, framing.MSG_FLEET_VERDICT, framing.MSG_FLEET_TRUTH,
        framing.MSG_STATUSTEXT, framing.MSG_FOLLOW_TARGET, framing.MSG_HEARTBEAT)]
    out = bytearray()
    msgs = []
    for k in range(n):
        cls = rng.choice(classes)
        mav = v2s if k % 5 == 0 else v2
        if cls.id == framing.MSG_STATUSTEXT:
            msg = dialect.MAVLink_statustext_message(6, f"chunk {k}".encode(), 4242, k % 200)
        else:
            msg = random_message(cls, rng, zeros=k % 3 == 0)
        raw = msg.pack(mav)
        out += struct.pack(">Q", 1_000_000 + k) + raw
        msgs.append(msg)
    return bytes(out), msgs


def test_scan_tlog_cuts_records_like_pymavlink() -> None:
    data, msgs = _capture(random.Random(7))
    scan = framing.scan_tlog(data)
    assert scan.tail_bytes == 0
    assert [r[2] for r in scan.records] == [m.get_msgId() for m in msgs]
    assert [(r[3], r[4]) for r in scan.records] == [
        (m.get_srcSystem(), m.get_srcComponent()) for m in msgs]
    for (start, end, *_), m in zip(scan.records, msgs, strict=True):
        assert data[start:end] == bytes(m.get_msgbuf())
    cut = framing.scan_tlog(data[:-5])
    assert len(cut.records) == len(msgs) - 1 and cut.tail_bytes > 5
    with pytest.raises(framing.FrameError, match="not clean"):
        framing.scan_tlog(data[:20] + b"\x00" * 30 + data[20:])


def test_field_reader_reads_what_pymavlink_decodes() -> None:
    data, msgs = _capture(random.Random(8))
    for (start, end, mid, *_), m in zip(framing.scan_tlog(data).records, msgs, strict=True):
        fields = framing.field_reader(mid).read(data[start:end])
        for name in m.fieldnames:
            want, got = getattr(m, name), getattr(fields, name)
            if isinstance(want, str):  # pymavlink decodes char[] fields; the reader keeps bytes
                got = got.split(b"\0", 1)[0].decode("ascii", "replace")
            if isinstance(want, list):
                want = tuple(want)
            if isinstance(want, float) and want != want:
                assert got != got
            else:
                assert got == want, (m.get_type(), name)
        bad = bytearray(data[start:end])
        signed = bad[0] == framing.MAGIC_V2 and bad[2] & framing.IFLAG_SIGNED
        bad[-1 - (framing.SIGNATURE_LEN if signed else 0)] ^= 0xFF  # the CRC's high byte
        with pytest.raises(framing.FrameError, match="CRC"):
            framing.field_reader(mid).read(bytes(bad))


def test_runlog_fast_walk_agrees_with_the_robust_reader(tmp_path) -> None:
    from fleettrack.evaluation import runlog

    data, _ = _capture(random.Random(9), 400)
    path = tmp_path / "run.tlog"
    path.write_bytes(data)
    fc, sc = runlog.TlogCounters(), runlog.TlogCounters()
    fast = list(runlog._fast_messages(path, fc))
    slow = list(runlog._robust_messages(path, sc))
    assert (fc.records, fc.decoded, fc.bad_crc) == (sc.records, len(slow), sc.bad_crc)
    assert len(fast) > 250
    assert [(m, s, c) for m, s, c, _ in fast] == [(m, s, c) for m, s, c, _ in slow]
    for (*_, f), (*_, m) in zip(fast, slow, strict=True):
        for name in m.fieldnames:
            want = getattr(m, name)
            if isinstance(want, list | float) and want == want:
                assert tuple(getattr(f, name)) == tuple(want) if isinstance(want, list) \
                    else getattr(f, name) == want
