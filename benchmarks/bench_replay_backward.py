"""Replay where time steps back: lateness against the schedule kept, and the schedule's length.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_replay_backward.py [--speed 20] [--seconds 90]

Two captures made from the real ArduSub captures (../shared/data), written to a temp dir:

- multi-vehicle: `ardusub_small` as system 1 and `ardusub_pymavlink_bug` re-framed as
  system 2 (its packets packed again by pymavlink with the new system id), put on the
  same clock; system 2's records are written in batches once a second, as a ground
  station that buffers one link does, so the file's time steps back about 120 times
  a minute by up to 1 s;
- backward-step: `ardusub_small` with its ground station's records (255/190) written
  2 s late, so the time steps back by ~2 s at each of them;
- and, as a control, the first part of `ardusub_small` as it is (no step back).

Each is replayed with the real `fleettrack replay` command (a subprocess, to a bound
loopback socket) with `--backward per-source` and `--backward clamp`; reported: its
JSON's lateness (median, p99, max) against the schedule it kept, the schedule's
length against the capture's span / speed, and the wall time. `--realtime 10` (the
default here) runs the replay under SCHED_FIFO, as `fleettrack up` runs the fleet:
on a shared, loaded machine the scheduler's time slices, not the schedule, are the
lateness tail; `--realtime 0` shows that.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from fleettrack.tlog.reader import read_tlog  # noqa: E402

DATA = REPO.parent / "shared" / "data"


class _Null:
    def write(self, data: bytes) -> None:
        pass


def _reframe(records, sysid: int, dialect) -> list[tuple[int, bytes]]:
    mav = dialect.MAVLink(_Null(), sysid, 1)
    out = []
    for rec in records:
        if not rec.ok:
            continue
        mav.srcComponent = rec.compid
        mav.seq = rec.seq
        out.append((rec.t_us, bytes(rec.msg.pack(mav))))
    return out


def _write(path: Path, rows: list[tuple[int, bytes]]) -> None:
    with path.open("wb") as fh:
        for t, raw in rows:
            fh.write(t.to_bytes(8, "big") + raw)


def multi_vehicle(path: Path, seconds: float) -> None:
    import pymavlink.dialects.v20.ardupilotmega as d

    a = read_tlog(DATA / "ardusub_small.tlog").records
    b = read_tlog(DATA / "ardusub_pymavlink_bug_2023-04-18_11-03-34.tlog").records
    a0, b0 = a[0].t_us, b[0].t_us
    span = int(seconds * 1e6)
    rows_a = [(r.t_us, r.raw, r.t_us) for r in a if r.ok and r.t_us - a0 < span]
    rows_b = [(a0 + t - b0, raw) for t, raw in _reframe([r for r in b if r.t_us - b0 < span],
                                                         2, d)]
    # system 2's link is written once a second, in a batch: its records arrive late
    batched = [(t, raw, a0 + ((t - a0) // 1_000_000 + 1) * 1_000_000) for t, raw in rows_b]
    merged = sorted(rows_a + batched, key=lambda r: r[2])
    _write(path, [(t, raw) for t, raw, _ in merged])


def plain(path: Path, seconds: float) -> None:
    a = read_tlog(DATA / "ardusub_small.tlog").records
    _write(path, [(r.t_us, r.raw) for r in a if r.t_us - a[0].t_us < seconds * 1e6])


def backward_step(path: Path, seconds: float) -> None:
    a = read_tlog(DATA / "ardusub_small.tlog").records
    a0 = a[0].t_us
    rows = []
    for r in a:
        if r.t_us - a0 >= seconds * 1e6:
            break
        late = 2_000_000 if (r.sysid, r.compid) == (255, 190) else 0
        rows.append((r.t_us, r.raw, r.t_us + late))
    rows.sort(key=lambda x: x[2])
    _write(path, [(t, raw) for t, raw, _ in rows])


def replay(path: Path, speed: float, backward: str, port: int, out: Path, realtime: int
           ) -> dict:
    started = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "fleettrack", "replay", str(path), "--to",
         f"udp:127.0.0.1:{port}", "--speed", str(speed), "--backward", backward, "--json",
         str(out), "--quiet", "--realtime", str(realtime)], cwd=REPO, capture_output=True,
        text=True)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        raise SystemExit(f"replay failed: {proc.stderr}")
    report = json.loads(out.read_text())
    report["wall_s"] = wall
    report["warnings"] = [line for line in proc.stderr.splitlines() if "warning" in line]
    return report


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--speed", type=float, default=20.0)
    p.add_argument("--seconds", type=float, default=90.0, help="capture seconds per case")
    p.add_argument("--realtime", type=int, default=10,
                   help="replay's SCHED_FIFO priority (0: normal scheduling; default 10)")
    a = p.parse_args()
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(0.2)
    stop = threading.Event()

    def drain() -> None:
        while not stop.is_set():
            with contextlib.suppress(OSError):
                sink.recv(65536)

    threading.Thread(target=drain, daemon=True).start()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        cases = {"plain (control)": plain, "multi-vehicle": multi_vehicle,
                 "backward-step": backward_step}
        for name, make in cases.items():
            path = Path(tmp) / f"{name}.tlog"
            make(path, a.seconds)
            recs = read_tlog(path).records
            back = sum(1 for x, y in zip(recs, recs[1:], strict=False) if y.t_us < x.t_us)
            span_s = (max(r.t_us for r in recs) - min(r.t_us for r in recs)) / 1e6
            for backward in ("per-source", "clamp"):
                r = replay(path, a.speed, backward, sink.getsockname()[1],
                           Path(tmp) / f"{name}-{backward}.json", a.realtime)
                t = r["timing"]
                results[f"{name} {backward}"] = {
                    "records": len(recs), "steps_back_in_file": back,
                    "capture_span_s": round(span_s, 3),
                    "expected_s": round(span_s / a.speed, 3),
                    "schedule_s": round(r["schedule"]["duration_s"], 3),
                    "elapsed_s": round(r["elapsed_s"], 3),
                    "lateness_median_ms": t["median_ms"], "lateness_p99_ms": t["p99_ms"],
                    "lateness_max_ms": t["max_ms"], "keeps_up": r["keeps_up"],
                    "reordered": r["schedule"]["reordered"], "clamped": r["schedule"]["clamped"],
                    "clamped_s": r["schedule"]["clamped_s"], "sent": r["sent"],
                }
    stop.set()
    sink.close()
    import os

    print(json.dumps({"speed": a.speed, "realtime": a.realtime,
                      "load_average": os.getloadavg(), "cases": results}, indent=2))
    worst = max(v["lateness_p99_ms"] for v in results.values())
    print(f"worst p99 lateness {worst:.3f} ms (goal <= 5 ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
