"""Many targets live by relaying scans (fusion.rule "relay"): the FLEET_SCAN_RELAY wire,
the companion's protocol, and a lockstep flight over real UDP that gives the tracks of
the in-process `ScanRelayFleet` on the same draws."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from companion.mtrelay import RelayTracking
from companion.mttracking import Parts, tracking_of
from fleettrack.core.multitarget.scanrelay import RelayedScan, ScanMessage
from fleettrack.core.multitarget.types import Scan
from fleettrack.evaluation.mtfleet import TrackFaults, fault_study, fleet_rule
from fleettrack.evaluation.mtrun import load_targets_run, score_targets_run
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids, scanrelay_wire
from fleettrack.scenario import ScenarioError, load_scenario
from fleettrack.scenario.checks import check_live
from fleettrack.sim.scans import TargetScans
from tests.fleet_helpers import fleet_spec, fly_to_the_end

ROOT = Path(__file__).resolve().parents[1]
MTU = 280


def _scenario(tmp_path: Path, uavs: int = 4, duration_s: float = 12.0) -> Path:
    text = (ROOT / "scenarios" / "williams15.toml").read_text()
    assert 'rule = "relay"' in text
    text = text.replace("uavs = 8", f"uavs = {uavs}").replace(
        "duration_s = 81.0", f"duration_s = {duration_s}").replace(
        'name = "williams15"', 'name = "mtrelay"')
    path = tmp_path / "mtrelay.toml"
    path.write_text(text)
    return path


def _wired(msgs: list, system: int) -> list:
    tx = mc.Codec(system, ids.COMPANION_COMPONENT)
    rx = mc.Codec(ids.GROUND_SYSTEM, ids.COMPANION_COMPONENT)
    raws = [tx.encode(m) for m in msgs]
    assert all(len(r) <= MTU for r in raws)
    return rx.decode(b"".join(raws))


def _scan_of(origin: int, t_s: float, z: np.ndarray, var: float) -> Scan:
    return Scan(t_s, z, var * np.eye(2), 0.9, 1e-4)


def test_a_round_message_of_scans_round_trips_in_parts_within_the_mtu() -> None:
    rng = np.random.default_rng(5)
    scans = tuple(RelayedScan(o, Scan(t, rng.uniform(0, 300, (m, 2)), 4.0 * np.eye(2), 0.9,
                                      1e-4))
                  for o, t, m in ((2, 3.0, 0), (1, 3.0, 27), (4, 2.0, 53)))
    msg = ScanMessage(3, 3.0, 1, scans, (4,))
    parts = scanrelay_wire.scan_message_msgs(msg)
    assert len(parts) == 1 + 2 + 3
    back = scanrelay_wire.scan_message_from_parts(_wired(parts, 3), 4, _scan_of)
    assert (back.uav, back.t_s, back.stage, back.isolated) == (3, 3.0, 1, (4,))
    assert [(r.origin, r.t_s) for r in back.scans] == [(2, 3.0), (1, 3.0), (4, 2.0)]
    for a, b in zip(scans, back.scans, strict=True):
        np.testing.assert_allclose(b.scan.z, a.scan.z, atol=1e-4)  # float32 on the wire
        assert b.scan.R[0, 0] == 4.0
    empty = scanrelay_wire.scan_message_from_parts(
        _wired(scanrelay_wire.scan_message_msgs(ScanMessage(2, 1.0, 0, ())), 2), 4, _scan_of)
    assert empty.scans == () and empty.isolated == ()


def test_a_malformed_scan_message_is_counted_and_dropped(tmp_path: Path) -> None:
    sc = load_scenario(_scenario(tmp_path))
    z = np.array([[1.0, 2.0], [3.0, 4.0]])
    parts = scanrelay_wire.scan_message_msgs(ScanMessage(
        1, 0.0, 0, (RelayedScan(7, Scan(0.0, z, 4.0 * np.eye(2), 0.9, 1e-4)),)))
    me = RelayTracking(sc, 2, False)
    assert [me.neighbour(m, 0.0) for m in _wired(parts, 1)] == [False]
    assert me.counters["scans_malformed"] == 1  # a scan of follower 7, in a fleet of 4
    bad = scanrelay_wire.scan_message_msgs(ScanMessage(
        1, 0.0, 0, (RelayedScan(1, Scan(0.0, z, 4.0 * np.eye(2), 0.9, 1e-4)),)))
    bad[0].east[0] = float("nan")
    rx = mc.Codec(ids.GROUND_SYSTEM, ids.COMPANION_COMPONENT)
    assert rx.decode(mc.Codec(1, ids.COMPANION_COMPONENT).encode(bad[0])) == []
    assert rx.counters.bad_value == 1


def test_the_live_check_takes_relay_and_picks_its_protocol(tmp_path: Path) -> None:
    sc = load_scenario(_scenario(tmp_path))
    check_live(sc)
    assert tracking_of(sc) is RelayTracking
    wide = tmp_path / "wide.toml"
    wide.write_text(_scenario(tmp_path).read_text().replace("uavs = 4", "uavs = 65"))
    with pytest.raises(ScenarioError, match="fleet.uavs: the relay of scans flies at most 64"):
        check_live(load_scenario(wide))
    other = tmp_path / "other.toml"
    other.write_text(_scenario(tmp_path).read_text().replace('rule = "relay"',
                                                            'rule = "lagsum"'))
    with pytest.raises(ScenarioError, match="fusion.rule: the live fleet flies"):
        check_live(load_scenario(other))


def _in_process(sc, steps: int) -> list[list]:
    """Each step's tracks of each follower of the in-process relay fleet."""
    scans = TargetScans(sc, sc.seed)
    fleet = fleet_rule()(sc, [])
    out = []
    for k in range(steps):
        t_s = float(scans.world.truth.t_s[k])
        out.append(fleet.step(t_s, [scans.world.scan(0, k, i) for i in range(sc.n_uavs)]))
    return out


def test_the_protocols_wired_to_each_other_give_the_in_process_tracks(
        tmp_path: Path) -> None:
    """Four followers' protocols through the real codec (the hub's job done here): the
    same track ids every step as the in-process fleet, positions to float32."""
    sc = load_scenario(_scenario(tmp_path, duration_s=8.0))
    scans = TargetScans(sc, sc.seed)
    fleet = {u: RelayTracking(sc, u, False) for u in range(1, sc.n_uavs + 1)}
    expected = _in_process(sc, scans.steps)
    for k in range(scans.steps):
        t_s = float(scans.world.truth.t_s[k])
        for u, f in fleet.items():
            for m in _wired(scans.scan_msgs(k, u), u):
                f.detections(m)
        for f in fleet.values():
            f.tick(t_s, float(k))
        published: dict[int, tuple] = {}
        for _ in range(sc.fusion.iterations + 1):
            outs = {u: [o for o in f.drain() if isinstance(o, Parts)] for u, f in fleet.items()}
            for u, parts in outs.items():
                for p in parts:
                    if p.final:
                        published[u] = p.tracks
                        continue
                    wired = _wired(p.msgs, u)
                    for j, g in fleet.items():
                        if j != u:
                            for m in wired:
                                g.neighbour(m, 0.0)
            for f in fleet.values():
                f.pump()
        assert sorted(published) == list(fleet)
        for u in fleet:
            got, want = published[u], expected[k][u - 1]
            assert [t.track_id for t in got] == [t.track_id for t in want]
            for a, b in zip(got, want, strict=True):
                np.testing.assert_allclose(a.x, b.x, atol=1e-3)
    assert all(f.counters["scans_malformed"] == 0 for f in fleet.values())


@pytest.mark.io
@pytest.mark.fleet
@pytest.mark.timeout(180)
def test_a_relay_fleet_flies_as_its_in_process_fleet(tmp_path: Path) -> None:
    """Four companions and the simulator over loopback UDP, lockstep at x10: every
    follower publishes every step, and the live GOSPA of each equals the in-process relay
    fleet's on the same draws (float32 on the wire: 1e-6)."""
    path = _scenario(tmp_path)
    out = tmp_path / "run"
    sim = fly_to_the_end(fleet_spec(out, path, duration_s=12.0, speed=10.0), timeout_s=150.0)
    sc = load_scenario(path)
    live = score_targets_run(load_targets_run(out / "run.tlog"))
    assert live["steps"] == sc.steps and live["malformed_sets"] == 0
    assert all(f["steps_published"] == sc.steps for f in live["per_follower"])
    rms = fault_study(sc, 1, sc.seed, TrackFaults())["rms_gospa_per_follower"]["faulty"]
    # a machine starved long enough for the simulator's barrier to time out cuts that
    # step's rounds (the lockstep's guard): then only close, else the same to float32
    cut = sim["barrier_timeouts"] + sum(
        json.loads((out / f"uav{i}-stats.json").read_text())["counters"].get(k, 0)
        for i in range(1, 5) for k in ("rounds_cut", "rounds_timed_out"))
    np.testing.assert_allclose([f["rms_gospa"] for f in live["per_follower"]], rms,
                               rtol=0.05 if cut else 1e-6)
    stats = json.loads((out / "uav1-stats.json").read_text())["counters"]
    assert stats["published"] == sc.steps and stats.get("scans_malformed", 0) == 0
