"""A real fleet whose rounds the radio's budget fitted: every process loads the scenario
and flies the rounds the Monte Carlo engine flies, on one channel too small for three,
and no message is late or dropped, live as offline."""

from __future__ import annotations

from pathlib import Path

import pytest

from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.launcher import FleetSpec, free_base_port
from fleettrack.scenario import load_scenario
from tests.fleet_helpers import fly_to_the_end, record_and_score

ROOT = Path(__file__).resolve().parents[1]

pytestmark = [pytest.mark.slow, pytest.mark.fleet, pytest.mark.timeout(300)]


def test_a_fitted_fleet_on_one_channel_sends_what_its_monte_carlo_run_counts(
        tmp_path: Path) -> None:
    text = (ROOT / "scenarios" / "radio-shared.toml").read_text()
    text = text.replace("duration_s = 120.0", "duration_s = 8.0")
    text = text.replace("score_from_s = 20.0", "score_from_s = 4.0")
    path = tmp_path / "radio-shared.toml"
    path.write_text(text)
    sc = load_scenario(path)
    assert sc.fusion.rounds == 1 and sc.budget is not None and sc.budget.asked == 3
    out = tmp_path / "run"
    spec = FleetSpec(scenario=path, n=8, out_dir=out, speed=10.0, base_port=free_base_port(8),
                     gcs=None, mqtt_url=None)
    sim = fly_to_the_end(spec, timeout_s=240.0)
    _, score = record_and_score(out)
    mc = evaluate(sc, 1, sc.seed)
    live, offline = sim["radio"], mc["radio"]
    # one round and the final a step, every one in time (three would all be late)
    assert live["messages"] == offline["messages"] == 8 * sc.steps * 2
    assert live["late"] == live["queue_drops"] == offline["late"] == 0
    assert sim["drops"].get("queue", 0) == sim["drops"].get("late", 0) == 0
    total = sum(live["bytes_per_s_per_follower"].values()) / 8
    assert total == pytest.approx(offline["bytes_per_s_per_follower"]["mean"], rel=1e-12)
    for i in range(1, 9):
        assert (live["bytes_per_s_per_follower"][str(i)]
                == score["bytes"]["bytes_per_s_per_follower"][str(i)])
    rmse = {u["id"]: u["rmse_estimate_m"] for u in score["uavs"]}
    for u in mc["uavs"]:
        assert rmse[u["id"]] == pytest.approx(u["rmse_estimate_m"], rel=1e-3)
