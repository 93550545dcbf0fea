"""Shared by the fleet integration tests: fly a short real fleet and load its record."""

from __future__ import annotations

import json
from pathlib import Path

from fleettrack.evaluation.runlog import RunRecord, load_run, score_run
from fleettrack.launcher import Fleet, FleetSpec, free_base_port
from fleettrack.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"


def fleet_spec(out: Path, scenario: Path = PAPER, duration_s: float = 25.0, speed: float = 10.0,
               **kw) -> FleetSpec:
    sc = load_scenario(scenario)
    return FleetSpec(scenario=scenario, n=sc.n_uavs, out_dir=out, speed=speed,
                     duration_s=duration_s, base_port=free_base_port(sc.n_uavs), gcs=None,
                     mqtt_url=None, **kw)


def fly(spec: FleetSpec, timeout_s: float = 120.0) -> tuple[Fleet, dict[str, int | None]]:
    fleet = Fleet(spec)
    try:
        fleet.start()
        fleet.wait(timeout_s=timeout_s)
    finally:
        codes = fleet.stop()
    return fleet, codes


def fly_to_the_end(spec: FleetSpec, timeout_s: float) -> dict:
    """Fly `spec`: the simulator ends its run, every process exits 0, and every follower
    was there (`missing` empty); the simulator's stats."""
    out = spec.out_dir
    fleet = Fleet(spec)
    try:
        fleet.start()
        code = fleet.wait(timeout_s=timeout_s)
    finally:
        codes = fleet.stop()
    assert code == 0, (out / "sim.log").read_text()[-3000:]
    assert codes == {**{f"uav{i}": 0 for i in range(1, spec.n + 1)}, "sim": 0}, codes
    sim = json.loads((out / "sim-stats.json").read_text())
    assert sim["finished"] and sim["missing"] == [], sim
    return sim


def record_and_score(out: Path) -> tuple[RunRecord, dict]:
    run = load_run(out / "run.tlog")
    return run, score_run(run)


def fly_short_run(tmp_path_factory) -> Path:
    """A 25 s paper.toml run of the real fleet (8 companions + simulator, lockstep, x10:
    `fleet_spec`'s defaults), flown once per test session and shared by the modules that
    need one; every process's exit code is in `exit_codes.json` beside its tlog."""
    out = tmp_path_factory.getbasetemp() / "short-fleet-run"
    tlog = out / "run.tlog"
    if tlog.exists():
        return tlog
    fleet = Fleet(fleet_spec(out))
    try:
        fleet.start()
        code = fleet.wait(timeout_s=120.0)
    finally:
        codes = fleet.stop()
    (out / "exit_codes.json").write_text(json.dumps(codes))
    assert code == 0, (out / "sim.log").read_text()
    assert tlog.exists()
    return tlog


def process_alive(pid: int) -> bool:
    """True while `pid` runs (a zombie, dead but not yet reaped, counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"
