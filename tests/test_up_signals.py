"""`fleettrack up` and signals: SIGTERM, SIGINT and SIGHUP stop the whole fleet cleanly
(whole tlog, stats written, the score of what was flown, exit 128 + signal), and a
launcher killed with -9 takes its fleet with it (the children's parent-death signal).
In every case no process of the fleet is alive 3 s after the signal.

The fleet's processes are found by what the launcher put in their environment
(`FLEETTRACK_PARENT_PID`), so the test sees the simulator, all eight companions and
the embedded MQTT broker, and nothing else on the machine.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fleettrack.runtime import PARENT_PID_ENV
from fleettrack.tlog import read_tlog
from tests.fleet_helpers import process_alive

pytestmark = [pytest.mark.slow, pytest.mark.io, pytest.mark.timeout(120)]

REPO = Path(__file__).resolve().parents[1]
SCENARIO = REPO / "scenarios" / "nominal.toml"


def fleet_pids(launcher: int) -> set[int]:
    """Processes whose environment names `launcher` as the one they must not outlive."""
    mark = f"{PARENT_PID_ENV}={launcher}".encode()
    found = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == launcher:
            continue
        try:
            env = (entry / "environ").read_bytes()
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z" and mark in env.split(b"\0"):
            found.add(int(entry.name))
    return found


def _wait(cond, timeout_s: float, step_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step_s)
    return cond()


def _start(tmp_path: Path) -> tuple[subprocess.Popen[bytes], Path]:
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fleettrack", "up", "--scenario", str(SCENARIO),
         "--duration", "60", "--speed", "5", "--out", str(out), "--gcs", "none",
         "--realtime", "off", "--quiet"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    # readiness: the whole fleet (sim, 8 companions, broker) is up and the run is recording
    tlog = out / "run.tlog"
    ready = _wait(lambda: len(fleet_pids(proc.pid)) >= 10 and tlog.exists()
                  and tlog.stat().st_size > 50_000, 60)
    if not ready:
        proc.kill()
        _, err = proc.communicate(timeout=10)
        pytest.fail(f"the fleet did not come up: {err.decode()[-2000:]}")
    return proc, out


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP],
                         ids=lambda s: signal.Signals(s).name)
def test_a_stop_signal_stops_the_fleet_cleanly(sig: int, tmp_path: Path) -> None:
    proc, out = _start(tmp_path)
    fleet = fleet_pids(proc.pid)
    try:
        recorded = (out / "run.tlog").stat().st_size  # what the recorder had at the signal
        t_signal = time.monotonic()
        proc.send_signal(sig)
        gone = _wait(lambda: not (fleet_pids(proc.pid) | {p for p in fleet
                                                          if Path(f"/proc/{p}").exists()
                                                          and process_alive(p)}), 3.0)
        gone_s = time.monotonic() - t_signal
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        _reap(proc, fleet)
    assert gone, f"fleet processes alive 3 s after {signal.Signals(sig).name}"
    assert gone_s < 3.0
    assert proc.returncode == 128 + sig
    text = stderr.decode()
    assert f"stopped by {signal.Signals(sig).name}" in text, text[-2000:]
    assert "Traceback" not in text
    # the tlog is whole, every process wrote its stats, the score is of what was flown
    cap = read_tlog(out / "run.tlog", dialect="fleettrack.mavlink.generated.fleettrack")
    assert not cap.counters.truncated_tail and cap.counters.skipped_bytes == 0
    assert cap.counters.bad_crc == 0
    # nothing it had was lost: the readiness wait guaranteed > 50 kB of records
    assert (out / "run.tlog").stat().st_size >= recorded > 50_000
    assert (out / "sim-stats.json").is_file()
    codes = json.loads((out / "processes.json").read_text())["exit_codes"]
    missing = [f"uav{i} (exit {codes[f'uav{i}']})" for i in range(1, 9)
               if not (out / f"uav{i}-stats.json").is_file()]
    assert not missing, f"no stats from {missing}: killed after the grace? see their logs"
    score = json.loads((out / "score.json").read_text())
    assert score["stopped_by"] == signal.Signals(sig).name
    assert 0 < score["score_window_s"][1] < 60
    assert json.loads((out / "processes.json").read_text())["signal"] == \
        signal.Signals(sig).name


def test_a_launcher_killed_with_9_takes_its_fleet_along(tmp_path: Path) -> None:
    proc, _ = _start(tmp_path)
    fleet = fleet_pids(proc.pid)
    assert len(fleet) >= 10
    try:
        t_kill = time.monotonic()
        proc.kill()
        proc.wait(timeout=10)
        gone = _wait(lambda: not any(process_alive(p) for p in fleet), 3.0)
        gone_s = time.monotonic() - t_kill
    finally:
        _reap(proc, fleet)
    assert gone, f"fleet processes alive 3 s after kill -9 of the launcher: " \
        f"{sorted(p for p in fleet if process_alive(p))}"
    assert gone_s < 2.5



def _reap(proc: subprocess.Popen[bytes], fleet: set[int]) -> None:
    """Leave nothing behind, whatever the test found."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    for pipe in (proc.stdout, proc.stderr):
        if pipe is not None:
            pipe.close()
    for pid in fleet:
        if process_alive(pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
