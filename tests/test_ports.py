"""The port plan and the system ids of fleets up to 99 followers, checked before anything starts."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import pytest

from fleettrack import launch_checks, launcher
from fleettrack.cli import main
from fleettrack.launch_checks import check_ports, check_ports_free
from fleettrack.launcher import FleetSpec, free_base_port
from fleettrack.mavlink import ids
from fleettrack.ports import MAX_BASE_PORT, MAX_FLEET, SPAN, PortPlan
from fleettrack.scenario import ScenarioError, load_scenario

REPO = Path(__file__).resolve().parents[1]
NOMINAL = REPO / "scenarios" / "nominal.toml"


def _scenario(tmp_path: Path, uavs: int) -> Path:
    text = NOMINAL.read_text().replace("uavs = 8", f"uavs = {uavs}")
    path = tmp_path / f"n{uavs}.toml"
    path.write_text(text)
    return path


def test_the_eight_follower_layout_is_kept() -> None:
    plan = PortPlan(15000)
    assert plan.hub == 15000
    assert [plan.autopilot(i) for i in range(1, 9)] == list(range(15011, 15019))
    assert [plan.companion(i) for i in range(1, 9)] == list(range(15021, 15029))


@pytest.mark.parametrize("n", [3, 8, 9, 10, 16, 32, 64, MAX_FLEET])
def test_every_plan_up_to_99_has_distinct_ports_inside_its_span(n: int) -> None:
    for base in (1024, 15000, MAX_BASE_PORT):
        plan = PortPlan(base)
        ports = plan.ports(n)
        assert len(ports) == 2 * n + 1  # no two roles share a port
        assert min(ports) == base and plan.top(n) <= base + SPAN <= 65535
        assert sorted(v for v in ports.values() if v.startswith("companion")) == sorted(
            f"companion {i}" for i in range(1, n + 1))
    assert PortPlan(MAX_BASE_PORT).top(MAX_FLEET) == 65535


def test_plans_and_ids_refuse_what_does_not_fit() -> None:
    with pytest.raises(ValueError, match=rf"base port must be 1024\.\.{MAX_BASE_PORT}"):
        PortPlan(MAX_BASE_PORT + 1)
    with pytest.raises(ValueError, match="base port"):
        PortPlan(80)
    with pytest.raises(ValueError, match=r"UAV id must be 1\.\.99"):
        PortPlan().companion(100)
    with pytest.raises(ValueError, match=r"fleet\.uavs: a fleet has 1\.\.99 followers.*got 100"):
        PortPlan().ports(100)
    with pytest.raises(ValueError, match=r"1\.\.99"):
        ids.fleet_systems(100)
    assert ids.fleet_systems(99) == frozenset(range(1, 100)) | {100, 250}


def test_the_scenario_refuses_more_than_99_followers(tmp_path: Path) -> None:
    assert load_scenario(_scenario(tmp_path, 99)).n_uavs == 99
    with pytest.raises(ScenarioError, match=r"fleet\.uavs: must be in 3\.\.99, got 100"):
        load_scenario(_scenario(tmp_path, 100))


def test_ground_station_port_inside_the_plan_is_refused(tmp_path: Path) -> None:
    spec = FleetSpec(scenario=NOMINAL, n=16, out_dir=tmp_path, base_port=20000,
                     gcs=("127.0.0.1", 20412))
    with pytest.raises(ValueError, match=r"--gcs port 20412 is companion 12's .*20000\.\.20416"):
        check_ports(spec)
    # the same port on another host, or a fleet too small to reach it, is fine
    check_ports(FleetSpec(scenario=NOMINAL, n=16, out_dir=tmp_path, base_port=20000,
                          gcs=("10.0.0.7", 20412)))
    check_ports(FleetSpec(scenario=NOMINAL, n=11, out_dir=tmp_path, base_port=20000,
                          gcs=("127.0.0.1", 20412)))
    with pytest.raises(ValueError, match=r"--base-port: base port must be"):
        check_ports(FleetSpec(scenario=NOMINAL, n=8, out_dir=tmp_path, base_port=65400))


@pytest.mark.io
def test_a_held_port_is_named() -> None:
    base = free_base_port(16)
    plan = PortPlan(base)
    check_ports_free(plan, 16)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", plan.autopilot(12)))
        with pytest.raises(ValueError, match=rf"UDP port {plan.autopilot(12)} \(autopilot 12\) "
                           "is in use"):
            check_ports_free(plan, 16)


@pytest.mark.io
def test_free_base_port_avoids_the_given_ports() -> None:
    base = free_base_port(32)
    taken = PortPlan(base).companion(32)
    other = free_base_port(32, avoid=(taken,))
    assert taken not in PortPlan(other).ports(32)


@pytest.mark.io
@pytest.mark.parametrize("n", [8, 16, 99])
def test_free_base_ports_of_one_size_never_overlap(n: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two launchers (other pids) looking at the same moment pick disjoint plans."""
    bases = set()
    for pid in range(40):
        monkeypatch.setattr(os, "getpid", lambda pid=pid: 1000 + pid)
        bases.add(free_base_port(n))
    plans = [set(PortPlan(b).ports(n)) for b in sorted(bases)]
    assert len(plans) > 1
    assert all(a.isdisjoint(b) for i, a in enumerate(plans) for b in plans[i + 1:])


@pytest.mark.io
@pytest.mark.parametrize("n", [4, 16, 99])
def test_free_plans_lie_below_the_ephemeral_ports(n: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """No socket bound to port 0 can take a port of the plan before the fleet binds it;
    where the ephemeral ports leave no room below, the plans go where they used to."""
    for pid in range(60, 400, 70):  # launchers that used to start high in 20000-60000
        monkeypatch.setattr(os, "getpid", lambda pid=pid: pid)
        base = free_base_port(n)
        assert max(PortPlan(base).ports(n)) < launcher.ephemeral_ports().start
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))  # what the kernel hands out: never in a plan
        assert s.getsockname()[1] in launcher.ephemeral_ports()
    monkeypatch.setattr(launcher, "ephemeral_ports", lambda: range(20050, 65536))
    assert 20000 <= free_base_port(n) < 60000


@pytest.mark.io
def test_free_base_port_wraps_past_a_busy_last_range(monkeypatch: pytest.MonkeyPatch) -> None:
    start, stop = 40000, 41000  # two 500-port slots for 16 followers
    monkeypatch.setattr(os, "getpid", lambda: 1)  # begins at the second slot
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", PortPlan(start + 500).hub))
        assert free_base_port(16, start=start, stop=stop) == start


def _refused(tmp_path: Path, capsys: pytest.CaptureFixture[str], scenario: Path,
             *extra: str) -> str:
    out = tmp_path / "run"
    started = time.monotonic()
    code = main(["up", "--scenario", str(scenario), "--out", str(out), "--quiet", *extra])
    assert code == 2
    assert time.monotonic() - started < 30  # a refusal, not a flight
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error:"), err
    assert not out.exists()  # nothing started
    return err[0]


def test_up_refuses_a_fleet_beyond_99(tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    err = _refused(tmp_path, capsys, _scenario(tmp_path, 120))
    assert "fleet.uavs" in err and "3..99" in err and "120" in err


@pytest.mark.io
def test_up_refuses_bad_base_ports(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    n16 = _scenario(tmp_path, 16)
    err = _refused(tmp_path, capsys, n16, "--base-port", "65300")
    assert "--base-port" in err and str(MAX_BASE_PORT) in err
    base = free_base_port(16)
    err = _refused(tmp_path, capsys, n16, "--base-port", str(base),
                   "--gcs", f"udp:127.0.0.1:{base + 416}")
    assert f"--gcs port {base + 416} is companion 16's" in err
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", base + 413))
        err = _refused(tmp_path, capsys, n16, "--base-port", str(base), "--gcs", "none")
    assert f"UDP port {base + 413} (companion 13) is in use" in err


def test_the_simulator_waits_longer_for_a_larger_fleet(tmp_path: Path) -> None:
    from fleettrack.launcher import follower_wait_s, stop_grace_s
    from sim.config import config_from_args

    waits = {}
    for n in (8, 32, 99):
        spec = FleetSpec(scenario=NOMINAL, n=n, out_dir=tmp_path, base_port=20000, gcs=None)
        argv = spec.sim_args(40000)
        cfg = config_from_args(argv[3:])
        waits[n] = cfg.wait_followers_s
        assert cfg.wait_followers_s == follower_wait_s(n) == spec.join_wait_s
        assert stop_grace_s(n) >= 2.5
    assert waits[8] < waits[32] < waits[99]
    # a test's own wait (extra arguments come last) still wins
    spec = FleetSpec(scenario=NOMINAL, n=8, out_dir=tmp_path, gcs=None,
                     extra_sim_args=("--wait-followers", "90"))
    assert config_from_args(spec.sim_args(40000)[3:]).wait_followers_s == 90.0
    spec = FleetSpec(scenario=NOMINAL, n=8, out_dir=tmp_path, gcs=None, wait_followers_s=3.0)
    assert config_from_args(spec.sim_args(40000)[3:]).wait_followers_s == 3.0


@pytest.mark.io
@pytest.mark.parametrize("process", ["sim", "companion"])
def test_a_process_names_a_port_taken_before_it_binds(tmp_path: Path, process: str) -> None:
    """`python -m sim` (`-m companion`) on a plan whose autopilot 2 (companion 2) port
    another socket holds: exit 2 and one line naming the port, before it waits for anyone
    (no traceback)."""
    import subprocess
    import sys

    base = free_base_port(3)
    plan = PortPlan(base)
    held, role = ((plan.autopilot(2), "autopilot 2") if process == "sim"
                  else (plan.companion(2), "companion 2"))
    args = {"sim": ["--out", str(tmp_path / "run"), "--gcs", "none", "--wait-followers", "30"],
            "companion": ["--id", "2", "--stats", str(tmp_path / "uav2-stats.json")]}[process]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", held))
        proc = subprocess.run(
            [sys.executable, "-m", process, "--scenario", str(_scenario(tmp_path, 3)),
             "--base-port", str(base), *args],
            cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, proc.stderr
    assert f"UDP 127.0.0.1:{held} ({role})" in errors[0]
    assert "another --base-port" in errors[0]
    assert "Traceback" not in proc.stderr


@pytest.mark.fleet
def test_up_shows_the_simulators_bind_error_when_a_port_is_taken_after_the_check(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Two fleets on one --base-port, the second's check passed before the first bound (a
    race, made here by skipping the check): `up` says which port, not "no run header"."""
    monkeypatch.setattr(launch_checks, "check_ports_free", lambda plan, n, host="127.0.0.1": None)
    base = free_base_port(3)
    plan = PortPlan(base)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", plan.hub))
        code = main(["up", "--scenario", str(_scenario(tmp_path, 3)), "--out",
                     str(tmp_path / "run"), "--base-port", str(base), "--gcs", "none",
                     "--mqtt", "none", "--duration", "5", "--quiet"])
    assert code == 1
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    errors = [ln for ln in err if ln.startswith("error:")]
    assert len(errors) == 1, err
    assert f"UDP 127.0.0.1:{plan.hub} (hub)" in errors[0] and "--base-port" in errors[0]
    assert "run header" not in "\n".join(err)
