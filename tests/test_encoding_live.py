"""A real fleet in a number encoding the radio's budget chose: every companion sends
FLEET_ESTIMATE_PACKED, reads its neighbours' through the rounding and inflation the
Monte Carlo engine models, and the bytes and estimates are the engine's."""

from __future__ import annotations

from pathlib import Path

import pytest

from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.launcher import FleetSpec, free_base_port
from fleettrack.scenario import load_scenario
from tests.fleet_helpers import fly_to_the_end, record_and_score

ROOT = Path(__file__).resolve().parents[1]

pytestmark = [pytest.mark.slow, pytest.mark.fleet, pytest.mark.timeout(300)]


def test_a_quantized_fleet_sends_and_tracks_as_its_monte_carlo_run(tmp_path: Path) -> None:
    text = (ROOT / "scenarios" / "radio-shared.toml").read_text()
    text = text.replace("duration_s = 120.0", "duration_s = 8.0")
    text = text.replace("score_from_s = 20.0", "score_from_s = 4.0")
    text = text.replace("iterations = 3", "iterations = 6\nencoding = \"quantized\"")
    path = tmp_path / "radio-shared.toml"
    path.write_text(text)
    sc = load_scenario(path)
    assert (sc.fusion.rounds, sc.fusion.encoding) == (5, "quantized")
    out = tmp_path / "run"
    spec = FleetSpec(scenario=path, n=8, out_dir=out, speed=10.0, base_port=free_base_port(8),
                     gcs=None, mqtt_url=None)
    sim = fly_to_the_end(spec, timeout_s=240.0)
    _, score = record_and_score(out)
    mc = evaluate(sc, 1, sc.seed)
    live, offline = sim["radio"], mc["radio"]
    assert live["messages"] == offline["messages"] == 8 * sc.steps * 6
    assert live["late"] == live["queue_drops"] == offline["late"] == 0
    # the engine counts each frame whole; MAVLink 2 trims a zero last byte (1 in 256)
    for i in range(1, 9):
        sent = live["bytes_per_s_per_follower"][str(i)]
        assert offline["bytes_per_s_per_follower"]["max"] * 0.995 <= sent
        assert sent <= offline["bytes_per_s_per_follower"]["max"]
    rmse = {u["id"]: u["rmse_estimate_m"] for u in score["uavs"]}
    for u in mc["uavs"]:  # scored from the packed finals: within their 1 mm steps
        assert rmse[u["id"]] == pytest.approx(u["rmse_estimate_m"], rel=1e-2)
