"""Replay: the pure schedule, the timing loop on a fake clock, and the real thing over
loopback (bind 127.0.0.1:0, replay a slice of a real capture, compare what arrives).

Timing assertions are on medians with generous bounds: these tests run on loaded CI
machines, and the benchmark (benchmarks/bench_tlog.py) is where timing is measured.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from fleettrack.tlog import TlogRecord, read_tlog
from tools import replay

REPO = Path(__file__).resolve().parents[1]
DATA_DIR = Path(__file__).resolve().parents[2] / "shared" / "data"
SMALL = DATA_DIR / "ardusub_small.tlog"
needs_data = pytest.mark.skipif(
    not SMALL.is_file(),
    reason=f"real capture {SMALL.name} not found in {DATA_DIR} (../shared/data beside the repo)",
)
TYPES = ("ATTITUDE", "GLOBAL_POSITION_INT", "HEARTBEAT", "VFR_HUD")


def _rec(t_us: int, raw: bytes = b"\xfd", error: str | None = None) -> TlogRecord:
    return TlogRecord(t_us=t_us, raw=raw, msg=None, error=error, signed=False)


# -- pure pieces -----------------------------------------------------------------------


def test_parse_destination() -> None:
    assert replay.parse_destination("udp:127.0.0.1:14550") == replay.Destination("127.0.0.1",
                                                                                  14550)
    assert replay.parse_destination("udpout:localhost:1") == replay.Destination("localhost", 1)
    assert replay.parse_destination("udp:[::1]:14550") == replay.Destination("::1", 14550)
    assert str(replay.Destination("::1", 5)) == "udp:[::1]:5"
    for bad in ("127.0.0.1:14550", "tcp:host:1", "udp:host", "udp::1", "udp:h:x", "udp:h:0",
                "udp:h:70000", "udp:[::1]14550"):
        with pytest.raises(ValueError, match="--to must look like udp:HOST:PORT"):
            replay.parse_destination(bad)


def test_build_schedule_scales_and_never_goes_back() -> None:
    recs = [_rec(t, bytes([0xFD, i])) for i, t in enumerate([10_000_000, 10_500_000,
                                                             10_400_000, 12_000_000])]
    # clamp: the record stamped 0.1 s back goes at once; the next keeps its own time
    assert replay.build_schedule(recs, 1.0) == [(0.0, recs[0].raw), (0.5, recs[1].raw),
                                                (0.5, recs[2].raw), (2.0, recs[3].raw)]
    fast = replay.build_schedule(recs, 20.0)
    assert [round(o, 6) for o, _ in fast] == [0.0, 0.025, 0.025, 0.1]
    capped = replay.build_schedule(recs, 1.0, max_gap_s=0.2)
    assert [round(o, 6) for o, _ in capped] == [0.0, 0.2, 0.2, 0.4]
    plan = replay.plan_schedule(recs, 1.0)
    assert (plan.steps_back, plan.clamped, round(plan.clamped_s, 6)) == (1, 1, 0.1)
    assert replay.build_schedule([], 2.0) == []
    with pytest.raises(ValueError, match="speed"):
        replay.build_schedule(recs, 0)


def _v2(sysid: int, tag: int) -> bytes:
    return bytes([0xFD, 1, 0, 0, 0, sysid, 1, 0, 0, 0, tag, 0, 0])


def test_schedule_per_source_keeps_each_vehicles_time() -> None:
    """Two vehicles, the second written 0.5 s late: per source, each record goes at its own
    stamp (time order across the two); the schedule is as long as the capture, not longer."""
    recs = []
    for k in range(10):
        recs.append(_rec(1_000_000 + k * 100_000, _v2(1, k)))
        if k >= 5:
            recs.append(_rec(1_000_000 + (k - 5) * 100_000 + 50_000, _v2(2, k)))
    plan = replay.plan_schedule(recs, 2.0, backward=replay.PER_SOURCE)
    offsets = [o for o, _ in plan.entries]
    assert offsets == sorted(offsets)
    expected = sorted(recs, key=lambda r: r.t_us)
    assert [raw for _, raw in plan.entries] == [r.raw for r in expected]
    for (o, _), r in zip(plan.entries, expected, strict=True):
        assert o == pytest.approx((r.t_us - 1_000_000) / 1e6 / 2.0)
    assert plan.steps_back == 5 and plan.reordered == 5 and plan.clamped == 0
    clamp = replay.plan_schedule(recs, 2.0, backward=replay.CLAMP)
    assert [raw for _, raw in clamp.entries] == [r.raw for r in recs]
    assert clamp.duration_s == pytest.approx(0.45) == plan.duration_s
    assert clamp.clamped == 5


def test_implausible_stamp_is_retimed_and_gaps_are_capped() -> None:
    from fleettrack.tlog.times import check_times

    recs = [_rec(1_000_000 + k * 100_000, _v2(1, k)) for k in range(20)]
    recs[7] = _rec(recs[7].t_us ^ (1 << 60), recs[7].raw)  # a flipped bit: 36,000 years on
    times = check_times(recs)
    assert times.implausible == (7,)
    plan = replay.plan_schedule(replay.repair_times(recs, times.plausible_t_us), 1.0,
                                max_gap_s=replay.DEFAULT_MAX_GAP_S)
    assert plan.duration_s == pytest.approx(1.9) and plan.gaps_shortened == 0
    clean = [_rec(1_000_000 + k * 100_000, _v2(1, k)) for k in range(20)]
    jump = [*clean[:10], *(_rec(r.t_us + 3_600_000_000, r.raw) for r in clean[10:])]
    plan = replay.plan_schedule(jump, 1.0, max_gap_s=replay.DEFAULT_MAX_GAP_S)
    assert plan.gaps_shortened == 1 and plan.duration_s == pytest.approx(1.8 + 5.0)


def test_select_records_never_picks_invalid_packets() -> None:
    v2 = bytes([0xFD, 0, 0, 0, 0, 7, 1, 0, 0, 0])
    recs = [_rec(0, v2), _rec(1_000_000, v2, error="bad_crc"), _rec(2_000_000, v2),
            _rec(5_000_000, v2)]
    assert replay.select_records(recs) == [recs[0], recs[2], recs[3]]
    assert replay.select_records(recs, start_s=1.5, duration_s=2) == [recs[2]]
    assert replay.select_records(recs, sysids=frozenset({8})) == []
    assert replay.select_records(recs, sysids=frozenset({7})) == [recs[0], recs[2], recs[3]]


def test_send_schedule_on_a_fake_clock() -> None:
    now = [0.0]
    sent: list[tuple[float, bytes]] = []

    def sleep(dt: float) -> None:
        assert 0 < dt <= replay.STOP_POLL_S
        now[0] += dt

    def clock() -> float:
        now[0] += 1e-5  # time passes while spinning
        return now[0]

    schedule = [(0.0, b"a"), (0.3, b"b"), (0.30001, b"c"), (1.0, b"d")]
    result = replay.send_schedule(schedule, lambda raw: sent.append((now[0], raw)),
                                  clock=clock, sleep=sleep)
    assert [raw for _, raw in sent] == [b"a", b"b", b"c", b"d"]
    start = sent[0][0]
    for (t, _), (offset, _) in zip(sent, schedule, strict=True):
        assert abs(t - start - offset) < 1e-3
    assert result.sent == 4 and result.passes == 1 and not result.stopped
    assert result.timing is not None and result.timing.p99_ms is not None
    assert result.timing.p99_ms < 1.0


def test_send_schedule_loops_and_stops() -> None:
    now = [0.0]
    sent: list[bytes] = []

    def sleep(dt: float) -> None:
        now[0] += dt

    def clock() -> float:
        now[0] += 1e-5  # a fake clock must advance, or the final spin never ends
        return now[0]

    result = replay.send_schedule([(0.0, b"x"), (0.1, b"y")], sent.append, loop=True,
                                  should_stop=lambda: len(sent) >= 7, clock=clock, sleep=sleep)
    assert sent == [b"x", b"y"] * 3 + [b"x"]
    assert result.stopped and result.passes == 3


# -- over loopback ---------------------------------------------------------------------


class Receiver:
    """A UDP sink on 127.0.0.1:0 recording (perf_counter, datagram) in a thread."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.got: list[tuple[float, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="udp-receiver", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(2048)
            except TimeoutError:
                continue
            self.got.append((time.perf_counter(), data))

    def wait_for(self, n: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while len(self.got) < n and time.monotonic() < deadline:
            time.sleep(0.01)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()


@pytest.fixture
def receiver() -> Any:
    r = Receiver()
    yield r
    r.close()


@pytest.fixture(scope="module")
def small_capture() -> Any:
    return read_tlog(SMALL)


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    replay.add_arguments(parser)
    return parser.parse_args(list(argv))


@needs_data
@pytest.mark.slow  # real time: the capture's own pace at x1
@pytest.mark.io
@pytest.mark.parametrize("speed", [1.0, 20.0])
def test_replay_over_loopback_sends_the_filtered_records_on_time(
    speed: float, receiver: Receiver, small_capture: Any, tmp_path: Path
) -> None:
    duration_s = 3.0
    # the expectation, written independently of replay.select_records
    t0 = small_capture.records[0].t_us
    expected = [r for r in small_capture.records
                if r.ok and r.sysid == 1 and r.msg_type in TYPES
                and (r.t_us - t0) / 1e6 < duration_s]
    assert len(expected) > 50
    report_path = tmp_path / "replay.json"
    rc = replay.run(_args(str(SMALL), "--to", f"udp:127.0.0.1:{receiver.port}",
                          "--speed", str(speed), "--sysid", "1", "--types", ",".join(TYPES),
                          "--duration", str(duration_s), "--json", str(report_path),
                          "--quiet"))
    assert rc == 0
    receiver.wait_for(len(expected), timeout_s=5)
    assert [data for _, data in receiver.got] == [r.raw for r in expected]

    # inter-arrival timing against the recorded timing / speed
    arrival0 = receiver.got[0][0]
    errors_s = [
        (t - arrival0) - (rec.t_us - expected[0].t_us) / 1e6 / speed
        for (t, _), rec in zip(receiver.got, expected, strict=True)
    ]
    assert abs(statistics.median(errors_s)) < 0.02
    assert (receiver.got[-1][0] - arrival0) == pytest.approx(
        (expected[-1].t_us - expected[0].t_us) / 1e6 / speed, abs=0.25)

    report = json.loads(report_path.read_text())
    assert report["sent"] == report["selected"] == len(expected)
    assert not report["stopped"] and report["send_errors"] == 0
    assert report["timing"]["count"] == len(expected)
    assert report["timing"]["median_ms"] < 5.0


@needs_data
@pytest.mark.slow  # replays the real capture in full (~1.5 s)
@pytest.mark.io
def test_replay_to_two_destinations(small_capture: Any) -> None:
    a, b = Receiver(), Receiver()
    try:
        rc = replay.run(_args(str(SMALL), "--to", f"udp:127.0.0.1:{a.port}",
                              "--to", f"udp:127.0.0.1:{b.port}", "--types", "HEARTBEAT",
                              "--duration", "5", "--speed", "50", "--quiet"))
        assert rc == 0
        t0 = small_capture.records[0].t_us
        expected = [r.raw for r in small_capture.records
                    if r.msg_type == "HEARTBEAT" and r.t_us - t0 < 5_000_000]
        a.wait_for(len(expected), 5)
        b.wait_for(len(expected), 5)
        assert [d for _, d in a.got] == expected == [d for _, d in b.got]
    finally:
        a.close()
        b.close()


@needs_data
def test_bad_arguments_say_what_to_fix(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        _args(str(SMALL), "--to", "127.0.0.1:14550")
    assert "--to must look like udp:HOST:PORT" in capsys.readouterr().err
    assert replay.run(_args(str(SMALL), "--to", "udp:127.0.0.1:9", "--types", "NOPE")) == 2
    assert "unknown message type(s) NOPE" in capsys.readouterr().err
    assert replay.run(_args(str(SMALL) + ".missing", "--to", "udp:127.0.0.1:9")) == 2


@needs_data
@pytest.mark.slow  # a replay process in a loop (~1 s)
@pytest.mark.io
def test_sigterm_stops_a_looping_replay_quickly(receiver: Receiver, tmp_path: Path) -> None:
    report_path = tmp_path / "stopped.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fleettrack", "replay", str(SMALL), "--to",
         f"udp:127.0.0.1:{receiver.port}", "--loop", "--json", str(report_path)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    try:
        receiver.wait_for(20, timeout_s=20)  # readiness: it is sending
        assert len(receiver.got) >= 20, proc.stderr.read().decode() if proc.poll() else ""
        t_signal = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        stdout, _ = proc.communicate(timeout=10)
        stop_s = time.monotonic() - t_signal
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0
    assert stop_s < 2.0  # the loop itself stops within 50 ms; the rest is interpreter exit
    assert b"replay stopped" in stdout
    report = json.loads(report_path.read_text())
    assert report["stopped"] and report["sent"] >= len(receiver.got) >= 20
