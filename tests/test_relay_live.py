"""The relay rule flies: real processes on loopback, FLEET_RELAY through the simulator's hub.

A live relay flight equals the Monte Carlo run 0 of the same seed, follower by
follower: the same truth, noise, CN cut, LOC and random link loss (the hub loses a
relay message whole, as the core's link emulator does). What is left between them is
the wire's rounding: FOLLOW_TARGET's degE7 positions, and the relayed observations'
float32 (see `fleettrack.mavlink.codec.relay_payloads`).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from fleettrack.core.types import FaultKind, VerdictState
from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.launcher import FleetSpec, free_base_port
from fleettrack.mavlink import framing
from fleettrack.scenario import load_scenario
from fleettrack.tlog.reader import iter_tlog
from tests.fleet_helpers import fly_to_the_end, record_and_score

ROOT = Path(__file__).resolve().parents[1]
REL = 1e-3
"""Live against Monte Carlo run 0: the wire's rounding only (measured: a few 1e-5)."""

pytestmark = [pytest.mark.slow, pytest.mark.fleet, pytest.mark.timeout(300)]


def _scenario(tmp_path: Path, src: str, name: str, duration_s: float, score_from_s: float,
              extra: str = "", faults_from_s: float = 20.0) -> Path:
    text = (ROOT / "scenarios" / src).read_text()
    text = text.replace("duration_s = 120.0", f"duration_s = {duration_s}")
    text = text.replace("score_from_s = 20.0", f"score_from_s = {score_from_s}")
    text = text.replace("start_s = 20.0", f"start_s = {faults_from_s}")
    text = text.replace('rule = "icf"', 'rule = "relay"')
    path = tmp_path / f"{name}.toml"
    path.write_text(text.replace(f'name = "{src[:-5]}"', f'name = "{name}"') + extra)
    sc = load_scenario(path)
    assert sc.fusion.rule == "relay" and sc.duration_s == duration_s
    return path


def _fly(scenario: Path, out: Path, n: int) -> tuple[dict, dict, object]:
    spec = FleetSpec(scenario=scenario, n=n, out_dir=out, speed=10.0,
                     base_port=free_base_port(n), gcs=None, mqtt_url=None,
                     wait_followers_s=max(60.0, 4.0 * n))
    sim = fly_to_the_end(spec, timeout_s=240.0)
    run, score = record_and_score(out)
    assert sorted(score["joined"], key=int) == [str(i) for i in range(1, n + 1)]
    return sim, score, run


def _cut_rounds(out: Path, sim: dict) -> int:
    """Rounds a timer ended, not the hub: the simulator's barrier timeouts and the
    companions' dead-hub guards (`tracking.LOCKSTEP_GRACE_S`) that a machine starved of
    CPU for longer than that lets fire; each fuses a round without a delivered message."""
    cut = sim["barrier_timeouts"]
    for path in out.glob("uav*-stats.json"):
        c = json.loads(path.read_text())["counters"]
        cut += c.get("rounds_timed_out", 0) + c.get("rounds_cut", 0)
    return int(cut)


def _same_as_run_0(scenario: Path, out: Path, score: dict, sim: dict) -> None:
    """Every follower's RMSE is run 0's, to the wire's rounding when no timer cut a round;
    with rounds cut by a starved machine, to the 5 % the other live scale test allows."""
    sc = load_scenario(scenario)
    offline = evaluate(dataclasses.replace(sc), 1, sc.seed)
    live = {u["id"]: u["rmse_estimate_m"] for u in score["uavs"]}
    assert sorted(live) == list(range(1, sc.n_uavs + 1))
    cut = _cut_rounds(out, sim)
    rel = REL if cut == 0 else 0.05
    for u in offline["uavs"]:
        assert np.isfinite(live[u["id"]]), live
        assert live[u["id"]] == pytest.approx(u["rmse_estimate_m"], rel=rel), (
            u, live, f"{cut} round(s) cut by a timer")


def test_relay_flies_the_papers_faults_with_link_loss_as_in_the_core(tmp_path: Path) -> None:
    """CN 3-4 and LOC 5 from 10 s, 5 % random loss on every link: every follower's RMSE
    is its Monte Carlo run 0's; relay messages were lost whole (counted as drops, never as
    incomplete messages), and the tlog holds every part the hub received."""
    scenario = _scenario(tmp_path, "paper.toml", "paper-relay", 25.0, 5.0,
                         extra="\n[links]\nloss_p = 0.05\n", faults_from_s=10.0)
    out = tmp_path / "run"
    sim, score, run = _fly(scenario, out, 8)
    _same_as_run_0(scenario, out, score, sim)
    # (the scheduled cut is in the world's link decisions: it counts as loss, as MC has it)
    assert sim["drops"].get("loss", 0) > 8 * 2 * 250 * 0.05, sim["drops"]
    detected = {(r, k, p) for _t, r, k, st, _s, p in run.verdicts  # type: ignore[attr-defined]
                if st is VerdictState.DETECTED and k in (FaultKind.CN, FaultKind.LOC)}
    assert {(3, FaultKind.CN, 4), (4, FaultKind.CN, 3), (5, FaultKind.LOC, 0)} <= detected
    parts = sum(1 for rec in iter_tlog(out / "run.tlog", dialect=framing.DIALECT_MODULE)
                if rec.ok and rec.msg.get_msgId() == framing.MSG_FLEET_RELAY)
    assert parts == sim["received"]["FLEET_RELAY"] >= 8 * 3 * 250 * 0.9
    assert sim["records"] == run.counters.records  # type: ignore[attr-defined]
    assert sim["relay_parts"] == {}, sim["relay_parts"]  # every message came whole
    # and fed back through fresh cores (relay messages reassembled from the tlog's parts),
    # the run is reproduced exactly: what was delivered, fused as the core fuses it
    from tools.rerun import rerun
    again = rerun(out / "run.tlog")
    assert again.identical, [(f.uav, f.verdict, f.why) for f in again.followers]
    assert all(f.messages_compared > 0 for f in again.followers)
    for i in range(1, 9):
        st = json.loads((out / f"uav{i}-stats.json").read_text())
        assert st["codec"]["bad_value"] == 0 and st["internal_errors"] == 0
        for counter in ("relay_incomplete", "relay_malformed", "rejected"):
            assert st["counters"].get(counter, 0) == 0, (i, st["counters"])


def test_sixteen_relay_followers_fly_as_their_monte_carlo_run(tmp_path: Path) -> None:
    scenario = _scenario(tmp_path, "relay-16.toml", "relay-16-short", 20.0, 8.0)
    out = tmp_path / "run"
    sim, score, _ = _fly(scenario, out, 16)
    _same_as_run_0(scenario, out, score, sim)
