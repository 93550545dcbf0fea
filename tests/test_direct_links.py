"""Direct neighbour links: the fleet file, the links told by arrivals, the simulator's
direct hub, a round message that comes before its step, and real fleets flown with
`--links direct` (no message forwarded by the simulator, the run scored from its tlog,
the same figures as the hub's fleet)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from companion.tracking import Emit, Tracking
from fleettrack.core.arrivals import ArrivalLinks
from fleettrack.core.link import LiveFaults
from fleettrack.core.topology import TopologySpec, build
from fleettrack.core.types import FINAL_STAGE
from fleettrack.fleetfile import (
    FleetFileError,
    fleet_text,
    load_fleet_file,
    loopback_fleet,
    parse_fleet,
)
from fleettrack.ports import PortPlan
from fleettrack.scenario import load_scenario
from fleettrack.sim.hub import HUBS, DirectHub
from tests.fleet_helpers import fleet_spec, fly_to_the_end, record_and_score

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"

GOOD = """
[recorder]
host = "127.0.0.1"
port = 15000

[[member]]
id = 1
host = "10.77.0.1"
port = 15021

[[member]]
id = 2
host = "uav2.local"
port = 15022

[[member]]
id = 3
host = "fd00::3"
port = 15023
"""


def _member(uav: int, host: str = "10.0.0.1", port: int = 15020) -> dict:
    return {"id": uav, "host": host, "port": port + uav}


# -- the fleet file -----------------------------------------------------------------------


def test_fleet_file_reads_every_member_and_the_recorder(tmp_path: Path) -> None:
    path = tmp_path / "fleet.toml"
    path.write_text(GOOD)
    fleet = load_fleet_file(path, 3)
    assert fleet.members == {1: ("10.77.0.1", 15021), 2: ("uav2.local", 15022),
                             3: ("fd00::3", 15023)}
    assert fleet.recorder == ("127.0.0.1", 15000)
    assert fleet.address(2) == ("uav2.local", 15022)
    with pytest.raises(FleetFileError, match="no \\[\\[member\\]\\] with id = 4"):
        fleet.address(4)


def test_the_loopback_fleet_file_is_the_port_plan_and_reads_back(tmp_path: Path) -> None:
    plan = PortPlan(21000)
    fleet = loopback_fleet(plan, 12)
    path = tmp_path / "fleet.toml"
    path.write_text(fleet_text(fleet))
    back = load_fleet_file(path, 12)
    assert back == fleet
    assert back.members[3] == ("127.0.0.1", plan.companion(3))
    assert back.members[12] == ("127.0.0.1", plan.companion(12))
    assert back.recorder == ("127.0.0.1", plan.hub)


@pytest.mark.parametrize(("doc", "n", "message"), [
    ({"member": [_member(1), _member(2), _member(9)]}, 3,
     r"fleet\.toml: \[\[member\]\] #3: id 9 is outside the scenario's fleet 1\.\.3$"),
    ({"member": [_member(1), _member(2), _member(2, port=16000)]}, 3,
     r"member 2: duplicate id"),
    ({"member": [_member(1), _member(2), {"id": 3, "host": "10.0.0.1", "port": 15021}]}, 3,
     r"member 3: address 10\.0\.0\.1:15021 is already member 1's"),
    ({"member": [_member(1), _member(2), {"id": 3, "host": "bad host!", "port": 1}]}, 3,
     r"member 3: host 'bad host!' is neither an IP address nor a host name"),
    ({"member": [_member(1), _member(2), {"id": 3, "host": "999.1.1.1", "port": 1}]}, 3,
     r"member 3: host '999\.1\.1\.1' is neither"),
    ({"member": [_member(1), _member(2), {"id": 3, "host": "10.0.0.3", "port": 70000}]}, 3,
     r"member 3: port must be an integer 1\.\.65535, got 70000"),
    ({"member": [_member(1), _member(2), {"id": 3, "host": "10.0.0.3", "port": "15023"}]}, 3,
     r"member 3: port must be an integer"),
    ({"member": [_member(1), _member(3)]}, 3, r"no \[\[member\]\] for follower 2"),
    ({"member": [_member(1), {"id": 2, "host": "h", "port": 2, "ip": "x"}]}, 2,
     r"#2: unknown key 'ip' \(allowed: host, id, port\)"),
    ({"member": [_member(1), {"id": 2, "host": "h"}]}, 2, r"#2: missing 'port'"),
    ({"member": [_member(1), {"id": True, "host": "h", "port": 2}]}, 2,
     r"id must be an integer, got True"),
    ({"members": [_member(1)]}, 1, r"unknown table 'members'"),
    ({}, 1, r"no \[\[member\]\] entries"),
    ({"member": [_member(1)], "recorder": {"host": "10.0.0.1", "port": 15021}}, 1,
     r"\[recorder\]: address 10\.0\.0\.1:15021 is already member 1's"),
    ({"member": [_member(1)], "recorder": {"host": "10.0.0.9"}}, 1,
     r"\[recorder\]: missing 'port'"),
])
def test_fleet_file_errors_name_the_entry_and_the_fix(doc: dict, n: int, message: str) -> None:
    with pytest.raises(FleetFileError, match=message) as err:
        parse_fleet(doc, n, "fleet.toml")
    assert "\n" not in str(err.value)


def test_fleet_file_that_is_not_toml_or_not_there(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[[member]\nid = 1\n")
    with pytest.raises(FleetFileError, match="bad.toml is not valid TOML"):
        load_fleet_file(bad, 1)
    with pytest.raises(FleetFileError, match="cannot read fleet file .*absent.toml"):
        load_fleet_file(tmp_path / "absent.toml", 1)


@pytest.mark.io
def test_companion_refuses_a_bad_fleet_file_in_one_line_before_binding(tmp_path: Path
                                                                       ) -> None:
    bad = tmp_path / "fleet.toml"
    bad.write_text(fleet_text(loopback_fleet(PortPlan(21000), 7)))  # the paper flies 8
    cmd = [sys.executable, "-m", "companion", "--id", "3", "--scenario", str(PAPER)]
    p = subprocess.run(cmd + ["--links", "direct", "--fleet-file", str(bad)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines() == [
        f"error: {bad}: no [[member]] for follower 8 (the scenario flies 1..8)"]
    p = subprocess.run(cmd + ["--links", "direct"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and "--links direct needs --fleet-file TOML" in p.stderr


@pytest.mark.io
def test_simulator_refuses_a_fleet_file_whose_recorder_is_not_its_hub(tmp_path: Path
                                                                      ) -> None:
    path = tmp_path / "fleet.toml"
    path.write_text(fleet_text(loopback_fleet(PortPlan(21000), 8)))
    cmd = [sys.executable, "-m", "sim", "--scenario", str(PAPER), "--out", str(tmp_path),
           "--gcs", "none", "--fleet-file", str(path)]
    p = subprocess.run(cmd + ["--links", "direct", "--base-port", "22000"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines() == [
        f"error: {path}: [recorder] port 21000 is not this simulator's hub port 22000 "
        "(--base-port)"]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--fleet-file is for --links direct" in p.stderr


# -- who is in force, from arrivals -----------------------------------------------------


def test_links_in_force_are_the_neighbours_heard_within_the_timeout() -> None:
    slots = build(TopologySpec("ring-k", k=2), 8)
    links = ArrivalLinks(slots, 1, timeout_s=0.5)
    assert links.in_force(1.0) == {}  # nobody heard yet: a fleet of one
    links.heard(2, 0.9)
    links.heard(8, 0.4)
    links.heard(5, 1.0)  # not a slot neighbour of 1: ignored
    links.heard(2, 0.2)  # an older message says nothing new
    assert links.in_force(1.0) == {2: 4}  # slot degree 4; 8 silent for 0.6 s
    links.heard(8, 1.0)
    assert list(links.in_force(1.1)) == [8, 2]  # slot order (ring distance, left first)
    assert links.in_force(2.0) == {}
    with pytest.raises(ValueError, match="timeout_s must be > 0"):
        ArrivalLinks(slots, 1, timeout_s=0.0)


# -- a round message before its step (a neighbour's tick came first) --------------------


def test_a_round_message_that_comes_before_its_step_is_fused_at_it() -> None:
    sc = load_scenario(PAPER)
    a, b, c = (Tracking(sc, uav, free=False) for uav in (1, 2, 3))
    for tr in (a, c):
        tr.tick(0.1, 0.0)
    first = [o.message for tr in (a, c) for o in tr.drain() if isinstance(o, Emit)]
    assert [m.stage for m in first] == [0, 0]
    for m in first:  # both of 2's neighbours, before 2's own tick
        b.estimate(m, 0.001)
    assert b.counters["held_early"] == 2
    b.tick(0.1, 0.002)
    out = b.drain()
    emits = [o.message for o in out if isinstance(o, Emit)]
    # round 0 complete at once (both inputs held): its own first message and round 1's
    assert [m.stage for m in emits] == [0, 1], out
    assert b.follower.counters.messages_stale == 0


def test_a_message_of_a_step_long_past_is_not_held() -> None:
    sc = load_scenario(PAPER)
    a, b = Tracking(sc, 1, free=False), Tracking(sc, 2, free=False)
    a.tick(0.1, 0.0)
    old = next(o.message for o in a.drain() if isinstance(o, Emit))
    for k in range(1, 5):
        b.tick(round(0.1 * k, 1), 0.01 * k)
        b.drain()
    b.estimate(old, 0.1)
    assert b.counters["held_early"] == 0
    assert b.follower.counters.messages_stale == 1


# -- the simulator's hub of a direct fleet ----------------------------------------------


def test_the_direct_hub_forwards_nothing_and_keeps_the_barrier_on_the_finals() -> None:
    from fleettrack.scenario.world import generate

    sc = load_scenario(PAPER)
    hub = HUBS["direct"].for_run(sc, generate(sc, 1, sc.seed).link_ok[0], 1, LiveFaults())
    assert isinstance(hub, DirectHub)
    for i in range(1, 9):
        assert hub.join(i, 0.0)
    hub.begin_step(0)  # the step at t = dt
    assert hub.links(1) is None and not hub.tells_lockstep(1)
    t_us = 100_000
    assert hub.route(1, 1, 0, t_us, b"round", 0.1) == []  # a round message: nowhere
    assert hub.route(2, 3, FINAL_STAGE, t_us, b"final", 0.1) is None  # foreign
    assert hub.route_part(1, object(), b"part", 0.1) == []
    for i in range(1, 8):
        assert hub.route(i, i, FINAL_STAGE, t_us, b"final", 0.1) == []
        assert not hub.complete
    assert hub.route(8, 8, FINAL_STAGE, t_us, b"final", 0.1) == []
    assert hub.complete and hub.end_step() == []
    assert hub.forwarded == 0
    assert hub.drops == {"not_forwarded": 2, "foreign": 1}


# -- real fleets -------------------------------------------------------------------------


def _scenario(tmp_path: Path, rule: str, duration_s: float) -> Path:
    """paper.toml without its CN fault (a hub cuts that link; a direct fleet's network
    would), its LOC at 20 s kept, scored from 5 s."""
    text = PAPER.read_text()
    cn = '[[faults]]\ntype = "cn"\nuavs = [3, 4]\nstart_s = 20.0\n'
    assert cn in text
    text = text.replace(cn, "").replace('rule = "icf"', f'rule = "{rule}"')
    text = text.replace("score_from_s = 20.0", "score_from_s = 5.0")
    text = text.replace("duration_s = 120.0", f"duration_s = {duration_s}")
    path = tmp_path / f"paper-{rule}.toml"
    path.write_text(text)
    return path


def _cut(out: Path, sim: dict) -> int:
    """Rounds a timer ended (a machine starved of CPU), not the arrival of every input."""
    cut = sim["barrier_timeouts"]
    for path in out.glob("uav*-stats.json"):
        c = json.loads(path.read_text())["counters"]
        cut += c.get("rounds_timed_out", 0) + c.get("rounds_cut", 0)
    return int(cut)


def _fly(scenario: Path, out: Path, links: str) -> tuple[dict, dict]:
    sim = fly_to_the_end(fleet_spec(out, scenario=scenario, duration_s=None, links=links),
                         timeout_s=180.0)
    _, score = record_and_score(out)
    assert sim["links_kind"] == links
    assert score["missing"] == [] and len(score["uavs"]) == 8
    return sim, score


def _rmse(score: dict) -> dict[int, float]:
    return {u["id"]: u["rmse_estimate_m"] for u in score["uavs"]}


@pytest.mark.fleet
@pytest.mark.timeout(400)
def test_a_direct_fleet_of_eight_flies_as_the_hub_fleet_does(tmp_path: Path) -> None:
    scenario = _scenario(tmp_path, "icf", 22.0)
    sim, score = _fly(scenario, tmp_path / "direct", "direct")
    assert sim["forwarded"] == 0 and "FLEET_SYNC" not in sim["sent"]
    assert "FLEET_LINKS" not in sim["sent"]
    assert (tmp_path / "direct" / "fleet.toml").exists()
    loc = [f for f in score["fdi"]["faults"] if f["kind"] == "LOC"]
    assert loc and loc[0]["detected_within_1s_fraction"] == 1.0, score["fdi"]
    for i in range(1, 9):
        c = json.loads((tmp_path / "direct" / f"uav{i}-stats.json").read_text())["counters"]
        assert c["neighbour_bytes"] > 0 and c["published"] == 220
    hub_sim, hub = _fly(scenario, tmp_path / "hub", "hub")
    assert hub_sim["forwarded"] > 0
    cut = _cut(tmp_path / "direct", sim) + _cut(tmp_path / "hub", hub_sim)
    rel = 1e-9 if cut == 0 else 0.05  # no round cut: the same fusion, message for message
    assert score["mean"]["rmse_estimate_m"] == pytest.approx(
        hub["mean"]["rmse_estimate_m"], rel=rel)
    assert _rmse(score) == pytest.approx(_rmse(hub), rel=2 * rel)


@pytest.mark.fleet
@pytest.mark.timeout(300)
def test_a_direct_relay_fleet_equals_its_monte_carlo_run(tmp_path: Path) -> None:
    import dataclasses

    from fleettrack.evaluation.montecarlo import evaluate

    scenario = _scenario(tmp_path, "relay", 15.0)
    sim, score = _fly(scenario, tmp_path / "relay", "direct")
    assert sim["forwarded"] == 0 and sim["relay_parts"] == {}
    sc = load_scenario(scenario)
    offline = {u["id"]: u["rmse_estimate_m"] for u in evaluate(dataclasses.replace(sc), 1,
                                                               sc.seed)["uavs"]}
    rel = 1e-3 if _cut(tmp_path / "relay", sim) == 0 else 0.05  # the wire's rounding
    assert _rmse(score) == pytest.approx(offline, rel=rel)


def test_a_direct_fleet_is_told_its_scenarios_link_faults_are_not_applied(tmp_path: Path
                                                                          ) -> None:
    from fleettrack.launch_checks import check_spec, direct_link_warning
    from fleettrack.launcher import FleetSpec

    paper = load_scenario(PAPER)
    text = direct_link_warning(paper)
    assert text is not None and "its cn faults" in text and "\n" not in text
    assert direct_link_warning(load_scenario(_scenario(tmp_path, "icf", 10.0))) is None
    spec = FleetSpec(scenario=PAPER, n=8, out_dir=tmp_path / "run", gcs=None, links="direct")
    assert text in check_spec(spec, paper)
    assert text not in check_spec(FleetSpec(scenario=PAPER, n=8, out_dir=tmp_path / "run",
                                            gcs=None), paper)
    with pytest.raises(ValueError, match="--links must be hub or direct, got 'mesh'"):
        check_spec(FleetSpec(scenario=PAPER, n=8, out_dir=tmp_path, links="mesh"), paper)


@pytest.mark.io
def test_direct_links_send_each_round_to_the_slot_neighbours_and_finals_to_the_recorder(
        ) -> None:
    import collections

    from companion.transport import DirectLinks
    from fleettrack.runtime import run_async

    sc = load_scenario(PAPER)
    fleet = loopback_fleet(PortPlan(21000), 8)
    counters: collections.Counter[str] = collections.Counter()
    links = DirectLinks(fleet, 1, sc.graph, sc.dt_s, counters)
    assert links.local == ("127.0.0.1", 21021) and links.neighbours == (8, 2)
    sent: list[tuple[bytes, tuple[str, int]]] = []
    run_async(links.open(lambda raw, addr: sent.append((raw, addr))))
    links.send_round([b"r0"], final=False)
    assert sent == [(b"r0", ("127.0.0.1", 21028)), (b"r0", ("127.0.0.1", 21022))]
    sent.clear()
    links.send_round([b"fin"], final=True)
    links.send_to_ground(b"hb")
    assert sent == [(b"fin", ("127.0.0.1", 21028)), (b"fin", ("127.0.0.1", 21022)),
                    (b"fin", ("127.0.0.1", 21000)), (b"hb", ("127.0.0.1", 21000))]
    assert counters == {"neighbour_bytes": 10, "ground_bytes": 5}
    assert links.neighbours_in_force(1.0) is None  # a ring: the slot graph, always
