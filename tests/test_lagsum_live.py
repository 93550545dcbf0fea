"""The lagsum rule flies: real processes on loopback, FLEET_LAGSUM through the simulator's hub
(lockstep and free-running) and over direct links.

A lockstep lagsum flight equals the Monte Carlo run 0 of the same seed, follower by
follower: the same truth, noise, CN cut, LOC and random link loss (the hub loses a lagsum
message whole, as the core's link emulator does). What is left between them is the wire's
rounding: FOLLOW_TARGET's degE7 positions and the sums' float32. Behind a radio, the bytes
the hub carried are the ones the Monte Carlo engine counts from the wire layout.
"""

from __future__ import annotations

import dataclasses
import json
import signal
from pathlib import Path

import pytest

from fleettrack.core.types import FaultKind, VerdictState
from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.launcher import Fleet, FleetSpec, free_base_port
from fleettrack.mavlink.framing import DIALECT_MODULE
from fleettrack.rules.lagsum import wire as lagsum_wire
from fleettrack.scenario import load_scenario
from fleettrack.tlog.reader import iter_tlog
from tests.fleet_helpers import fly_to_the_end, record_and_score
from tests.test_relay_live import _same_as_run_0

ROOT = Path(__file__).resolve().parents[1]

pytestmark = [pytest.mark.fleet, pytest.mark.timeout(300)]


def _scenario(tmp_path: Path, src: str, name: str, duration_s: float, score_from_s: float,
              extra: str = "", faults_from_s: float = 20.0, drop_cn: bool = False,
              fusion: str = "", rounds: int = 0) -> Path:
    text = (ROOT / "scenarios" / src).read_text()
    if drop_cn:  # a direct fleet's network would cut that link, not the hub
        cn = '[[faults]]\ntype = "cn"\nuavs = [3, 4]\nstart_s = 20.0\n'
        assert cn in text
        text = text.replace(cn, "")
    text = text.replace("duration_s = 120.0", f"duration_s = {duration_s}")
    text = text.replace("score_from_s = 20.0", f"score_from_s = {score_from_s}")
    text = text.replace("start_s = 20.0", f"start_s = {faults_from_s}")
    text = text.replace('rule = "icf"', 'rule = "lagsum"' + fusion)
    if rounds:
        assert "iterations = 3" in text
        text = text.replace("iterations = 3", f"iterations = {rounds}")
    path = tmp_path / f"{name}.toml"
    path.write_text(text.replace(f'name = "{src[:-5]}"', f'name = "{name}"') + extra)
    sc = load_scenario(path)
    assert sc.fusion.rule == "lagsum" and sc.duration_s == duration_s
    return path


def _spec(scenario: Path, out: Path, **kw) -> FleetSpec:
    n = load_scenario(scenario).n_uavs
    return FleetSpec(scenario=scenario, n=n, out_dir=out, base_port=free_base_port(n),
                     gcs=None, mqtt_url=None, **kw)


def _counters(out: Path, n: int) -> list[dict]:
    stats = [json.loads((out / f"uav{i}-stats.json").read_text()) for i in range(1, n + 1)]
    for i, st in enumerate(stats, 1):
        assert st["codec"]["bad_value"] == 0 and st["internal_errors"] == 0, (i, st)
        assert st["counters"].get("lagsum_malformed", 0) == 0, (i, st["counters"])
        assert st["counters"].get("rejected", 0) == 0, (i, st["counters"])
    return [st["counters"] for st in stats]


def test_lagsum_flies_the_papers_faults_with_link_loss_as_in_the_core(tmp_path: Path) -> None:
    """CN 3-4 and LOC 5 from 6 s, 5 % random loss on every link, lockstep: every
    follower's RMSE is its Monte Carlo run 0's; lagsum messages were lost whole (drops,
    never incomplete messages), and the tlog holds every part the hub received."""
    scenario = _scenario(tmp_path, "paper.toml", "paper-lagsum", 14.0, 4.0,
                         extra="\n[links]\nloss_p = 0.05\n", faults_from_s=6.0)
    out = tmp_path / "run"
    sim = fly_to_the_end(_spec(scenario, out, speed=10.0), timeout_s=240.0)
    run, score = record_and_score(out)
    _same_as_run_0(scenario, out, score, sim)
    steps = 140
    assert sim["drops"].get("loss", 0) > 8 * 2 * steps * 0.05 * 0.5, sim["drops"]
    detected = {(r, k, p) for _t, r, k, st, _s, p in run.verdicts
                if st is VerdictState.DETECTED and k in (FaultKind.CN, FaultKind.LOC)}
    assert (5, FaultKind.LOC, 0) in detected, detected
    parts = sum(1 for rec in iter_tlog(out / "run.tlog", dialect=DIALECT_MODULE)
                if rec.ok and rec.msg.get_msgId() == lagsum_wire.MSG_FLEET_LAGSUM)
    assert parts == sim["received"]["FLEET_LAGSUM"] >= 8 * 3 * steps * 0.9
    assert "FLEET_RELAY" not in sim["received"]
    assert sim["relay_parts"] == {}, sim["relay_parts"]  # every message came whole
    for c in _counters(out, 8):
        assert c.get("lagsum_incomplete", 0) == 0 and c["neighbour_messages"] > 0, c
    # fed back through fresh cores (lagsum messages reassembled from the tlog's parts), the
    # run is reproduced exactly: what was delivered, fused as the core fuses it
    from tools.rerun import rerun
    again = rerun(out / "run.tlog")
    assert again.identical, [(f.uav, f.verdict, f.why) for f in again.followers]
    assert all(f.messages_compared > 0 for f in again.followers)


RADIO = """
[radio]
capacity_bps = 200000
share = "neighbours"
"""
"""A third of 200 kbit/s each: a lagsum round message of the ring's two-step window
(81 bytes) takes about 10 ms, and a final (136 bytes) about 16 ms, of a round's 25 ms
slot."""


@pytest.mark.parametrize("capped", [False, True])
def test_a_lagsum_fleet_sends_the_bytes_its_monte_carlo_run_counts(tmp_path: Path,
                                                                   capped: bool) -> None:
    """Behind a radio: the bytes each follower sent, as the hub carried them and as the
    recorder's tlog counts them, are the Monte Carlo engine's count from the wire layout,
    and so are its late and dropped messages and every follower's RMSE. Capped: one round
    a step (a window of 3) capped at 2 steps (`fusion.lags`)."""
    scenario = _scenario(tmp_path, "nominal.toml", "radio-lagsum", 8.0, 4.0, extra=RADIO,
                         fusion="\nlags = 2" if capped else "", rounds=1 if capped else 0)
    sc = load_scenario(scenario)
    if capped:
        assert (sc.fusion.rounds, sc.fusion.lags) == (1, 2)
    out = tmp_path / "run"
    sim = fly_to_the_end(_spec(scenario, out, speed=10.0), timeout_s=240.0)
    _, score = record_and_score(out)
    offline = evaluate(dataclasses.replace(sc), 1, sc.seed)
    mc, live = offline["radio"], sim["radio"]
    assert live["late"] == mc["late"] and live["queue_drops"] == mc["queue_drops"]
    for i in range(1, sc.n_uavs + 1):
        hub = live["bytes_per_s_per_follower"][str(i)]
        assert hub == score["bytes"]["bytes_per_s_per_follower"][str(i)] > 0
    total = sum(live["bytes_per_s_per_follower"].values()) / sc.n_uavs
    assert total == pytest.approx(mc["bytes_per_s_per_follower"]["mean"], rel=1e-12)
    assert score["bytes"]["bytes_per_follower_per_step"] == pytest.approx(
        mc["bytes_per_follower_per_step"], rel=1e-12)
    rmse = {u["id"]: u["rmse_estimate_m"] for u in score["uavs"]}
    for u in offline["uavs"]:
        assert rmse[u["id"]] == pytest.approx(u["rmse_estimate_m"], rel=1e-3)
    _counters(out, sc.n_uavs)


def test_a_direct_lagsum_fleet_equals_its_monte_carlo_run(tmp_path: Path) -> None:
    """`--links direct`: the companions send their FLEET_LAGSUM parts to each other, the
    hub forwards nothing, and every follower is its Monte Carlo run 0."""
    scenario = _scenario(tmp_path, "paper.toml", "paper-lagsum-direct", 12.0, 4.0,
                         faults_from_s=6.0, drop_cn=True)
    out = tmp_path / "run"
    sim = fly_to_the_end(_spec(scenario, out, speed=10.0, links="direct"), timeout_s=240.0)
    _, score = record_and_score(out)
    assert sim["links_kind"] == "direct" and sim["forwarded"] == 0
    assert "FLEET_LAGSUM" not in sim["received"]  # only the finals reach the recorder
    _same_as_run_0(scenario, out, score, sim)
    for c in _counters(out, 8):
        assert c["neighbour_bytes"] > 0 and c["neighbour_messages"] > 0, c


def test_a_free_running_lagsum_fleet_tracks(tmp_path: Path) -> None:
    """Free-running companions on plain autopilots (each steps on GPS time from its own,
    docs/clocks.md; no barrier): lagsum messages arrive when they do and are fused in
    their round or delay what a follower knows; every follower tracks within 25 % of its
    lockstep Monte Carlo figure."""
    scenario = _scenario(tmp_path, "paper.toml", "paper-lagsum-free", 10.0, 4.0,
                         faults_from_s=100.0)
    sc = load_scenario(scenario)
    out = tmp_path / "run"
    fleet = Fleet(_spec(scenario, out, speed=1.0, lockstep=False, extra_sim_args=("--plain",),
                        extra_companion_args=("--clock", "free", "--land-timeout", "1")))
    try:
        fleet.start()
        assert fleet.wait(timeout_s=120.0) == 0, (out / "sim.log").read_text()[-3000:]
        for p in fleet.companions.values():  # free companions fly on until told to stop
            p.send_signal(signal.SIGTERM)
        codes = {i: p.wait(timeout=30) for i, p in fleet.companions.items()}
    finally:
        fleet.stop()
    assert codes == {i: 0 for i in range(1, 9)}, (out / "uav1.log").read_text()[-3000:]
    sim = json.loads((out / "sim-stats.json").read_text())
    assert sim["finished"] and sim["missing"] == [], sim
    _, score = record_and_score(out)
    assert sim["received"]["FLEET_LAGSUM"] > 0
    offline = {u["id"]: u["rmse_estimate_m"]
               for u in evaluate(dataclasses.replace(sc), 1, sc.seed)["uavs"]}
    rmse = {u["id"]: u["rmse_estimate_m"] for u in score["uavs"]}
    assert sorted(rmse) == sorted(offline)
    ratios = [rmse[i] / offline[i] for i in offline]
    print(f"free-running lagsum / Monte Carlo run 0: {min(ratios):.3f} .. {max(ratios):.3f}")
    for i, want in offline.items():
        assert rmse[i] <= 1.25 * want, (i, rmse, offline)
    for c in _counters(out, 8):
        assert c["neighbour_messages"] > 0, c
