"""A companion's whole autopilot traffic over a 921600-baud serial line (a pty pair).

`python -m sim --plain` (SITL-like autopilots, streams at the rates asked) and one
`python -m companion --clock free --autopilot serial:/dev/pts/N:921600`, the pty's
other end bridged to the simulator's UDP autopilot port (tests/link_helpers.py, as
mavlink-router would put a UART in front of an autopilot). The companion asks for its
streams at the scenario's rate, brings the vehicle up and flies its slot; once it is
flying, the bridge counts every frame each way for `--duration` seconds. Then SIGTERM:
the companion lands over the same line and exits with its counters.

Printed, for an unsigned and a signed flight: bytes/s each way in the flight window
against the line's capacity (921600 baud, 8N1: 92160 bytes/s), the busiest 100 ms of
each way against the line's 9216 bytes in 100 ms, and the frames lost each way over
the whole run (companion's frames written - frames the bridge read whole; frames the
bridge wrote - frames still unread in the pty at exit - messages the companion
decoded from the link). A pty does not pace bytes at its baud rate: the ratio to the
capacity is what a real UART at that rate would carry.

    .venv/bin/python benchmarks/bench_serial.py [--duration S] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from link_helpers import LINE_BYTES_S, PtyBridge, bytes_per_s  # noqa: E402

from fleettrack.launcher import free_base_port  # noqa: E402
from fleettrack.ports import PortPlan  # noqa: E402

PAPER = ROOT / "scenarios" / "paper.toml"
ALTITUDE_M = 5.0


def _start(args: list[str], log: Path) -> subprocess.Popen:
    with log.open("w") as out:
        return subprocess.Popen([sys.executable, *args], stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)


def _busiest(frames: list[tuple[float, int]], t0: float, t1: float, window_s: float = 0.1
             ) -> int:
    """Most bytes in any `window_s` starting at a frame, within [t0, t1)."""
    ts = [(t, n) for t, n in frames if t0 <= t < t1]
    best, j, acc = 0, 0, 0
    for i in range(len(ts)):
        while j < len(ts) and ts[j][0] < ts[i][0] + window_s:
            acc += ts[j][1]
            j += 1
        best = max(best, acc)
        acc -= ts[i][1]
    return best


def fly(duration_s: float, signed: bool, out: Path) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    base = free_base_port(8)
    bridge = PtyBridge(("127.0.0.1", PortPlan(base).autopilot(1))).start()
    common = ["--scenario", str(PAPER), "--base-port", str(base)]
    if signed:
        (out / "key").write_text("a5" * 32)
        common += ["--signing-key", str(out / "key")]
    sim = _start(["-m", "sim", *common, "--plain", "--gcs", "none", "--wait-followers", "0",
                  "--duration", str(duration_s + 120), "--out", str(out)], out / "sim.log")
    companion = _start(["-m", "companion", "--id", "1", *common, "--clock", "free",
                        "--autopilot", f"serial:{bridge.device}:921600",
                        "--altitude", str(ALTITUDE_M), "--stats", str(out / "uav1-stats.json")],
                       out / "uav1.log")
    try:
        deadline = time.monotonic() + 90
        while bridge.vehicle.altitude_m < 0.95 * ALTITUDE_M:
            if time.monotonic() > deadline or sim.poll() is not None:
                raise SystemExit(f"the vehicle never got up: see {out}")
            time.sleep(0.1)
        t0 = time.monotonic()
        time.sleep(duration_s)
        t1 = time.monotonic()
        companion.send_signal(signal.SIGTERM)
        code = companion.wait(timeout=60)
        unread = bridge.unread_frames()
    finally:
        for p in (companion, sim):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.wait(timeout=20)
        bridge.close()
    stats = json.loads((out / "uav1-stats.json").read_text())
    link, codec = stats["autopilot_link"], stats["autopilot_link_codec"]
    up, down = bytes_per_s(bridge.up, t0, t1), bytes_per_s(bridge.down, t0, t1)
    up_100, down_100 = _busiest(bridge.up, t0, t1), _busiest(bridge.down, t0, t1)
    return {
        "signed": signed, "exit_code": code, "flight_s": round(t1 - t0, 2),
        "capacity_bytes_s": LINE_BYTES_S,
        "up_bytes_s": round(up, 1), "down_bytes_s": round(down, 1),
        "up_share": round(up / LINE_BYTES_S, 5), "down_share": round(down / LINE_BYTES_S, 5),
        "up_busiest_100ms_bytes": up_100, "down_busiest_100ms_bytes": down_100,
        "up_frames": len(bridge.up), "down_frames": len(bridge.down),
        "up_lost": link["sent_frames"] - len(bridge.up),
        "up_noise_bytes": bridge.splitter.skipped,
        "down_lost": len(bridge.down) - unread - stats["counters"]["autopilot_messages"],
        "unsent": link.get("unsent", 0),
        "malformed": sum(codec[k] for k in ("bad_frame", "truncated", "bad_crc",
                                            "unknown_msgid")),
        "refused": sum(codec[k] for k in ("bad_signature", "unsigned", "replayed",
                                          "foreign_system", "bad_value")),
        "phases": [p for _, p in stats["bringup"]],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=30.0, metavar="S",
                    help="seconds of flight counted (default 30)")
    ap.add_argument("--json", default=None, metavar="PATH", help="also write the figures here")
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for signed in (False, True):
            rows.append(fly(a.duration, signed, Path(tmp) / ("signed" if signed else "plain")))
    cap = LINE_BYTES_S
    print(f"921600-baud pty, one companion, paper.toml's rate; capacity {cap:.0f} B/s each way")
    for r in rows:
        print(f"{'signed  ' if r['signed'] else 'unsigned'}: up {r['up_bytes_s']:8.1f} B/s "
              f"({100 * r['up_share']:.2f} %), down {r['down_bytes_s']:8.1f} B/s "
              f"({100 * r['down_share']:.2f} %) over {r['flight_s']} s; busiest 100 ms: "
              f"up {r['up_busiest_100ms_bytes']} B, down {r['down_busiest_100ms_bytes']} B "
              f"(line: {cap / 10:.0f} B); frames up {r['up_frames']} lost {r['up_lost']}, "
              f"down {r['down_frames']} lost {r['down_lost']}; unsent {r['unsent']}, "
              f"malformed {r['malformed']}, refused {r['refused']}; exit {r['exit_code']}, "
              f"landed: {r['phases'][-1] == 'done'}")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
