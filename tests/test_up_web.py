"""`fleettrack up --web`: a busy web port is an error before anything starts,
and the web process dies with the launcher, even with its kill -9, freeing its port.

The launcher runs as a real process (`python -m fleettrack up`); the fleet's processes are
found by what the launcher put in their environment, as in tests/test_up_signals.py.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path

import pytest

from fleettrack.launch_checks import check_tcp_port_free
from fleettrack.telemetry.broker import free_port
from tests.fleet_helpers import process_alive
from tests.test_up_signals import fleet_pids

pytestmark = pytest.mark.io

REPO = Path(__file__).resolve().parents[1]


def _small_scenario(tmp_path: Path) -> Path:
    """The nominal scenario with three followers: a light fleet for a test about the view."""
    text = (REPO / "scenarios" / "nominal.toml").read_text().replace("uavs = 8", "uavs = 3")
    path = tmp_path / "three.toml"
    path.write_text(text.replace('name = "nominal"', 'name = "three"'))
    return path


def _up(scenario: Path, out: Path, web_port: int) -> list[str]:
    return [sys.executable, "-m", "fleettrack", "up", "--scenario", str(scenario),
            "--duration", "60", "--speed", "1", "--out", str(out), "--gcs", "none",
            "--realtime", "off", "--quiet", "--web", str(web_port)]


def _until(cond: Callable[[], bool], timeout_s: float, step_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step_s)
    return bool(cond())



def _port_free(port: int) -> bool:
    try:
        check_tcp_port_free("--web", port)
    except ValueError:
        return False
    return True


def _serves(port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as r:
            return bool(r.status == 200)
    except OSError:
        return False


def test_the_port_check_names_the_port_and_what_to_do() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        with pytest.raises(ValueError, match=rf"--web {port}: TCP port {port} is in use") as e:
            check_tcp_port_free("--web", port)
        assert "another --web port" in str(e.value) and "\n" not in str(e.value)
    check_tcp_port_free("--web", port)  # free again
    check_tcp_port_free("--web", 0)  # any free port


@pytest.mark.timeout(120)
def test_up_with_a_busy_web_port_fails_before_starting_anything(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with socket.socket() as s:  # another server on the port (another fleet's view, say)
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        proc = subprocess.run(_up(_small_scenario(tmp_path), out, port), cwd=REPO,
                              capture_output=True, text=True, timeout=100)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert len(lines) == 1 and f"TCP port {port} is in use" in lines[0], lines
    assert "live view" not in proc.stdout + proc.stderr
    assert not out.exists()  # no process was started: no run directory, no log


@pytest.mark.timeout(120)
def test_up_when_the_view_cannot_serve_after_all(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """The port taken between the check and the view's bind (the check is skipped here):
    the view's own error, exit 2, and nothing flies."""
    from fleettrack.cli import main

    monkeypatch.setattr("fleettrack.launch_checks.check_tcp_port_free", lambda *a, **k: None)
    out = tmp_path / "run"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        code = main(_up(_small_scenario(tmp_path), out, port)[3:])
    err = capsys.readouterr().err
    assert code == 2, err[-2000:]
    line = next(t for t in err.splitlines() if "did not start" in t)
    assert line.startswith(f"error: --web {port}: the live view did not start: fleettrack "
                           f"web: cannot serve on 127.0.0.1:{port}") and "in use" in line, err
    assert "live view: http" not in err
    # no process but the view's (and the broker, with its users' files, which starts first)
    assert sorted(p.name for p in out.iterdir()) == ["mqtt", "web.log"]


@pytest.mark.slow
@pytest.mark.fleet
@pytest.mark.timeout(180)
def test_the_web_process_dies_with_a_launcher_killed_with_9(tmp_path: Path) -> None:
    port = free_port()
    out = tmp_path / "run"
    proc = subprocess.Popen(_up(_small_scenario(tmp_path), out, port), cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    launcher = proc.pid
    found: set[int] = set()
    try:
        def web_pids() -> set[int]:
            pids = set()
            for pid in fleet_pids(launcher):
                with contextlib.suppress(OSError):
                    if b"web" in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0"):
                        pids.add(pid)
            return pids

        # readiness: the view serves its page, and its process is the launcher's child
        ready = _until(lambda: _serves(port) and bool(web_pids()), 60)
        found = fleet_pids(launcher)
        web = web_pids()
        if not ready:
            proc.kill()
            pytest.fail(f"the view did not come up: {proc.communicate(timeout=10)[1][-2000:]!r}")
        assert len(web) == 1
        proc.kill()  # SIGKILL: the launcher cleans up nothing
        proc.wait(timeout=10)
        t_kill = time.monotonic()
        gone = _until(lambda: not any(process_alive(p) for p in web) and _port_free(port), 10.0)
        gone_s = time.monotonic() - t_kill
        assert gone, f"the web process {sorted(p for p in web if process_alive(p))} of " \
            f"{sorted(web)} outlived the launcher's kill -9 " \
            f"(port {port} {'free' if _port_free(port) else 'still taken'})"
        assert not _serves(port)
        print(f"web process gone and port {port} free {gone_s:.2f} s after kill -9")
        found |= fleet_pids(launcher)
        assert _until(lambda: not any(process_alive(p) for p in found), 10.0)  # the rest, too
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stderr is not None:
            proc.stderr.close()
        for pid in found | fleet_pids(launcher):  # whatever the test found: nothing left
            if process_alive(pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
