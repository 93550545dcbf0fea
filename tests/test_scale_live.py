"""Sixteen followers live: `fleettrack up`'s launcher flies 17 processes and every one scores.

The fleet of nominal-16 (ring, radius 4N = 64 m, ports of followers 10..16 in the
plan's upper hundreds) flies a short lockstep run. Every companion must have joined
at the first step (the simulator waits for a fleet of this size to come up), every
follower must score, and each one's RMSE must be the offline evaluator's for the
same run (Monte Carlo run 0 of the same seed: the same truth and noise).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest

from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.launcher import FleetSpec, free_base_port
from fleettrack.ports import PortPlan
from fleettrack.scenario import load_scenario
from tests.fleet_helpers import fly_to_the_end, record_and_score

ROOT = Path(__file__).resolve().parents[1]
NOMINAL_16 = ROOT / "scenarios" / "nominal-16.toml"
N = 16
DURATION_S = 20.0
SCORE_FROM_S = 8.0


@pytest.mark.slow
@pytest.mark.fleet
@pytest.mark.timeout(180)
def test_sixteen_followers_fly_and_each_scores_as_offline(tmp_path: Path) -> None:
    text = NOMINAL_16.read_text().replace("duration_s = 120.0", f"duration_s = {DURATION_S}")
    text = text.replace("score_from_s = 20.0", f"score_from_s = {SCORE_FROM_S}")
    scenario = tmp_path / "nominal-16.toml"
    scenario.write_text(text.replace('name = "nominal-16"', 'name = "nominal-16-short"'))
    sc = load_scenario(scenario)
    assert sc.n_uavs == N and sc.duration_s == DURATION_S
    base = free_base_port(N)
    assert PortPlan(base).companion(N) == base + 400 + N  # the plan's upper hundreds in use
    out = tmp_path / "run"
    spec = FleetSpec(scenario=scenario, n=N, out_dir=out, speed=10.0, base_port=base,
                     gcs=None, mqtt_url=None)
    assert spec.join_wait_s > 30.0  # grows with the fleet: 17 processes start at once
    # (a barrier timeout, a step cut short by a busy machine, is not what this checks: the
    # comparison with the offline run below is)
    fly_to_the_end(spec, timeout_s=150.0)
    _, score = record_and_score(out)
    assert score["missing"] == []
    # every companion was up before the first step: nobody joined late
    assert sorted(score["joined"], key=int) == [str(i) for i in range(1, N + 1)]
    assert max(score["joined"].values()) <= sc.dt_s + 1e-9, score["joined"]
    live = {u["id"]: u["rmse_estimate_m"] for u in score["uavs"]}
    assert sorted(live) == list(range(1, N + 1))
    assert all(np.isfinite(v) and 0.0 < v < 1.5 for v in live.values()), live
    # the offline evaluator's figures for the same draws (run 0, the scenario's seed)
    offline = evaluate(dataclasses.replace(sc, duration_s=DURATION_S), 1, sc.seed)
    for u in offline["uavs"]:
        assert live[u["id"]] == pytest.approx(u["rmse_estimate_m"], rel=0.05), (u, live)


@pytest.mark.slow
@pytest.mark.fleet
@pytest.mark.timeout(180)
def test_up_in_process_leaves_the_environment_as_it_found_it(tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch
                                                             ) -> None:
    """`up` marks its children with its pid (they die with it); run inside another program
    (a test), it must not leave that mark for the program's later children, which would
    take a launcher that is not their parent for a dead one and stop at once."""
    from fleettrack.cli import main
    from fleettrack.runtime import PARENT_PID_ENV

    monkeypatch.delenv(PARENT_PID_ENV, raising=False)
    text = (ROOT / "scenarios" / "nominal.toml").read_text().replace("uavs = 8", "uavs = 3")
    scenario = tmp_path / "three.toml"
    scenario.write_text(text.replace('name = "nominal"', 'name = "three"'))
    code = main(["up", str(scenario), "--duration", "3", "--speed", "10", "--mqtt", "none",
                 "--gcs", "none", "--quiet", "--out", str(tmp_path / "run")])
    assert code == 0
    assert PARENT_PID_ENV not in os.environ
    monkeypatch.setenv(PARENT_PID_ENV, "12345")  # a launcher above us: kept
    assert main(["up", str(scenario), "--duration", "3", "--speed", "10", "--mqtt", "none",
                 "--gcs", "none", "--quiet", "--out", str(tmp_path / "run2")]) == 0
    assert os.environ[PARENT_PID_ENV] == "12345"
