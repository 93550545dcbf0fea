"""Memory per record of the tools that read captures: within 10 x the record's size.

The tools stream a capture rather than keep every record as an object (bench:
benchmarks/bench_tlog_memory.py); these tests bound each path's tracemalloc peak per
record generously, and hold the streaming `tlog info` equal to a fold over records
(its oracle).
"""

from __future__ import annotations

import argparse
import json
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from fleettrack.core.types import FINAL_STAGE, Estimate
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import framing, ids
from fleettrack.mavlink.generated import fleettrack as dialect
from fleettrack.mavlink.geo import Home
from fleettrack.scenario import load_scenario
from fleettrack.tlog.reader import TlogCounters, iter_tlog, read_tlog

pytestmark = pytest.mark.heavy  # each test reads a whole capture, traced by tracemalloc

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
SMALL = DATA / "ardusub_small.tlog"
BUG = DATA / "ardusub_pymavlink_bug_2023-04-18_11-03-34.tlog"
needs_data = pytest.mark.skipif(not SMALL.is_file(), reason=f"{SMALL} not found")
GOAL = 10.0  # x the record's size, per record


def _peak(fn) -> int:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def _mutated(path: Path, out: Path) -> Path:
    """The capture with garbage between records, wild stamps and a cut last record."""
    data = bytearray(path.read_bytes())
    scan = framing.scan_tlog(bytes(data))
    for k, (start, *_rest) in enumerate(scan.records[100:3000:97]):
        data[start - 8] ^= 0x40 if k % 2 else 0x01  # a flipped bit in the stamp
    at = scan.records[5000][0] - 8
    data[at:at] = b"\x00garbage\xfd\x09"
    out.write_bytes(bytes(data[:-7]))
    return out


@needs_data
@pytest.mark.parametrize("which", ["small", "bug", "mutated"])
def test_streamed_tlog_info_equals_the_fold_over_records(which: str, tmp_path: Path) -> None:
    from tools.tlog_info import summarize, summarize_stream

    path = {"small": SMALL, "bug": BUG}.get(which) or _mutated(SMALL, tmp_path / "m.tlog")
    capture = read_tlog(path)
    size = path.stat().st_size
    want = summarize(capture.records, capture.counters, file=str(path), size_bytes=size)
    counters = TlogCounters()
    got = summarize_stream(iter_tlog(path, counters=counters), counters, file=str(path),
                           size_bytes=size)
    assert got == want
    assert want.message_types and want.position_streams
    if which == "mutated":
        assert want.time["implausible"] > 0 and want.counters["skipped_bytes"] > 0


@needs_data
def test_tlog_info_keeps_under_ten_times_the_record_size(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    """The old `tlog info` kept 1.26 KB a 42-byte record (30 x); now a few columns."""
    from tools import tlog_info

    path = SMALL
    warm = tmp_path / "warm.tlog"
    warm.write_bytes(SMALL.read_bytes()[:100_000])
    parser = argparse.ArgumentParser()
    tlog_info.add_arguments(parser)
    assert tlog_info.run(parser.parse_args(["info", str(warm), "--json"])) == 0  # warm-up
    capsys.readouterr()
    codes = []
    peak = _peak(lambda: codes.append(
        tlog_info.run(parser.parse_args(["info", str(path), "--json"]))))
    info = json.loads(capsys.readouterr().out)
    records = info["counters"]["records"]
    assert codes == [0] and records == 35_916
    per_record, record_size = peak / records, path.stat().st_size / records
    print(f"tlog info: {per_record:.0f} B a {record_size:.0f}-byte record")
    assert per_record <= GOAL * record_size, (per_record, record_size)


def _run_tlog(tmp_path: Path, steps: int) -> Path:
    """A recorder's run tlog: header, then per step the truth and, per follower, its four
    FLEET_ESTIMATEs (consensus stages and final), observation and autopilot position."""
    from sim.records import header_msgs

    text = (REPO / "scenarios" / "nominal.toml").read_text().replace("uavs = 8", "uavs = 4")
    scenario_path = tmp_path / "four.toml"
    scenario_path.write_text(text)
    sc = load_scenario(scenario_path)
    home = Home(sc.home.lat_deg, sc.home.lon_deg, sc.home.alt_m)
    ground = mc.Codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT)
    companions = {u: mc.Codec(u, ids.COMPANION_COMPONENT) for u in range(1, 5)}
    autopilots = {u: mc.Codec(u, ids.AUTOPILOT_COMPONENT) for u in range(1, 5)}
    out = bytearray()
    t_us = 1_700_000_000_000_000

    def put(codec: mc.Codec, msg) -> None:
        nonlocal t_us
        t_us += 1000
        out.extend(t_us.to_bytes(8, "big") + codec.encode(msg))

    for m in header_msgs({"scenario": "four", "scenario_toml": text, "seed": 1}):
        put(ground, m)
    P = np.eye(4)
    for k in range(steps):
        t = (k + 1) * sc.dt_s
        x = np.array([8.0 * t, 6.0 * t, 8.0, 6.0])
        put(ground, mc.truth_msg(t, x, home))
        for uav in range(1, 5):
            for stage in (0, 1, 2, FINAL_STAGE):
                put(companions[uav], mc.estimate_to_msg(Estimate(uav, t, stage, x + 0.1, P)))
            put(autopilots[uav], dialect.MAVLink_local_position_ned_message(
                int(round(t * 1000)), 6.0 * t + uav, 8.0 * t, -20.0, 8.0, 6.0, 0.0))
    path = tmp_path / "run.tlog"
    path.write_bytes(bytes(out))
    return path


def test_scoring_keeps_under_ten_times_the_record_size(tmp_path: Path) -> None:
    """`load_run` held every frame's offsets and every wanted message's fields before it
    folded them (1.5 KB a 100-byte record); now it folds them as they are read."""
    from fleettrack.evaluation.runlog import load_run
    from fleettrack.tlog.runs import check_one_run

    warm = tmp_path / "warm"
    warm.mkdir()
    load_run(_run_tlog(warm, 5))  # what is paid once: lazy imports, readers
    path = _run_tlog(tmp_path, 600)
    records = len(framing.scan_tlog(path.read_bytes()).records)
    record_size = path.stat().st_size / records
    runs = []
    peak = _peak(lambda: (check_one_run(path), runs.append(load_run(path))))
    assert runs[0].est_x.shape[:2] == (600, 4) and not np.isnan(runs[0].est_x[:, :, 0]).any()
    assert peak / records <= GOAL * record_size, (peak / records, record_size)


def test_tlog_split_keeps_under_ten_times_the_record_size(tmp_path: Path) -> None:
    """`tlog split` read the whole capture into records (decoded messages and all) before
    writing its parts; now it streams it twice: where the runs start, then the copy."""
    from fleettrack.tlog.runs import split_runs

    one = _run_tlog(tmp_path, 300).read_bytes()
    both = tmp_path / "both.tlog"
    both.write_bytes(one + one)
    warm = tmp_path / "warm"
    warm.mkdir()
    small = _run_tlog(warm, 5).read_bytes()
    (warm / "both.tlog").write_bytes(small + small)
    split_runs(warm / "both.tlog", warm)  # what is paid once: lazy imports, readers
    records = 2 * len(framing.scan_tlog(one).records)
    files: list[Path] = []
    peak = _peak(lambda: files.extend(split_runs(both, tmp_path / "parts")))
    assert [f.read_bytes() for f in files] == [one, one]
    assert peak / records <= GOAL * len(both.read_bytes()) / records, peak / records


@needs_data
def test_replays_streamed_selection_equals_the_old_read(tmp_path: Path) -> None:
    """The replay's two-pass read picks the records, at the times, of the old whole read
    (check_times, repair_times, select_records), and keeps within 10 x a record."""
    from fleettrack.tlog.reader import load_dialect
    from fleettrack.tlog.times import check_times
    from tools import replay

    path = _mutated(SMALL, tmp_path / "m.tlog")
    dialect = load_dialect(None)
    filters = {"sysids": frozenset({1}), "types": None, "start_s": 2.0, "duration_s": 200.0}
    capture = read_tlog(path)
    times = check_times(capture.records)
    want = replay.select_records(replay.repair_times(capture.records, times.plausible_t_us),
                                 **filters)
    head = tmp_path / "head.tlog"  # the same damage, in its first 400 kB, and cut short
    head.write_bytes(path.read_bytes()[:400_000])
    replay.read_selection(head, dialect, **filters)  # warm-up: lazy imports, readers
    got: list[replay.Selection] = []
    peak = _peak(lambda: got.append(replay.read_selection(path, dialect, **filters)))
    sel = got[0]
    assert sel.times == times and sel.counters == capture.counters
    assert [(r.t_us, r.raw) for r in sel.records] == [(r.t_us, r.raw) for r in want]
    assert sel.names == [r.msg_type for r in want] and len(want) > 10_000
    assert replay.plan_schedule(sel.records, 3.0) == replay.plan_schedule(want, 3.0)
    records = capture.counters.records
    assert peak / records <= GOAL * path.stat().st_size / records, peak / records
