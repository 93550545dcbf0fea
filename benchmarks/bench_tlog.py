"""Benchmark the tlog layer on the real captures: read speed, and replay timing.

    .venv/bin/python benchmarks/bench_tlog.py [--replay-s 20]

Read speed is records/s of `read_tlog` (frame + CRC + decode), best of 3. Replay
timing sends a slice of the small capture (all valid records) to a local UDP sink
with the real sender loop and reports send lateness (send time - scheduled time):
median and p99 at 1x, and at 20x whether it keeps up (p99 <= 5 ms).
"""

from __future__ import annotations

import argparse
import socket
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fleettrack.tlog import read_tlog  # noqa: E402
from tools.replay import build_schedule, select_records, send_schedule  # noqa: E402

DATA_DIR = REPO.parent / "shared" / "data"


def bench_read(path: Path) -> tuple[int, float]:
    best = float("inf")
    n = 0
    for _ in range(3):
        t = time.perf_counter()
        n = len(read_tlog(path).records)
        best = min(best, time.perf_counter() - t)
    return n, best


def bench_replay(path: Path, speed: float, capture_s: float) -> None:
    records = select_records(read_tlog(path).records, duration_s=capture_s)
    schedule = build_schedule(records, speed)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))  # never read: the kernel drops what overflows
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    addr = sink.getsockname()
    def send(raw: bytes) -> None:
        out.sendto(raw, addr)

    result = send_schedule(schedule, send)
    t = result.timing
    assert t is not None
    keeps_up = t.p99_ms is not None and t.p99_ms <= 5.0
    rate = len(schedule) / max(schedule[-1][0], 1e-9)
    print(f"replay {speed:>4g}x: {len(schedule):6d} packets ({rate:7.0f}/s) in "
          f"{result.elapsed_s:6.2f} s (schedule {schedule[-1][0]:6.2f} s); lateness "
          f"median {t.median_ms:.3f} ms, p99 {t.p99_ms:.3f} ms, max {t.max_ms:.3f} ms; "
          f"keeps up: {'yes' if keeps_up else 'NO'}")
    sink.close()
    out.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--replay-s", type=float, default=20.0,
                        help="capture seconds to replay at 1x (20x plays 20 times as many)")
    args = parser.parse_args()
    captures = sorted(DATA_DIR.glob("*.tlog"))
    if not captures:
        print(f"no captures in {DATA_DIR}", file=sys.stderr)
        return 1
    for path in captures:
        n, dt = bench_read(path)
        print(f"read {path.name}: {n} records in {dt:.3f} s = {n / dt:,.0f} records/s "
              f"({path.stat().st_size / dt / 1e6:.1f} MB/s)")
    small = DATA_DIR / "ardusub_small.tlog"
    bench_replay(small, 1.0, args.replay_s)
    bench_replay(small, 20.0, args.replay_s * 20)
    return 0


if __name__ == "__main__":
    sys.exit(main())
