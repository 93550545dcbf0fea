"""The nine-process fleet over loopback UDP: real processes, real MAVLink framing."""

from __future__ import annotations

import json
import random
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from fleettrack.core.types import FaultKind, VerdictState
from fleettrack.launcher import Fleet
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.ports import PortPlan
from tests.fleet_helpers import fleet_spec, fly_short_run, record_and_score

pytestmark = [pytest.mark.timeout(240), pytest.mark.fleet]


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory: pytest.TempPathFactory):
    """paper.toml's 25 s at x10: the session's short run, which the report, rerun, web and
    corpus tests read too."""
    out = fly_short_run(tmp_path_factory).parent
    codes = json.loads((out / "exit_codes.json").read_text())
    run, score = record_and_score(out)
    return out, codes, run, score


def _detected(run, kind: FaultKind) -> list[tuple[int, int, float]]:
    return [(r, p, t) for t, r, k, st, _s, p in run.verdicts
            if k is kind and st is VerdictState.DETECTED]


def test_every_process_exits_cleanly(clean_run) -> None:
    _, codes, _, _ = clean_run
    assert codes == {**{f"uav{i}": 0 for i in range(1, 9)}, "sim": 0}


def test_fleet_tracks(clean_run) -> None:
    _, _, run, score = clean_run
    central = score["centralized"]["rmse_m"]
    for u in score["uavs"]:
        assert u["rmse_estimate_m"] < 1.0, u
        assert u["rmse_estimate_m"] < 0.3 * (u["rmse_measurement_m"] or 4.2)
        assert u["estimates_published"] == run.est_x.shape[0]
    assert score["mean"]["rmse_estimate_m"] < 1.3 * central


def test_loc_and_cn_flagged_by_the_right_followers(clean_run) -> None:
    _, _, run, score = clean_run
    loc = _detected(run, FaultKind.LOC)
    cn = _detected(run, FaultKind.CN)
    assert [(r, p) for r, p, t in loc] == [(5, 0)]
    assert sorted((r, p) for r, p, t in cn) == [(3, 4), (4, 3)]
    for _, _, t in loc + cn:
        assert 20.0 <= t <= 21.0
    faults = {f["type"]: f for f in score["fdi"]["faults"]}
    assert faults["loc"]["detected_fraction"] == 1.0
    assert faults["cn"]["detected_fraction"] == 1.0
    assert score["fdi"]["false_alarms_per_10k_steps"] == 0.0


def test_uav5_keeps_tracking_without_observations(clean_run) -> None:
    _, _, run, _ = clean_run
    after = run.t_s > 20.5
    assert not run.delivered[after, 4].any()  # LOC: nothing reached UAV-5
    err = np.linalg.norm(run.est_x[after, 4, :2] - run.truth[after, :2], axis=-1)
    assert np.sqrt(np.mean(err**2)) < 1.0


def test_formation_holds(clean_run) -> None:
    _, _, _, score = clean_run
    for u in score["uavs"]:
        assert u["formation_median_m"] is not None and u["formation_median_m"] < 2.0, u


def test_tlog_opens_with_mavlogdump(clean_run) -> None:
    out, _, _, _ = clean_run
    res = subprocess.run(
        [sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types",
         "FOLLOW_TARGET,LOCAL_POSITION_NED,SET_POSITION_TARGET_LOCAL_NED", str(out / "run.tlog")],
        capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = res.stdout.splitlines()
    assert sum("FOLLOW_TARGET" in ln for ln in lines) > 1000
    assert sum("SET_POSITION_TARGET_LOCAL_NED" in ln for ln in lines) > 1000


def test_counters_reconcile_with_the_tlog(clean_run) -> None:
    out, _, run, _ = clean_run
    stats = json.loads((out / "sim-stats.json").read_text())
    assert stats["unrecordable"] == 0
    assert stats["records"] == run.counters.records
    assert run.counters.bad_crc == 0 and run.counters.skipped_bytes == 0


# -- a companion killed mid-run ---------------------------------------------------


def test_killed_companion_is_flagged_and_the_rest_go_on(tmp_path: Path) -> None:
    spec = fleet_spec(tmp_path, duration_s=30.0)
    fleet = Fleet(spec)
    try:
        fleet.start()
        deadline = time.monotonic() + 60
        while fleet.sim_time_s < 10.0 and time.monotonic() < deadline:
            fleet.poll_tap()
            time.sleep(0.02)
        killed_at = fleet.sim_time_s
        fleet.kill_companion(7)
        fleet.wait(timeout_s=120)
    finally:
        codes = fleet.stop()
    assert codes["sim"] == 0 and codes["uav7"] != 0
    run, score = record_and_score(tmp_path)
    cn = [(r, p, t) for r, p, t in _detected(run, FaultKind.CN) if p == 7]
    assert sorted(r for r, _, _ in cn) == [6, 8]
    for _, _, t in cn:
        assert killed_at <= t <= killed_at + 1.5
    for u in score["uavs"]:
        if u["id"] != 7:
            assert u["rmse_estimate_m"] < 1.0, u
            assert u["estimates_published"] == run.est_x.shape[0]


# -- bad input on every port --------------------------------------------------------


def _bad_datagrams(rng: random.Random) -> list[bytes]:
    """Random bytes, truncated and wrong-CRC packets, unknown ids, NaN/inf, bad lat/lon, stale."""
    c = mc.Codec(ids.GROUND_SYSTEM, 190)
    good = c.encode(mc.dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    est = c.encode(mc.dialect.MAVLink_fleet_estimate_message(
        100_000, 3, 255, 4, 0, [1.0, 2.0, 0.0, 0.0], [1.0] * 10))
    out = [bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))) for _ in range(20)]
    out += [good[: rng.randint(1, len(good) - 1)] for _ in range(5)]  # truncated
    bad_crc = bytearray(est)
    bad_crc[-1] ^= 0xFF
    out.append(bytes(bad_crc))
    unknown = bytearray(good)
    unknown[7:10] = (60000).to_bytes(3, "little")  # an id no dialect knows
    out.append(bytes(unknown))
    sensor = mc.Codec(3, ids.SENSOR_COMPONENT)
    nan_ft = mc.dialect.MAVLink_follow_target_message(
        100, 1, 473977420, 85455940, float("nan"), [0, 0, 0], [0, 0, 0], [1, 0, 0, 0],
        [0, 0, 0], [9.0, 9.0, 9.0], 0)
    out.append(sensor.encode(nan_ft))
    inf_cov = mc.dialect.MAVLink_follow_target_message(
        100, 1, 473977420, 85455940, 0.0, [0, 0, 0], [0, 0, 0], [1, 0, 0, 0], [0, 0, 0],
        [float("inf"), 9.0, 9.0], 0)
    out.append(sensor.encode(inf_cov))
    out.append(_follow_target_with_lat(95 * 10**7))  # 95 degrees north
    nan_est = mc.Codec(4, ids.COMPANION_COMPONENT).encode(
        mc.dialect.MAVLink_fleet_estimate_message(
            100_000, 4, 255, 4, 0, [float("nan"), 0.0, 0.0, 0.0], [1.0] * 10))
    out.append(nan_est)
    stale_tick = mc.Codec(2, 1).encode(
        mc.dialect.MAVLink_local_position_ned_message(100, 0, 0, 0, 0, 0, 0))
    out += [stale_tick, stale_tick]  # duplicated and out of order: an old clock tick
    stale_est = mc.Codec(2, ids.COMPANION_COMPONENT).encode(
        mc.dialect.MAVLink_fleet_estimate_message(
            200_000, 2, 0, 4, 0, [5.0, 5.0, 0.0, 0.0], [1.0, 0, 0, 0, 1.0, 0, 0, 1.0, 0, 1.0]))
    out += [stale_est, stale_est]
    return out


def _follow_target_with_lat(lat_e7: int) -> bytes:
    """A well-framed FOLLOW_TARGET with an out-of-range latitude (our encoder refuses one)."""
    m = mc.dialect.MAVLink_follow_target_message(
        100, 1, 0, 0, 0.0, [0, 0, 0], [0, 0, 0], [1, 0, 0, 0], [0, 0, 0], [9.0] * 3, 0)
    m.lat = lat_e7
    return bytes(m.pack(mc.dialect.MAVLink(None, 3, ids.SENSOR_COMPONENT)))


def _flood(ports: list[int], stop: threading.Event, sent: list[int]) -> None:
    rng = random.Random(1234)
    datagrams = _bad_datagrams(rng)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        while not stop.is_set():
            for port in ports:
                for d in datagrams:
                    s.sendto(d, ("127.0.0.1", port))
                    sent[0] += 1
            time.sleep(0.05)
    finally:
        s.close()


def test_bad_input_on_every_port_kills_nothing_and_changes_nothing(clean_run,
                                                                   tmp_path: Path) -> None:
    _, _, _, clean_score = clean_run
    spec = fleet_spec(tmp_path)
    plan = PortPlan(spec.base_port)
    ports = [plan.hub] + [plan.autopilot(i) for i in range(1, 9)] + [
        plan.companion(i) for i in range(1, 9)]
    stop = threading.Event()
    sent = [0]
    flooder = threading.Thread(target=_flood, args=(ports, stop, sent), daemon=True)
    fleet = Fleet(spec)
    try:
        fleet.start()
        flooder.start()
        fleet.wait(timeout_s=180)
    finally:
        stop.set()
        flooder.join(timeout=5)
        codes = fleet.stop()
    assert sent[0] > 5_000
    assert codes == {**{f"uav{i}": 0 for i in range(1, 9)}, "sim": 0}
    _, score = record_and_score(tmp_path)
    for u, c in zip(score["uavs"], clean_score["uavs"], strict=True):
        assert u["rmse_estimate_m"] == pytest.approx(c["rmse_estimate_m"], rel=0.10), (u, c)
    for i in range(1, 9):
        st = json.loads((tmp_path / f"uav{i}-stats.json").read_text())
        codec = st["codec"]
        assert codec["bad_frame"] + codec["bad_crc"] + codec["truncated"] > 0
        assert codec["unknown_msgid"] > 0 and codec["bad_value"] > 0
        assert st["internal_errors"] == 0
        assert st["counters"].get("foreign", 0) + st["counters"].get("stale_ticks", 0) > 0
        if i == 2:  # the stale clock ticks carry UAV-2's autopilot ids
            assert st["counters"].get("stale_ticks", 0) > 0
    sim = json.loads((tmp_path / "sim-stats.json").read_text())
    assert sim["codec"]["hub"]["bad_value"] > 0


def test_a_round_reaches_a_follower_in_one_datagram(clean_run) -> None:
    """The hub sends a follower both neighbours' messages of a round together: per step
    one datagram with the tick and one per consensus round (and little else)."""
    out, _, _, _ = clean_run
    for i in (1, 2, 7, 8):  # no fault on them or their links
        stats = json.loads((out / f"uav{i}-stats.json").read_text())
        per_step = stats["codec"]["received"] / stats["steps"]
        assert per_step <= 4.5, (i, per_step)  # one per neighbour message: about 6
