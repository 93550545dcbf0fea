"""Signing on every link, and spoofing: a signed fleet tracks as usual and ignores forgeries.

Two real fleets (4 followers, same seed, both with `FleetSpec(signing_key=...)`): a clean
one, and one under attack from `benchmarks/bench_spoof.py`'s Attacker: forged
FOLLOW_TARGET (the victim's sensor ids) and forged FLEET_ESTIMATE (each neighbour's ids,
stage 0 and 255), 10 m off the truth, at ten times the real rate, each sent unsigned,
signed with a wrong key, plus signed packets of the clean run replayed. Every follower's
RMSE stays within 5 % of the clean run's, and every companion counts what it refused.
The unsigned case (how much the attack hurts, what FDI flags) is measured by the
benchmark, not asserted here.

The companion's input policy (who may send what) is tested in-process, without sockets.
"""

from __future__ import annotations

import asyncio
import json
import os
from pathlib import Path

import numpy as np
import pytest

from benchmarks.bench_spoof import captured_signed_packets, fly_attacked, rmse_per_uav
from companion.config import CompanionConfig
from companion.node import CompanionNode
from fleettrack.core.types import Estimate
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.mavlink.geo import Home
from fleettrack.scenario import load_scenario
from tests.fleet_helpers import fleet_spec

pytestmark = pytest.mark.timeout(240)

N = 4
SCENARIO = (Path(__file__).resolve().parents[1] / "scenarios" / "nominal.toml").read_text() \
    .replace("uavs = 8", f"uavs = {N}").replace("score_from_s = 20.0", "score_from_s = 3.0")
DURATION_S = 20.0
SPEED = 2.0
SCORE_FROM_S = 3.0
WAIT_FOR_ALL = ("--wait-followers", "90")
"""The clock starts when every companion is up, however slow a loaded machine starts them."""


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("security")
    (d / "fleet.key").write_text(os.urandom(32).hex() + "\n")
    (d / "small.toml").write_text(SCENARIO)
    return d / "fleet.key", d / "small.toml"


@pytest.fixture(scope="module")
def clean_signed(setup, tmp_path_factory: pytest.TempPathFactory):
    key, scenario = setup
    out = tmp_path_factory.mktemp("clean-signed")
    spec = fleet_spec(out, scenario=scenario, duration_s=DURATION_S, speed=SPEED,
                      signing_key=key, extra_sim_args=WAIT_FOR_ALL)
    codes, _ = fly_attacked(spec, None)
    return out, codes


@pytest.fixture(scope="module")
def attacked_signed(setup, clean_signed, tmp_path_factory: pytest.TempPathFactory):
    key, scenario = setup
    clean_out, _ = clean_signed
    replays = captured_signed_packets(clean_out / "run.tlog")
    out = tmp_path_factory.mktemp("attacked-signed")
    spec = fleet_spec(out, scenario=scenario, duration_s=DURATION_S, speed=SPEED,
                      signing_key=key, extra_sim_args=WAIT_FOR_ALL)
    codes, sent = fly_attacked(spec, {"wrong_key": os.urandom(32), "replays": replays})
    return out, codes, sent, len(replays)


@pytest.mark.fleet
def test_forged_beacons_in_an_unsigned_fleet_are_refused_not_tracked(setup, tmp_path) -> None:
    """Believable FOLLOW_TARGET on every follower's sensor ids, 10 m off the truth, ten
    per step, in an unsigned fleet: each contested instant is refused whole and counted
    (no forged observation is fused; the step goes without one), and the followers do
    not follow the forged target."""
    _, scenario = setup
    spec = fleet_spec(tmp_path, scenario=scenario, duration_s=DURATION_S, speed=SPEED,
                      extra_sim_args=WAIT_FOR_ALL)
    codes, sent = fly_attacked(spec, {"estimates": False})
    assert all(c == 0 for c in codes.values()), codes
    assert sent["forged"] > 0
    conflicting = sum(_stats(tmp_path, f"uav{i}-stats.json")["counters"].get(
        "observations_conflicting", 0) for i in range(1, N + 1))
    assert conflicting > 0
    for r in rmse_per_uav(tmp_path, SCORE_FROM_S):
        assert r < 2.0, r  # the forged target is 10 m away


def _stats(out: Path, name: str) -> dict:
    return json.loads((out / name).read_text())


@pytest.mark.fleet
def test_a_signed_fleet_tracks_as_usual(clean_signed) -> None:
    out, codes = clean_signed
    assert codes == {**{f"uav{i}": 0 for i in range(1, N + 1)}, "sim": 0}
    for r in rmse_per_uav(out, SCORE_FROM_S):
        assert r < 1.0
    for i in range(1, N + 1):
        codec = _stats(out, f"uav{i}-stats.json")["codec"]
        assert codec["decoded"] > 500
        assert codec["unsigned"] == codec["bad_signature"] == codec["replayed"] == 0
    sim = _stats(out, "sim-stats.json")["codec"]
    for c in [sim["hub"], *sim["autopilots"].values()]:
        assert c["decoded"] > 50
        assert c["unsigned"] == c["bad_signature"] == c["replayed"] == 0


@pytest.mark.fleet
def test_every_packet_of_a_signed_run_is_signed(clean_signed) -> None:
    from fleettrack.tlog import read_tlog

    out, _ = clean_signed
    cap = read_tlog(out / "run.tlog", dialect=mc.dialect)
    assert cap.counters.records > 1000
    assert cap.counters.signed == cap.counters.records


@pytest.mark.fleet
def test_the_launcher_s_ground_router_checks_signatures_too(clean_signed) -> None:
    out, _ = clean_signed
    st = _stats(out, "router-stats.json")
    assert st["signing"] is True
    fleet = st["codec"]["fleet"]  # the simulator's ground link: all signed with the key
    assert fleet["decoded"] > 100
    assert fleet["unsigned"] == fleet["bad_signature"] == fleet["replayed"] == 0


@pytest.mark.fleet
def test_spoofing_a_signed_fleet_changes_nothing(clean_signed, attacked_signed) -> None:
    clean_out, _ = clean_signed
    out, codes, sent, n_replays = attacked_signed
    assert codes == {**{f"uav{i}": 0 for i in range(1, N + 1)}, "sim": 0}
    steps = DURATION_S / 0.1
    per_kind = steps * 5 * N  # 1 observation + 2 neighbours x 2 stages, per companion and step
    assert sent["forged"] > 2 * per_kind and sent["wrong_key"] == sent["forged"]
    assert n_replays > 1000 and sent["replayed"] == sent["forged"]
    clean = np.array(rmse_per_uav(clean_out, SCORE_FROM_S))
    hit = np.array(rmse_per_uav(out, SCORE_FROM_S))
    assert np.all(np.abs(hit / clean - 1.0) <= 0.05), (clean, hit)


def _refused(st: dict) -> int:
    c = st["codec"]
    return (c["unsigned"] + c["bad_signature"] + c["replayed"] + c["foreign_system"]
            + st["counters"].get("foreign", 0) + st["core"]["messages_foreign"])


@pytest.mark.fleet
def test_every_forgery_is_received_and_refused(clean_signed, attacked_signed) -> None:
    clean_out, _ = clean_signed
    out, _, sent, _ = attacked_signed
    total_refused = 0
    for i in range(1, N + 1):
        st = _stats(out, f"uav{i}-stats.json")
        c = st["codec"]
        assert c["unsigned"] > 100 and c["bad_signature"] > 100 and c["replayed"] > 100, c
        assert st["internal_errors"] == 0
        # A replayed stream this companion never hears (another UAV's sensor, autopilot or
        # a non-neighbour's estimates) passes MAVLink's per-stream replay rule, within its
        # one-minute window: the id policy refuses it (counted as foreign).
        total_refused += _refused(st) - _refused(_stats(clean_out, f"uav{i}-stats.json"))
    # every attack datagram holds one packet: each one was refused and counted once
    assert total_refused == sum(sent[k] for k in ("forged", "wrong_key", "replayed"))


# -- the companion's input policy, in-process --------------------------------------


def _node(tmp_path: Path, uav: int = 1) -> CompanionNode:
    sc_path = tmp_path / "small.toml"
    sc_path.write_text(SCENARIO)
    return CompanionNode(CompanionConfig(uav=uav, scenario_path=str(sc_path)),
                         load_scenario(sc_path))


def _feed(node: CompanionNode, packets: list[bytes]) -> None:
    async def go() -> None:
        for p in packets:
            node.on_datagram(p, ("127.0.0.1", 1))

    asyncio.run(go())


@pytest.mark.io
def test_companion_takes_observations_only_from_its_sensor_and_the_target(tmp_path) -> None:
    node = _node(tmp_path, uav=1)
    home = Home(node.sc.home.lat_deg, node.sc.home.lon_deg, node.sc.home.alt_m)
    lat, lon, alt = home.from_enu(1.0, 2.0, 0.0)
    ft = mc.follow_target_msg(0.1, lat, lon, alt, (9.0, 9.0))
    gpi = mc.global_position_int_msg(0.2, lat, lon, alt)
    _feed(node, [
        mc.Codec(1, ids.SENSOR_COMPONENT).encode(ft),  # own sensor: taken
        mc.Codec(2, ids.SENSOR_COMPONENT).encode(ft),  # another follower's sensor
        mc.Codec(1, ids.COMPANION_COMPONENT).encode(ft),  # own id, wrong component
        mc.Codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT).encode(ft),
    ])
    assert node.counters["observations"] == 1 and node.counters["foreign"] == 3
    _feed(node, [
        mc.Codec(ids.TARGET_SYSTEM, ids.TARGET_COMPONENT).encode(gpi),  # the target: taken
        mc.Codec(1, ids.AUTOPILOT_COMPONENT).encode(gpi),  # own autopilot's GPS: not a target
        mc.Codec(3, ids.AUTOPILOT_COMPONENT).encode(gpi),  # someone else's
    ])
    assert node.counters["observations"] == 2 and node.counters["foreign"] == 4
    # clock ticks only from its own autopilot
    tick = mc.dialect.MAVLink_local_position_ned_message(100, 0, 0, 0, 0, 0, 0)
    _feed(node, [mc.Codec(2, ids.AUTOPILOT_COMPONENT).encode(tick),
                 mc.Codec(1, ids.SENSOR_COMPONENT).encode(tick)])
    assert node.follower.counters.steps == 0 and node.counters["foreign"] == 6
    _feed(node, [mc.Codec(1, ids.AUTOPILOT_COMPONENT).encode(tick)])
    assert node.follower.counters.steps == 1


@pytest.mark.io
def test_a_forged_beacon_of_the_own_sensor_refuses_its_instant(tmp_path) -> None:
    """An unsigned forger on the sensor's ids (system i, component 100) sends believable
    FOLLOW_TARGET, 10 m off and stamped for the step as the real one is: two observations
    of one instant, which cannot both be true; neither is used (whichever came first),
    each is counted, and a sensor that stays contested is flagged LOC. A repeat of the
    same observation, or the target's own position of that instant, is no conflict."""
    node = _node(tmp_path, uav=1)
    home = Home(node.sc.home.lat_deg, node.sc.home.lon_deg, node.sc.home.alt_m)
    sensor = mc.Codec(1, ids.SENSOR_COMPONENT)
    forger = mc.Codec(1, ids.SENSOR_COMPONENT)

    def ft(t_s: float, east: float) -> object:
        lat, lon, alt = home.from_enu(east, 2.0, 0.0)
        return mc.follow_target_msg(t_s, lat, lon, alt, (9.0, 9.0))

    def tick(t_s: float) -> bytes:
        return mc.Codec(1, ids.AUTOPILOT_COMPONENT).encode(
            mc.dialect.MAVLink_local_position_ned_message(round(t_s * 1000), 0, 0, 0, 0, 0, 0))

    dt = node.sc.dt_s
    t = dt
    real = sensor.encode(ft(t, 1.0))
    _feed(node, [real, real, tick(t)])  # a repeat: the same observation, used
    assert node.follower.counters.observations_used == 1
    assert node.counters["observations_conflicting"] == 0
    steps = int(node.sc.fdi.loc_timeout_s / dt) + 2
    for k in range(2, 2 + steps):  # the forgery first or last: the instant is refused
        t = k * dt
        first, second = (forger.encode(ft(t, 11.0)), sensor.encode(ft(t, 1.0)))
        if k % 2:
            first, second = second, first
        _feed(node, [first, second, forger.encode(ft(t, 11.0)), tick(t)])
    assert node.follower.counters.observations_used == 1
    assert node.counters["observations_conflicting"] == 3 * steps
    # the filter has had one observation: its prediction cannot tell the two apart
    assert node.counters["observation_contests_several"] == steps
    assert node.counters["observation_contests_kept"] == 0
    assert node.follower.loc.active  # flagged: no usable observation for loc_timeout_s
    t = (2 + steps) * dt
    lat, lon, alt = home.from_enu(5.0, 2.0, 0.0)
    target = mc.Codec(ids.TARGET_SYSTEM, ids.TARGET_COMPONENT).encode(
        mc.global_position_int_msg(t, lat, lon, alt))
    _feed(node, [sensor.encode(ft(t, 1.0)), target, tick(t)])  # two sources: no conflict
    assert node.counters["observations_conflicting"] == 3 * steps
    assert node.follower.counters.observations_used == 2


@pytest.mark.io
def test_a_contested_instant_keeps_the_one_copy_its_prediction_explains(tmp_path) -> None:
    """A follower whose estimate has converged settles a contest of its sensor's instant
    against its prediction: a forgery 20 m off (6.7 sigma) is ruled out and the real copy
    is used, whichever came first; a forgery 10 m off (3.3 sigma) or 1 m off is not, and
    the instant is refused whole. Each settlement is counted."""
    node = _node(tmp_path, uav=1)
    home = Home(node.sc.home.lat_deg, node.sc.home.lon_deg, node.sc.home.alt_m)
    sensor = mc.Codec(1, ids.SENSOR_COMPONENT)

    def ft(t_s: float, east: float) -> bytes:
        lat, lon, alt = home.from_enu(east, 2.0, 0.0)
        return sensor.encode(mc.follow_target_msg(t_s, lat, lon, alt, (9.0, 9.0)))

    def tick(t_s: float) -> bytes:
        return mc.Codec(1, ids.AUTOPILOT_COMPONENT).encode(
            mc.dialect.MAVLink_local_position_ned_message(round(t_s * 1000), 0, 0, 0, 0, 0, 0))

    dt = node.sc.dt_s
    for k in range(1, 41):  # a still target, seen 40 times: the estimate converges
        _feed(node, [ft(k * dt, 1.0), tick(k * dt)])
    used = node.follower.counters.observations_used
    assert used == 40
    for k in range(41, 47):
        t = k * dt
        pair = [ft(t, 21.0), ft(t, 1.0)]
        _feed(node, [*(pair if k % 2 else pair[::-1]), ft(t, 21.0), tick(t)])
    assert node.counters["observation_contests_kept"] == 6
    assert node.follower.counters.observations_used == used + 6
    assert abs(node.follower.final.x[0] - 1.0) < 0.5  # the real copy, not the forged one
    for k, east in ((47, 2.0), (48, 11.0)):  # not ruled out: refused whole
        _feed(node, [ft(k * dt, 1.0), ft(k * dt, east), tick(k * dt)])
    assert node.counters["observation_contests_several"] == 2
    assert node.follower.counters.observations_used == used + 6
    _feed(node, [ft(49 * dt, 1.0), tick(49 * dt)])
    assert node.follower.counters.observations_used == used + 7
    assert node.counters["observations_conflicting"] == 6 * 3 + 2 * 2


@pytest.mark.io
def test_companion_takes_estimates_only_from_its_fleet_neighbours(tmp_path) -> None:
    node = _node(tmp_path, uav=1)  # ring of 4: neighbours 4 and 2
    x = np.array([1.0, 2.0, 8.0, 6.0])

    def est(sender: int, uav_id: int, comp: int = ids.COMPANION_COMPONENT) -> bytes:
        return mc.Codec(sender, comp).encode(mc.estimate_to_msg(
            Estimate(uav_id, 0.1, 255, x, np.eye(4))))

    _feed(node, [est(2, 2), est(4, 4)])
    assert node.follower.counters.messages_in == 2
    _feed(node, [est(3, 3)])  # in the fleet, not a neighbour: the core counts it
    assert node.follower.counters.messages_foreign == 1
    _feed(node, [est(2, 4), est(2, 2, comp=ids.SENSOR_COMPONENT)])  # claims another id
    assert node.counters["foreign"] == 2
    _feed(node, [est(N + 1, N + 1), est(77, 77)])  # not in the fleet: the codec refuses
    assert node.codec.counters.foreign_system == 2
    assert node.follower.counters.messages_in == 2


# -- fleettrack replay --signing-key ------------------------------------------------


@pytest.mark.heavy
def test_replay_resigns_a_capture_for_a_signed_fleet() -> None:
    import time

    from fleettrack.tlog import read_tlog
    from tools.replay import Resigner

    key = os.urandom(32)
    capture = Path(__file__).resolve().parents[2] / "shared" / "data" / "ardusub_small.tlog"
    if not capture.exists():
        pytest.skip(f"real capture not found at {capture} (../shared/data beside the repo)")
    cap = read_tlog(capture, dialect=mc.dialect)
    records = [r for r in cap.records if r.ok][:500]
    resigner = Resigner(key, mc.dialect)
    fleet_side = mc.Codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT, signing_key=key)
    for _pass in range(2):  # a --loop pass sends the same packets again: still fresh
        for rec in records:
            raw = resigner.resign(rec.raw, time.time())
            assert raw is not None
            (msg,) = fleet_side.decode(raw, now_s=time.time())
            assert (msg.get_srcSystem(), msg.get_srcComponent(), msg.get_seq()) == (
                rec.sysid, rec.compid, rec.seq)
            assert msg.to_dict() == rec.msg.to_dict()
    assert fleet_side.counters.decoded == 2 * len(records) and resigner.failed == 0
    # the captured bytes as they are: refused by the signed fleet
    assert all(fleet_side.decode(r.raw, now_s=time.time()) == [] for r in records)
    assert fleet_side.counters.unsigned == len(records)


def test_keygen_writes_a_key_every_process_can_load(tmp_path: Path) -> None:
    import argparse

    from fleettrack.runtime import load_signing_key
    from tools import keygen

    path = tmp_path / "fleet.key"
    parser = argparse.ArgumentParser()
    keygen.add_arguments(parser)
    assert keygen.run(parser.parse_args([str(path)])) == 0
    key = load_signing_key(str(path))
    assert key is not None and len(key) == 32
    assert path.stat().st_mode & 0o777 == 0o600
    assert keygen.run(parser.parse_args([str(path)])) == 2  # never overwritten silently
    assert load_signing_key(str(path)) == key
    assert keygen.run(parser.parse_args([str(path), "--force"])) == 0
    assert load_signing_key(str(path)) != key
