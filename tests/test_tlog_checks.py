"""What the tlog layer says about a capture before anyone relies on it: implausible
timestamps (a flipped bit in the 8-byte stamp, which no CRC covers), jumps and steps
back, durations from plausible spans, files that are no tlog, tlogs of several runs;
and `up`'s refusal of bad input before any process starts."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from fleettrack.cli import main
from fleettrack.tlog import TlogRecord, read_tlog
from fleettrack.tlog.runs import MultiRunError, check_one_run, run_parts, split_runs, tlog_verdict
from fleettrack.tlog.times import check_times

REPO = Path(__file__).resolve().parents[1]
SMALL = REPO.parent / "shared" / "data" / "ardusub_small.tlog"
needs_data = pytest.mark.skipif(not SMALL.is_file(), reason=f"{SMALL} not found")


def _recs(times: list[int]) -> list[TlogRecord]:
    raw = bytes([0xFD, 1, 0, 0, 0, 1, 1, 0, 0, 0, 0, 0, 0])
    return [TlogRecord(t, raw, None, None, False) for t in times]


def test_an_isolated_wild_stamp_is_implausible_and_left_out_of_the_duration() -> None:
    times = [1_000_000_000_000 + k * 100_000 for k in range(50)]
    times[10] ^= 1 << 62  # ~146,000 years on
    times[30] -= 3_600_000_000  # an hour back
    tc = check_times(_recs(times))
    assert tc.implausible == (10, 30)
    assert tc.duration_s == pytest.approx(4.9)
    assert tc.jumps_forward == () and tc.jumps_back == ()
    assert tc.plausible_t_us[10] == pytest.approx(times[9], abs=200_000)


def test_jumps_split_spans_and_steps_back_are_counted() -> None:
    a = [1_000_000 + k * 100_000 for k in range(20)]
    b = [a[-1] + 3_600_000_000 + k * 100_000 for k in range(20)]  # a clock jump: 1 h on
    c = [b[-1] - 7_200_000_000 + k * 100_000 for k in range(20)]  # and 2 h back
    mixed = [*a, *b, *c]
    mixed[5], mixed[6] = mixed[6], mixed[5]  # one small step back
    tc = check_times(_recs(mixed))
    assert tc.implausible == ()
    assert [j.index for j in tc.jumps_forward] == [20]
    assert [j.index for j in tc.jumps_back] == [40]
    assert len(tc.spans_us) == 3
    assert tc.duration_s == pytest.approx(3 * 1.9)
    assert tc.steps_back == 2  # the swap and the 2 h jump
    d = tc.as_dict()
    assert d["jumps_forward"] == 1 and d["jumps_back"] == 1 and d["implausible"] == 0


def test_a_short_capture_has_no_verdict_on_its_stamps() -> None:
    assert check_times(_recs([1, 10**15])).implausible == ()
    assert check_times([]).duration_s == 0.0


def test_0xfe_bytes_and_random_bytes_are_not_a_tlog(tmp_path: Path) -> None:
    import random

    for data in (b"\xfe" * 1_000_000, random.Random(1).randbytes(200_000)):
        cap = read_tlog(data)
        verdict = tlog_verdict(cap.counters, len(data))
        assert verdict is not None and verdict.startswith("not a tlog: only 0.")
    assert tlog_verdict(read_tlog(b"").counters, 0) is None  # empty: a tlog of nothing


@pytest.mark.heavy
@needs_data
def test_a_real_capture_is_a_tlog_and_its_stamps_check() -> None:
    cap = read_tlog(SMALL)
    assert tlog_verdict(cap.counters, SMALL.stat().st_size) is None
    tc = check_times(cap.records)
    assert tc.implausible == () and tc.field_disagreements == 0
    assert tc.field_checked > 10_000
    assert tc.duration_s == pytest.approx(263.43, abs=0.01)


@needs_data
def test_tlog_info_reports_a_flipped_stamp_in_text_and_json(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = bytearray(SMALL.read_bytes()[:100_000])
    offsets = []
    pos = 0
    for rec in read_tlog(bytes(data)).records:
        offsets.append(pos)
        pos += 8 + len(rec.raw)
    data[offsets[200] + 1] ^= 0x10  # bit 52 of record 200's stamp: ~142 years on
    path = tmp_path / "flipped.tlog"
    path.write_bytes(data)
    assert main(["tlog", "info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "implausible timestamps" in text and "records 200" in text
    assert main(["tlog", "info", "--json", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["time"]["implausible_records"] == [200]
    assert info["duration_s"] < 20  # not 142 years
    assert info["not_a_tlog"] is None


def test_tlog_info_calls_a_file_of_0xfe_not_a_tlog(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "fe.tlog"
    path.write_bytes(b"\xfe" * 100_000)
    assert main(["tlog", "info", str(path)]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "not a tlog: only 0.0 %" in err[0]


def _run_tlog(t0_us: int, seed: int) -> bytes:
    """A minimal run tlog: the simulator's run header chunk 0, then a heartbeat."""
    from fleettrack.mavlink import codec as mc
    from fleettrack.mavlink import ids

    c = mc.Codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT)
    head = mc.dialect.MAVLink_statustext_message(6, json.dumps({"seed": seed}).encode()[:50],
                                                 ids.RUN_INFO_STATUSTEXT_ID, 0)
    hb = mc.dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    out = b""
    for k, m in enumerate((head, hb, hb)):
        out += (t0_us + k * 1000).to_bytes(8, "big") + c.encode(m)
    return out


def test_a_tlog_of_two_runs_is_refused_and_can_be_split(tmp_path: Path) -> None:
    one = _run_tlog(10**15, 1)
    two = one + _run_tlog(10**15 + 10**9, 2)
    path = tmp_path / "two.tlog"
    path.write_bytes(two)
    parts = run_parts(read_tlog(two, dialect="fleettrack.mavlink.generated.fleettrack").records)
    assert [(p.first, p.end) for p in parts] == [(0, 3), (3, 6)]
    with pytest.raises(MultiRunError, match=r"holds 2 runs .*records 0, 3.*tlog split"):
        check_one_run(path, command="score")
    # the slow path (garbage in front) says the same
    (tmp_path / "junk.tlog").write_bytes(b"junk" * 10 + two)
    with pytest.raises(MultiRunError, match="holds 2 runs"):
        check_one_run(tmp_path / "junk.tlog")
    files = split_runs(path, tmp_path / "parts")
    assert [f.read_bytes() for f in files] == [one, two[len(one):]]
    check_one_run(files[0])  # one run: no error
    for command in ("score", "report", "rerun"):
        assert main([command, str(path)]) == 2


BAD = [
    (["--duration", "nan"], "--duration must be a finite number > 0"),
    (["--duration", "-5"], "--duration must be a finite number > 0"),
    (["--duration", "0"], "--duration must be a finite number > 0"),
    (["--speed", "inf"], "--speed must be a finite number > 0"),
    (["--target-sysid", "300"], "--target-sysid must be a MAVLink system id"),
    (["--target-from", "/nonexistent.tlog"], "no such file"),
    (["--signing-key", "/nonexistent.key"], "--signing-key"),
]


@pytest.mark.io
@pytest.mark.parametrize("extra,message", BAD, ids=[" ".join(b[0]) for b in BAD])
def test_up_refuses_bad_input_before_any_process_starts(
        extra: list[str], message: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    started = time.monotonic()
    code = main(["up", "--scenario", str(REPO / "scenarios" / "nominal.toml"), "--out", str(out),
                 "--quiet", *extra])
    took = time.monotonic() - started
    assert code == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error:") and message in err[0], err
    assert not out.exists()  # no run directory: nothing started
    assert took < 30  # a refusal, not a flight (the 2 s figure is in bench_corpus)


@pytest.mark.slow  # reads the real capture in full (~0.9 s)
@pytest.mark.io
@needs_data
def test_up_refuses_a_capture_without_the_named_stream(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    fe = tmp_path / "fe.tlog"
    fe.write_bytes(b"\xfe" * 50_000)
    for extra, message in ((["--target-from", str(SMALL), "--target-sysid", "7"],
                            "no GLOBAL_POSITION_INT from system 7"),
                           (["--target-from", str(fe)], "not a tlog")):
        code = main(["up", "--scenario", str(REPO / "scenarios" / "nominal.toml"), "--out",
                     str(tmp_path / "run"), "--quiet", *extra])
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert code == 2 and len(err) == 1 and message in err[0], err
        assert not (tmp_path / "run").exists()


def test_a_frame_with_flags_mavlink_2_drops_does_not_break_the_one_run_check(
        tmp_path: Path) -> None:
    """A corpus capture (a payload flip) held a v2 frame with an unknown incompat flag: the
    walk steps over it by its length, and the quick look that samples the frames' CRCs
    must skip it, not fail on it."""
    from fleettrack.mavlink import codec as mc

    c = mc.Codec(250, 190)
    raws = [bytearray(c.encode(mc.dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))
            for _ in range(5)]
    raws[2][2] = 0x02  # an incompat flag MAVLink 2 says to drop
    path = tmp_path / "flags.tlog"
    path.write_bytes(b"".join((1_700_000_000_000_000 + i).to_bytes(8, "big") + bytes(r)
                              for i, r in enumerate(raws)))
    check_one_run(path, command="score")  # one run, no traceback
