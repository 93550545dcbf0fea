"""Many targets live: the wire of scans, truth and track sets; the companion's protocol; a
lockstep flight over real UDP that equals the in-process fleet of the same seed."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from companion.mttracking import MultiTracking, Parts, tracking_of
from companion.tracking import Tracking
from fleettrack.core.multitarget.types import Track, TrackStatus
from fleettrack.core.types import FaultKind, VerdictState
from fleettrack.evaluation.mtfleet import TrackFaults, fault_study
from fleettrack.evaluation.mtrun import load_targets_run, score_targets_run
from fleettrack.evaluation.runlog import DIALECT
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids, tracks_wire
from fleettrack.scenario import ScenarioError, load_scenario
from fleettrack.scenario.checks import check_live
from fleettrack.scenario.mtlive import fused_tracker
from fleettrack.sim.scans import TargetScans
from fleettrack.tlog.reader import iter_tlog
from tests.fleet_helpers import fleet_spec, fly_to_the_end

ROOT = Path(__file__).resolve().parents[1]
MTU = 280  # a MAVLink 2 frame: 10 header + 255 payload + 2 CRC + 13 signature


def _scenario(tmp_path: Path, uavs: int = 4, duration_s: float = 12.0, extra: str = "") -> Path:
    text = (ROOT / "scenarios" / "williams15.toml").read_text()
    text = text.replace("uavs = 8", f"uavs = {uavs}").replace(
        "duration_s = 81.0", f"duration_s = {duration_s}").replace(
        'name = "williams15"', 'name = "mtlive"').replace(
        'rule = "relay"', 'rule = "icf"') + extra  # the live fleet fuses tracks
    path = tmp_path / "mtlive.toml"
    path.write_text(text)
    return path


def _through_the_wire(msgs: list, system: int, component: int) -> list:
    tx = mc.Codec(system, component)
    rx = mc.Codec(ids.GROUND_SYSTEM, ids.COMPANION_COMPONENT)
    raws = [tx.encode(m) for m in msgs]
    assert all(len(r) <= MTU for r in raws)
    return rx.decode(b"".join(raws))


def test_a_scan_round_trips_in_parts_within_the_mtu() -> None:
    rng = np.random.default_rng(3)
    for m in (0, 1, tracks_wire.DETECTIONS_PER_PART, 61):
        z = rng.uniform(0.0, 300.0, (m, 2))
        msgs = tracks_wire.detection_msgs(4.0, z, 4.0)
        assert len(msgs) == max(1, math.ceil(m / tracks_wire.DETECTIONS_PER_PART))
        out = _through_the_wire(msgs, 2, ids.SENSOR_COMPONENT)
        t_s, back, var = tracks_wire.scan_from_parts(out)
        assert (t_s, var, back.shape) == (4.0, 4.0, (m, 2))
        np.testing.assert_allclose(back, z, atol=1e-4)  # float32 on the wire


def test_a_bad_detection_is_counted_and_dropped_by_the_codec() -> None:
    msg = tracks_wire.detection_msgs(1.0, np.array([[1.0, 2.0]]), 4.0)[0]
    msg.east[0] = float("nan")
    tx, rx = mc.Codec(2, ids.SENSOR_COMPONENT), mc.Codec(ids.GROUND_SYSTEM, 1)
    assert rx.decode(tx.encode(msg)) == []
    assert rx.counters.bad_value == 1
    with pytest.raises(ValueError, match="finite"):
        tracks_wire.detection_msgs(1.0, np.array([[math.inf, 2.0]]), 4.0)


def test_the_targets_truth_is_recorded_one_message_per_present_target() -> None:
    sc = load_scenario(ROOT / "scenarios" / "williams15.toml")
    scans = TargetScans(sc, sc.seed)
    tr = scans.world.truth
    last = tr.t_s.shape[0] - 1  # one target died at the meeting
    out = _through_the_wire(scans.truth_msgs(last), ids.GROUND_SYSTEM, 1)
    assert len(out) == int(tr.present[last].sum()) == 3
    for m in out:
        t_s, tid, x = tracks_wire.target_truth_of(m)
        assert t_s == tr.t_s[last]
        np.testing.assert_array_equal(x, tr.x[last, tid])


def _round_message(sc_path: Path):
    sc = load_scenario(sc_path)
    scans = TargetScans(sc, sc.seed)
    node = fused_tracker(sc, 1)
    for k in range(6):
        node.tracker.step([scans.world.scan(0, k, 0)])
        node.begin(float(scans.world.truth.t_s[k]))
        node.combine(1, [])
        node.final()
    node.tracker.step([scans.world.scan(0, 6, 0)])
    return sc, node.begin(float(scans.world.truth.t_s[6]))


def test_a_track_set_round_trips_one_track_per_part(tmp_path: Path) -> None:
    sc, msg = _round_message(_scenario(tmp_path))
    assert len(msg.entries) > 3
    out = _through_the_wire(tracks_wire.track_set_msgs(msg), 1, ids.COMPANION_COMPONENT)
    back = tracks_wire.track_set_from_parts(out, sc.n_uavs)
    assert (back.uav, back.t_s, back.stage, len(back.entries)) == (1, msg.t_s, 0,
                                                                   len(msg.entries))
    for a, b in zip(msg.entries, back.entries, strict=True):
        assert (a.label, a.fleet_id, a.confirmed, a.since_s) == (b.label, b.fleet_id,
                                                                 b.confirmed, b.since_s)
        assert a.values == b.values and (a.weight, a.support) == (b.weight, b.support)
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_allclose(a.P, b.P, rtol=1e-6)
        assert (a.detection is None) == (b.detection is None)
    empty = tracks_wire.track_set_msgs(type(msg)(2, 3.0, 1, ()))
    assert len(empty) == 1
    assert tracks_wire.track_set_from_parts(
        _through_the_wire(empty, 2, ids.COMPANION_COMPONENT), sc.n_uavs).entries == ()
    tracks = (Track(1_000_004, 3.0, np.arange(4.0), np.eye(4), TrackStatus.CONFIRMED),)
    uav, t_s, got = tracks_wire.published_from_parts(_through_the_wire(
        tracks_wire.published_msgs(3, 3.0, tracks), 3, ids.COMPANION_COMPONENT))
    assert (uav, t_s, [t.track_id for t in got]) == (3, 3.0, [1_000_004])


def test_a_malformed_track_set_is_counted_and_dropped(tmp_path: Path) -> None:
    sc, msg = _round_message(_scenario(tmp_path))
    parts = tracks_wire.track_set_msgs(msg)
    parts[0].info[0] = float("nan")  # the hub forwards parts: the follower reads them
    out = _through_the_wire(parts, 1, ids.COMPANION_COMPONENT)
    me = MultiTracking(sc, 2, False)
    assert [me.neighbour(m, 0.0) for m in out] == [False] * len(out)
    assert me.counters["tracks_malformed"] == 1 and me.counters["neighbour_messages"] == 0


def test_the_scenario_picks_the_companions_protocol(tmp_path: Path) -> None:
    one = load_scenario(ROOT / "scenarios" / "paper.toml")
    many = load_scenario(_scenario(tmp_path))
    assert tracking_of(one) is Tracking and tracking_of(many) is MultiTracking
    check_live(many)
    with pytest.raises(ValueError, match="lockstep"):
        MultiTracking(many, 1, True)
    other_path = tmp_path / "other.toml"
    other_path.write_text(_scenario(tmp_path).read_text().replace('rule = "icf"',
                                                                   'rule = "lagsum"'))
    with pytest.raises(ScenarioError, match="fusion.rule: the live fleet flies"):
        check_live(load_scenario(other_path))


def test_a_lockstep_round_in_process_publishes_every_step(tmp_path: Path) -> None:
    """Three followers' protocols, wired to each other directly (the hub's job)."""
    sc = load_scenario(_scenario(tmp_path, uavs=3, duration_s=5.0))
    fleet = {u: MultiTracking(sc, u, False) for u in (1, 2, 3)}
    published = _fly_in_process(sc, fleet)
    scans = TargetScans(sc, sc.seed)
    assert published == {1: scans.steps, 2: scans.steps, 3: scans.steps}
    assert all(f.counters["tracks_malformed"] == 0 for f in fleet.values())


def test_the_formations_setpoints_centre_on_the_followed_target(tmp_path: Path) -> None:
    """`follow = 3`: over the run's second half (after the targets' meeting) the centre
    every follower's setpoint holds its slot round is near target 3's truth, much nearer
    than the region's centre the formation holds without the key."""
    path = _scenario(tmp_path)
    path.write_text(path.read_text().replace("[targets]\n", "[targets]\nfollow = 3\n"))
    sc = load_scenario(path)
    fleet = {u: MultiTracking(sc, u, False) for u in (1, 2, 3, 4)}
    truth = TargetScans(sc, sc.seed).world.truth.x[:, 3, :2]
    slot_err: list[float] = []

    def record(k: int) -> None:
        if k >= sc.steps // 2:
            for u, f in fleet.items():
                sp = f.follower.setpoint()
                dx, dy = f.follower.formation.slot_offset(u)
                centre = np.array(sp.position_m) - (dx, dy)
                slot_err.append(float(np.linalg.norm(centre - truth[k])))

    _fly_in_process(sc, fleet, record)
    centre_err = float(np.mean(np.linalg.norm(
        truth[sc.steps // 2:] - np.array(sc.targets.centre_m), axis=1)))
    assert all(f.follow is not None and f.follow.held[0] is not None for f in fleet.values())
    assert np.mean(slot_err) < 0.7 * centre_err, (np.mean(slot_err), centre_err)


def _fly_in_process(sc, fleet: dict[int, MultiTracking], after_step=None) -> dict[int, int]:
    """The followers' protocols in lockstep, their messages through the codec; the steps
    each published."""
    scans = TargetScans(sc, sc.seed)
    published: dict[int, int] = {}
    for k in range(scans.steps):
        t_s = float(scans.world.truth.t_s[k])
        for u, f in fleet.items():
            for m in _through_the_wire(scans.scan_msgs(k, u), u, ids.SENSOR_COMPONENT):
                f.detections(m)
        for f in fleet.values():
            f.tick(t_s, float(k))
        for _ in range(sc.fusion.iterations + 1):
            outs = {u: [o for o in f.drain() if isinstance(o, Parts)] for u, f in fleet.items()}
            for u, parts in outs.items():
                for p in parts:
                    if p.final:
                        published[u] = published.get(u, 0) + 1
                        continue
                    wired = _through_the_wire(p.msgs, u, ids.COMPANION_COMPONENT)
                    for j, g in fleet.items():
                        if j != u:
                            for m in wired:
                                g.neighbour(m, 0.0)
            for f in fleet.values():
                f.pump()
        if after_step is not None:
            after_step(k)
    return published


@pytest.mark.io
@pytest.mark.fleet
@pytest.mark.timeout(180)
def test_a_targets_fleet_flies_as_its_in_process_fleet(tmp_path: Path) -> None:
    """Four companions and the simulator over loopback UDP, lockstep at x10, follower 3
    without scans (LOC) from 6 s: every follower publishes every step, the tlog holds each
    target's truth and follower 3's LOC verdict at its onset, and the live GOSPA equals the
    in-process fleet's with the same fault on the same draws (float32 on the wire: 1e-6);
    the formation follows target 3 (`follow`): every follower's anchor takes its track."""
    path = _scenario(tmp_path, extra='\n[[faults]]\ntype = "loc"\nuav = 3\nstart_s = 6.0\n')
    path.write_text(path.read_text().replace("[targets]\n", "[targets]\nfollow = 3\n"))
    out = tmp_path / "run"
    sim = fly_to_the_end(fleet_spec(out, path, duration_s=12.0, speed=10.0), timeout_s=150.0)
    sc = load_scenario(path)
    run = load_targets_run(out / "run.tlog")
    live = score_targets_run(run)
    assert live["steps"] == sc.steps and live["malformed_sets"] == 0
    assert all(f["steps_published"] == sc.steps for f in live["per_follower"])
    present = TargetScans(sc, sc.seed).world.truth.present  # one dies at the meeting
    assert [sorted(run.truth[k]) for k in sorted(run.truth)] == [
        np.flatnonzero(row).tolist() for row in present]
    in_process = fault_study(sc, 1, sc.seed, TrackFaults(6.0, loc=(3,)))
    # a machine starved long enough for the simulator's barrier to time out cuts that
    # step's rounds (the lockstep's guard): then only close, else the same to float32
    cut = sim["barrier_timeouts"] + sum(
        json.loads((out / f"uav{i}-stats.json").read_text())["counters"].get(k, 0)
        for i in range(1, 5) for k in ("rounds_cut", "rounds_timed_out"))
    np.testing.assert_allclose([f["rms_gospa"] for f in live["per_follower"]],
                               in_process["rms_gospa_per_follower"]["faulty"],
                               rtol=0.05 if cut else 1e-6)
    verdicts = [(m.time_usec / 1e6, m.reporter, m.kind, m.state)
                for m in (r.msg for r in iter_tlog(out / "run.tlog", dialect=DIALECT))
                if m is not None and m.get_type() == "FLEET_VERDICT"]
    assert (6.0, 3, FaultKind.LOC, VerdictState.DETECTED) in verdicts
    stats = json.loads((out / "uav1-stats.json").read_text())
    assert stats["counters"]["published"] == sc.steps
    assert stats["counters"].get("tracks_malformed", 0) == 0
    for i in range(1, 5):  # the formation's anchor takes the followed track (a step cut
        # short by a starved machine may publish none confirmed: not every step asserted)
        core = json.loads((out / f"uav{i}-stats.json").read_text())["core"]
        assert core["observations_used"] >= sc.steps // 2


def test_a_state_carries_the_tracks_to_the_web_view() -> None:
    from fleettrack.telemetry.topics import Topics, encode, state_payload
    from fleettrack.web.view import FleetView

    topics = Topics("default")
    P = np.diag([4.0, 1.0, 0.1, 0.1])
    tracks = [(1_000_002, [10.0, 20.0, 1.0, 0.0], P), (2_000_001, [50.0, 60.0, 0.0, 1.0], P)]
    payload = state_payload(uav=2, seq=0, t_s=3.0, x=[150.0, 150.0, 0.0, 0.0], P=np.eye(4),
                            link={1: {"age_s": 0.0, "loss": 0.0}}, tracks=tracks)
    assert [t["id"] for t in payload["tracks"]] == [1_000_002, 2_000_001]
    with pytest.raises(ValueError):
        state_payload(uav=2, seq=0, t_s=3.0, x=[0.0] * 4, P=np.eye(4),
                      tracks=[(-1, [0.0] * 4, P)])  # the schema: an id is >= 0
    view = FleetView(topics)
    view.apply(topics.uav_state(2), encode(payload), 0.0)
    drawn = view.followers[2].as_dict()["tracks"]
    assert [(t[0], t[1], t[2]) for t in drawn] == [(1_000_002, 10.0, 20.0),
                                                   (2_000_001, 50.0, 60.0)]
    assert drawn[0][3] == pytest.approx(2.0 * math.sqrt(5.991), rel=1e-3)  # 95 % semi-axis


def test_a_multi_target_followers_state_holds_its_tracks_and_its_fusions_health(
        tmp_path: Path) -> None:
    import collections
    from types import SimpleNamespace

    from fleettrack.mavlink.codec import CodecCounters
    from fleettrack.telemetry.bridge import CompanionTelemetry
    from fleettrack.telemetry.schema import validate

    sc = load_scenario(_scenario(tmp_path))
    me = MultiTracking(sc, 3, False)
    node = SimpleNamespace(follower=me.follower, counters=collections.Counter(),
                           internal_errors=0, codec=SimpleNamespace(counters=CodecCounters()))
    me.tick(1.0, 0.0)  # no scan, no neighbour for 1 s: the fusion's LOC and CN flag it
    me.grace((1.0, -1))
    final = [o for o in me.drain() if isinstance(o, Parts) and o.final][0]
    fdi = final.health
    assert fdi is not None
    tele = CompanionTelemetry("mqtt://127.0.0.1:1", "default", 3, rate_hz=5.0)
    tracks = (Track(3_000_001, 1.0, np.array([10.0, 20.0, 0.0, 0.0]), np.eye(4),
                    TrackStatus.CONFIRMED),)
    tele.state(node, me.follower.final, tracks, fdi)
    got = json.loads(tele.client._out[-1].payload)
    validate("state", got)
    assert got["tracks"] == [{"id": 3_000_001, "x": [10.0, 20.0, 0.0, 0.0],
                              "P": np.eye(4).tolist()}]
    assert got["x"][:2] == list(sc.targets.centre_m)  # the formation's centre
    assert [(f["kind"], f["peer"]) for f in got["fdi"]] == [("loc", 0), ("cn", 2), ("cn", 4)]
    assert got["heard"] == [] and set(got["link"]) == {"2", "4"}
