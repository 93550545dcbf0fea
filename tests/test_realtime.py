"""Real-time scheduling: the option's parsing, the fallback, and a fleet flown with it."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from companion.config import config_from_args as companion_config
from fleettrack.evaluation.runlog import load_run, score_run
from fleettrack.runtime import REALTIME_PRIORITY, realtime_permitted
from sim.config import config_from_args as sim_config
from tests.fleet_helpers import ROOT, fleet_spec, fly
from tools.up import realtime_priority

PERMITTED = realtime_permitted()


def test_up_realtime_values():
    assert realtime_priority("off") == 0
    assert realtime_priority("OFF") == 0
    assert realtime_priority("7") == 7
    assert realtime_priority("auto") == (REALTIME_PRIORITY if PERMITTED else 0)
    for bad in ("100", "-1", "high"):
        with pytest.raises(ValueError, match="--realtime"):
            realtime_priority(bad)


def test_process_options_take_a_priority_and_default_to_normal(capsys):
    assert companion_config(["--id", "1", "--scenario", "x.toml"]).realtime == 0
    cfg = companion_config(["--id", "1", "--scenario", "x.toml", "--realtime", "12"])
    assert cfg.realtime == 12
    assert sim_config(["--scenario", "x.toml", "--realtime", "3"]).realtime == 3
    with pytest.raises(SystemExit):
        sim_config(["--scenario", "x.toml", "--realtime", "100"])
    assert "--realtime" in capsys.readouterr().err


def _in_child(code: str) -> str:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, timeout=60, check=True).stdout.strip()


@pytest.mark.io
def test_apply_realtime_sets_fifo_or_says_why_not():
    out = _in_child("from fleettrack.runtime import apply_realtime, scheduling\n"
                    "why = apply_realtime(7)\nprint(repr(why), '|', scheduling())")
    why, policy = (s.strip() for s in out.split("|"))
    if PERMITTED:
        assert (why, policy) == ("None", "SCHED_FIFO 7")
    else:
        assert "not permitted" in why and policy == "normal"
    # a priority the kernel refuses: a reason, normal scheduling, no exception
    out = _in_child("from fleettrack.runtime import apply_realtime, scheduling\n"
                    "why = apply_realtime(1000)\nprint(why is not None, scheduling())")
    assert out == "True normal"


@pytest.mark.io
def test_apply_realtime_zero_changes_nothing():
    out = _in_child("from fleettrack.runtime import apply_realtime, scheduling\n"
                    "print(apply_realtime(0), scheduling())")
    assert out == "None normal"


@pytest.mark.fleet
@pytest.mark.skipif(not PERMITTED, reason="SCHED_FIFO not permitted for this user")
def test_fleet_flies_real_time_and_tracks(tmp_path):
    spec = fleet_spec(tmp_path, duration_s=35.0, speed=10.0, realtime=REALTIME_PRIORITY)
    _, codes = fly(spec)
    assert all(c == 0 for c in codes.values()), codes
    want = f"SCHED_FIFO {REALTIME_PRIORITY}"
    assert json.loads((tmp_path / "sim-stats.json").read_text())["scheduling"] == want
    for i in range(1, 9):
        stats = json.loads((tmp_path / f"uav{i}-stats.json").read_text())
        assert stats["scheduling"] == want
    score = score_run(load_run(tmp_path / "run.tlog"))
    assert score["mean"]["rmse_estimate_m"] < 1.0


def test_startup_runs_one_priority_below_the_steps():
    from fleettrack.runtime import startup_priority

    assert [startup_priority(p) for p in (0, 1, 2, 10, 99)] == [0, 1, 1, 9, 98]


@pytest.mark.io
@pytest.mark.skipif(not PERMITTED, reason="SCHED_FIFO not permitted for this user")
def test_a_companion_starts_up_real_time_below_its_steps():
    """Its start-up (scenario, filter imports) at the priority below, then its steps at
    the fleet's: a restart under load is not held up by normally scheduled work."""
    import signal
    import threading
    import time

    from fleettrack.launcher import free_base_port

    argv = [sys.executable, "-m", "companion", "--id", "1", "--scenario",
            str(ROOT / "scenarios" / "nominal.toml"), "--base-port", str(free_base_port(8)),
            "--realtime", "10"]
    p = subprocess.Popen(argv, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    seen: list[str] = []

    def read() -> None:  # its log, as it comes
        assert p.stderr is not None
        with p.stderr:
            for line in p.stderr:
                if "real-time scheduling" in line:
                    seen.append(line.rsplit(" ", 1)[-1].strip())

    reader = threading.Thread(target=read)
    reader.start()
    deadline = time.monotonic() + 60
    try:
        while len(seen) < 2 and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
        reader.join(timeout=10)
    assert seen == ["9", "10"], seen
