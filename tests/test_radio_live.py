"""A real fleet behind a radio: the hub's radio drops and delays as the Monte Carlo run 0 of
the same seed, and sim-stats.json, score.json and the Monte Carlo JSON count the same
bytes and the same drops."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.launcher import FleetSpec, free_base_port
from fleettrack.scenario import load_scenario
from tests.fleet_helpers import fly_to_the_end, record_and_score

ROOT = Path(__file__).resolve().parents[1]

pytestmark = [pytest.mark.slow, pytest.mark.fleet, pytest.mark.timeout(300)]

RADIO = """
[radio]
capacity_bps = 100000
share = "neighbours"
queue_bytes = 300
p_good_to_bad = 0.05
p_bad_to_good = 0.3
loss_bad = 0.8
"""
"""A third of 100 kbit/s each: a FLEET_ESTIMATE takes 33 ms, a round's slot is 25 ms:
some are late, and the 300-byte queue drops some; bursts on the links besides."""


RELAY_RADIO = """
[radio]
capacity_bps = 200000
share = "neighbours"
"""
"""Relay's round messages grow as its window fills: the first ones in time, then late."""


def test_a_relay_fleet_sends_the_bytes_its_monte_carlo_run_counts(tmp_path: Path) -> None:
    text = (ROOT / "scenarios" / "nominal.toml").read_text()
    text = text.replace("duration_s = 120.0", "duration_s = 8.0")
    text = text.replace("score_from_s = 20.0", "score_from_s = 4.0")
    text = text.replace('rule = "icf"', 'rule = "relay"')
    path = tmp_path / "radio-relay.toml"
    path.write_text(text.replace('name = "nominal"', 'name = "radio-relay"') + RELAY_RADIO)
    sc = load_scenario(path)
    out = tmp_path / "run"
    spec = FleetSpec(scenario=path, n=8, out_dir=out, speed=10.0, base_port=free_base_port(8),
                     gcs=None, mqtt_url=None)
    sim = fly_to_the_end(spec, timeout_s=240.0)
    _, score = record_and_score(out)
    offline = evaluate(dataclasses.replace(sc), 1, sc.seed)
    mc, live = offline["radio"], sim["radio"]
    assert live["late"] == mc["late"] > 0 and live["queue_drops"] == mc["queue_drops"]
    for i in range(1, 9):
        hub = live["bytes_per_s_per_follower"][str(i)]
        assert hub == score["bytes"]["bytes_per_s_per_follower"][str(i)]
    total = sum(live["bytes_per_s_per_follower"].values()) / 8
    assert total == pytest.approx(mc["bytes_per_s_per_follower"]["mean"], rel=1e-12)
    rmse = {u["id"]: u["rmse_estimate_m"] for u in score["uavs"]}
    for u in offline["uavs"]:
        assert rmse[u["id"]] == pytest.approx(u["rmse_estimate_m"], rel=1e-3)


def test_a_fleet_behind_a_radio_drops_what_its_monte_carlo_run_drops(tmp_path: Path) -> None:
    text = (ROOT / "scenarios" / "nominal.toml").read_text()
    text = text.replace("duration_s = 120.0", "duration_s = 12.0")
    text = text.replace("score_from_s = 20.0", "score_from_s = 4.0")
    path = tmp_path / "radio.toml"
    path.write_text(text.replace('name = "nominal"', 'name = "radio"') + RADIO)
    sc = load_scenario(path)
    out = tmp_path / "run"
    spec = FleetSpec(scenario=path, n=8, out_dir=out, speed=10.0, base_port=free_base_port(8),
                     gcs=None, mqtt_url=None)
    sim = fly_to_the_end(spec, timeout_s=240.0)
    _, score = record_and_score(out)
    offline = evaluate(dataclasses.replace(sc), 1, sc.seed)
    mc = offline["radio"]
    live = sim["radio"]
    assert live["messages"] == mc["messages"] == 8 * sc.steps * 4
    assert live["queue_drops"] == mc["queue_drops"] > 0
    assert live["late"] == mc["late"] > 0
    # every message a neighbour missed is a drop with its reason (each sender's message
    # goes to its two neighbours); the tlog's FLEET_DROP records say the same
    assert sim["drops"]["queue"] == 2 * live["queue_drops"]
    assert sim["drops"]["late"] + sim["drops"]["loss"] + sim["forwarded"] == (
        2 * (live["messages"] - live["queue_drops"]))
    assert score["bytes"]["drops"]["queue"] == sim["drops"]["queue"] + sim["drops"]["late"]
    assert score["bytes"]["drops"]["loss"] == sim["drops"]["loss"] > 0
    # the bytes: the hub's, the tlog's and the model's alike
    total = sum(live["bytes_per_s_per_follower"].values()) / 8
    assert total == pytest.approx(mc["bytes_per_s_per_follower"]["mean"], rel=1e-12)
    for i in range(1, 9):
        hub = live["bytes_per_s_per_follower"][str(i)]
        assert hub == score["bytes"]["bytes_per_s_per_follower"][str(i)]
    # and the tracks are the Monte Carlo run's, to the wire's rounding
    rmse = {u["id"]: u["rmse_estimate_m"] for u in score["uavs"]}
    for u in offline["uavs"]:
        assert np.isfinite(rmse[u["id"]])
        assert rmse[u["id"]] == pytest.approx(u["rmse_estimate_m"], rel=1e-3)
