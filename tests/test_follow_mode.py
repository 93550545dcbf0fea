"""ArduCopter's FOLLOW mode fed by the companion (`--guidance follow`).

The simulated FOLLOW mode's pure objects (AP_Follow's estimate: capability bits, its
system filter, projection from the fix's time, the 3 s timeout, shaping, offsets), the
bring-up's PARAM_SET / PARAM_VALUE round trip and switch to FOLLOW against the simulated
ArduCopter through the real codec, the FOLLOW_TARGET the companion builds, the goal
measurement on a short run, and a live flight of a companion flying FOLLOW.
"""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.autopilots import ARDUCOPTER
from companion.bringup import Bringup, BringupConfig, ParamSet, Phase, standard_streams
from companion.config import config_from_args
from companion.guidance import FollowGuidance, follow_target_of, guidance_of
from companion.messages import bringup_msg
from fleettrack.core.models import ConstantAcceleration, ConstantVelocity
from fleettrack.core.types import FINAL_STAGE, Estimate
from fleettrack.launcher import free_base_port
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.mavlink.geo import Home
from fleettrack.sim.autopilot import CopterService
from fleettrack.sim.follow import TIMEOUT_S, Fix, FollowEstimate, FollowParams, read_fix
from fleettrack.sim.vehicle import CopterMode, Vehicle, VehicleRefused

d = mc.dialect
ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
HOME = Home(47.397742, 8.545594, 488.0)
ON = FollowParams(enable=True, sysid=100, offset_ned_m=(0.0, 0.0, 0.0))
POS, VEL, ACC = mc.FOLLOW_TARGET_CAP_POS, mc.FOLLOW_TARGET_CAP_VEL, mc.FOLLOW_TARGET_CAP_ACCEL


# -- AP_Follow's estimate (pure) --------------------------------------------------------


def test_a_fix_is_projected_with_its_velocity_and_acceleration_from_its_timestamp() -> None:
    # NED velocity (north 2, east 1) and acceleration (north 0.5): ENU out
    fix = read_fix(POS | VEL | ACC, 9_000, (10.0, 20.0, 0.0), (2.0, 1.0, 0.0), (0.5, 0.0, 0.0),
                   now_s=10.0)
    assert fix is not None and fix.t_s == 9.0  # meant for 9 s on this clock, a second old
    pos, vel, acc = fix.at(10.0)
    assert pos == pytest.approx((11.0, 22.25, 0.0)) and vel == pytest.approx((1.0, 2.5, 0.0))
    assert acc == (0.0, 0.5, 0.0)
    # without the bits the fields are not used; a stamp from another clock is "now"
    bare = read_fix(POS, 123_456_000, (10.0, 20.0, 0.0), (2.0, 1.0, 0.0), (0.5, 0, 0), 10.0)
    assert bare is not None and bare.t_s == 10.0 and bare.at(11.0)[0] == (10.0, 20.0, 0.0)
    assert read_fix(VEL, 9_000, (0.0, 0.0, 0.0), (1.0, 0, 0), (0, 0, 0), 10.0) is None
    assert read_fix(POS, 9_000, (math.nan, 0.0, 0.0), (0, 0, 0), (0, 0, 0), 10.0) is None


def test_only_the_followed_system_is_taken_never_our_own() -> None:
    f = FollowEstimate(own_sysid=1, params=dataclasses.replace(ON, sysid=0))
    fix = Fix(0.0, (0.0, 0.0, 0.0))
    assert not f.on_fix(1, fix, 0.0)  # our own system id: skipped, as AP_Follow does
    assert f.on_fix(42, fix, 0.0) and f.sysid_to_follow == 42  # FOLL_SYSID 0: the first
    assert not f.on_fix(43, fix, 0.1)
    off = FollowEstimate(1, dataclasses.replace(ON, enable=False))
    assert not off.on_fix(100, fix, 0.0) and off.update(0.1, 0.1) is None


def test_the_estimate_is_lost_after_three_seconds_and_a_later_fix_resets_it() -> None:
    f = FollowEstimate(1, ON)
    f.on_fix(100, Fix(0.0, (0.0, 0.0, 0.0), (5.0, 0.0, 0.0)), 0.0)
    t = 0.0
    while t < TIMEOUT_S - 0.05:
        t += 0.05
        assert f.update(0.05, t) is not None
    assert f.on_fix(100, Fix(t, (5.0 * t, 0.0, 0.0), (5.0, 0.0, 0.0)), t)
    assert f.resets == 0  # a fix just inside the timeout carries the estimate on
    assert f.update(0.05, t + TIMEOUT_S + 0.1) is None  # silent past the timeout: lost
    f.on_fix(100, Fix(t + 4.0, (100.0, 0.0, 0.0)), t + 4.0)
    assert f.resets == 1 and f.shaped is not None and f.shaped[0] == (100.0, 0.0, 0.0)


def test_a_jump_in_the_fix_is_shaped_within_the_acceleration_and_jerk_limits() -> None:
    p = dataclasses.replace(ON, accel_ne_mps2=2.0, jerk_ne_mps3=4.0)
    f = FollowEstimate(1, p)
    f.on_fix(100, Fix(0.0, (0.0, 0.0, 0.0)), 0.0)
    f.on_fix(100, Fix(0.1, (30.0, 0.0, 0.0)), 0.1)  # a 1 Hz beacon's 30 m step
    dt, t, prev, path = 0.02, 0.1, 0.0, []
    for _ in range(100):
        t += dt
        f.on_fix(100, Fix(t, (30.0, 0.0, 0.0)), t)
        (x, _, _), _, (ax, ay, _) = f.update(dt, t)  # type: ignore[misc]
        a = math.hypot(ax, ay)
        assert a <= p.accel_ne_mps2 + 1e-9 and abs(a - prev) <= p.jerk_ne_mps3 * dt + 1e-9
        prev = a
        path.append(x)
    assert path[0] < 0.01 and 0 < path[-1] <= 30.5  # a smooth start, not the step itself
    assert all(b >= a - 1e-9 for a, b in zip(path, path[1:], strict=False))


def test_without_a_kinematic_limit_the_estimate_is_the_projected_fix() -> None:
    """AP_Follow shapes only with every kinematic limit above 0; FOLL_JERK_NE = 0 flies the
    fix as projected, its 30 m step included."""
    f = FollowEstimate(1, dataclasses.replace(ON, jerk_ne_mps3=0.0))
    f.on_fix(100, Fix(0.0, (0.0, 0.0, 0.0)), 0.0)
    f.on_fix(100, Fix(0.1, (30.0, 0.0, 0.0), (2.0, 0.0, 0.0)), 0.1)
    (x, _, _), (vx, _, _), _ = f.update(0.02, 0.2)  # type: ignore[misc]
    assert x == pytest.approx(30.2) and vx == 2.0


def test_offsets_are_north_east_down_or_turned_by_the_leads_course() -> None:
    ned = FollowEstimate(1, dataclasses.replace(ON, offset_ned_m=(10.0, -5.0, -20.0)))
    assert ned.offset_enu() == (-5.0, 10.0, 20.0)
    rel = FollowEstimate(1, dataclasses.replace(ON, offset_type=1, offset_ned_m=(10.0, 0, 0)))
    rel.on_fix(100, Fix(0.0, (0.0, 0.0, 0.0), (3.0, 0.0, 0.0)), 0.0)  # heading east
    assert rel.offset_enu() == pytest.approx((10.0, 0.0, 0.0))  # 10 m ahead: east of it
    far = FollowEstimate(1, dataclasses.replace(ON, dist_max_m=50.0))
    far.on_fix(100, Fix(0.0, (100.0, 0.0, 0.0)), 0.0)
    assert far.goal(0.1, 0.1, (0.0, 0.0, 20.0)) is None  # beyond FOLL_DIST_MAX: not followed


def test_follow_needs_foll_enable_and_flies_the_offset_at_its_height() -> None:
    v = Vehicle.flying((0.0, 0.0, 20.0))
    v.follow = FollowEstimate(1, dataclasses.replace(ON, enable=False))
    with pytest.raises(VehicleRefused, match="FOLL_ENABLE"):
        v.set_mode(CopterMode.FOLLOW)
    v.follow.set_params(dataclasses.replace(ON, offset_ned_m=(0.0, 30.0, -20.0)))
    v.set_mode(CopterMode.FOLLOW)
    t = 0.0
    for _ in range(int(40 / 0.02)):
        t += 0.02
        if round(t / 0.02) % 5 == 0:  # 10 Hz: a lead driving north at 5 m/s
            v.follow.on_fix(100, Fix(t, (0.0, 5.0 * t, 0.0), (0.0, 5.0, 0.0)), t)
        v.step(0.02, t)
    e, n, up = v.position_m
    assert abs(e - 30.0) < 0.5 and abs(n - 5.0 * t) < 1.0 and abs(up - 20.0) < 0.3
    assert v.follow.resets == 0


# -- the bring-up against the simulated ArduCopter, through the codec -------------------


class Link:
    """A companion's bring-up and the simulated ArduCopter, talking through MAVLink bytes."""

    def __init__(self, params: tuple[tuple[str, float], ...], fly_mode: str = "follow"):
        self.srv = CopterService(1, Vehicle((0.0, 0.0, 0.0)), HOME)
        self.b = Bringup(BringupConfig(ARDUCOPTER, 10.0, standard_streams(10.0),
                                       params=params, fly_mode=fly_mode))
        self.companion = mc.Codec(1, ids.COMPANION_COMPONENT)
        self.autopilot = mc.Codec(1, ids.AUTOPILOT_COMPONENT)
        self.t = 0.0
        self.param_sets: list[ParamSet] = []

    def _to_companion(self, msgs: list[Any]) -> None:
        for m in msgs:
            for got in self.companion.decode(self.autopilot.encode(m)):
                self.b.on_message(self.t, got.get_type(), got)

    def to_autopilot(self, msg: Any) -> None:
        for got in self.autopilot.decode(self.companion.encode(msg)):
            self._to_companion(self.srv.handle(got, self.t, "companion"))

    def run(self, seconds: float, until: Phase | None = None) -> None:
        for _ in range(int(round(seconds / 0.1))):
            self.t += 0.1
            self._to_companion(self.srv.due("companion", self.t))
            for c in self.b.poll(self.t):
                if isinstance(c, ParamSet):
                    self.param_sets.append(c)
                self.to_autopilot(bringup_msg(1, c))
            for k in range(5):
                self.srv.vehicle.step(0.02, self.t - 0.1 + 0.02 * (k + 1))
            if until is not None and self.b.phase is until:
                return


def test_param_set_is_checked_by_its_echo_then_the_vehicle_is_switched_to_follow() -> None:
    g = FollowGuidance(1, 10.0, HOME, (30.0, 0.0), ids.TARGET_SYSTEM)
    link = Link(g.params())
    link.run(30.0, until=Phase.FLY)
    names = [p for _, p in link.b.history]
    assert names[:4] == [Phase.REQUEST_STREAMS, Phase.WAIT_HEALTH, Phase.SET_PARAMS,
                         Phase.SET_GUIDED], names
    table = link.srv.params
    for name, value in g.params():  # every one set, and what the companion heard back
        assert table.get(name) == pytest.approx(value) == link.b.view.params[name]
    assert table.get("FOLL_OFS_X") == 0.0 and table.get("FOLL_OFS_Y") == 30.0
    assert table.get("FOLL_OFS_Z") == -10.0 and table.get("FOLL_SYSID") == ids.TARGET_SYSTEM
    assert len(link.param_sets) == len(g.params())  # all echoed at the first try
    link.run(3.0)
    assert link.srv.vehicle.mode is CopterMode.FOLLOW and link.b.phase is Phase.FLY
    link.run(3.0)  # FOLLOW heard: no more mode requests, no pilot seen
    assert link.b.phase is Phase.FLY and not link.b.pilot_has_it
    link.srv.vehicle.set_mode(CopterMode.LOITER)  # a pilot takes it
    link.run(3.0)
    assert link.b.phase is Phase.PILOT


def test_a_parameter_the_autopilot_refuses_holds_the_bring_up_and_is_sent_again() -> None:
    link = Link((("FOLL_ENABLE", 1.0), ("FOLL_OFS_X", 150.0)))  # beyond ArduCopter's +-100
    link.run(5.0)
    assert link.b.phase is Phase.SET_PARAMS and not link.srv.vehicle.armed
    assert link.b.view.params["FOLL_OFS_X"] == 0.0  # the echo says what it kept
    resent = [p.name for p in link.param_sets]
    assert resent.count("FOLL_OFS_X") >= 4 and resent.count("FOLL_ENABLE") == 1


# -- what the companion sends ------------------------------------------------------------


def test_the_estimate_goes_out_as_follow_target_with_its_bits_covariance_and_time() -> None:
    x = np.array([10.0, 20.0, 1.5, -2.0])
    P = np.diag([4.0, 9.0, 1.0, 1.0])
    msg = follow_target_of(Estimate(1, 12.3, FINAL_STAGE, x, P), ConstantVelocity(0.1), 0.1,
                           HOME)
    got = mc.Codec(1, 1).decode(mc.Codec(ids.TARGET_SYSTEM, ids.COMPANION_COMPONENT)
                                .encode(msg))[0]
    assert got.est_capabilities == POS | VEL and got.timestamp == 12_300
    assert list(got.vel) == pytest.approx([-2.0, 1.5, 0.0])  # north, east, down
    assert list(got.position_cov) == pytest.approx([9.0, 4.0, 9.0])  # N, E, down
    e, n, up = HOME.to_enu(got.lat / 1e7, got.lon / 1e7, got.alt)
    assert (e, n, up) == pytest.approx((10.0, 20.0, 0.0), abs=0.02)


def test_an_estimate_with_an_acceleration_sends_it_with_its_bit() -> None:
    x = np.array([10.0, 20.0, 1.5, -2.0, 0.25, -0.5])  # ENU, derivative-major
    msg = follow_target_of(Estimate(1, 12.3, FINAL_STAGE, x, np.eye(6)),
                           ConstantAcceleration(1e-3), 0.1, HOME)
    got = mc.Codec(1, 1).decode(mc.Codec(ids.TARGET_SYSTEM, ids.COMPANION_COMPONENT)
                                .encode(msg))[0]
    assert got.est_capabilities == POS | VEL | ACC
    assert list(got.acc) == pytest.approx([-0.5, 0.25, 0.0])  # north, east, down


def test_follow_guidance_refuses_what_it_cannot_fly_in_one_line() -> None:
    args: dict[str, Any] = dict(uav=1, altitude_m=20.0, home=HOME, global_setpoints=False,
                                offset_en_m=(30.0, 0.0), source_system=100,
                                autopilot="ardupilot", step_s=0.1)
    assert guidance_of("follow", **args).fly_mode == "follow"
    assert guidance_of("setpoints", **args).params() == ()
    for change, match in ((dict(offset_en_m=(0.0, 120.0)), "FOLL_OFS"),
                          (dict(autopilot="px4"), "px4"), (dict(step_s=0.2), "dt_s"),
                          (dict(), "--guidance must be")):
        name = "nonesuch" if not change else "follow"
        with pytest.raises(ValueError, match=match):
            guidance_of(name, **{**args, **change})


def test_the_companion_refuses_follow_on_px4_before_it_starts(
        capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        config_from_args(["--id", "1", "--scenario", str(PAPER), "--guidance", "follow",
                          "--autopilot-type", "px4"])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--guidance follow" in err and "px4" in err


# -- the goal, on a short run ---------------------------------------------------------------


def test_following_the_fused_estimate_holds_the_slot_and_never_resets() -> None:
    """1 Hz observations, 30 % lost, 3 s gaps, target at 5 m/s: the fused feed's slot error
    RMS within the goal, no reset of the follow estimate; the raw beacon resets in every
    gap and is several times worse (benchmarks/bench_follow.py, longer and more seeds)."""
    sys.path.insert(0, str(ROOT))
    from benchmarks.bench_follow import run

    r = run(duration_s=120.0, seed=1, sigma_m=1.5)
    assert r["fused"].rms_m <= 1.5 and r["fused"].resets == 0, r
    assert r["raw"].resets >= 1 and r["raw"].rms_m > 3 * r["fused"].rms_m, r


def test_the_shaping_passes_the_cv_estimates_velocity_error_and_ca_cuts_it() -> None:
    """At the paper's sensor noise (3 m) the CV feed's slot error grows in AP_Follow's
    shaping, not in the vehicle's position loop, and the constant-acceleration feed of the
    same observations, same run, flies the slot closer; so does the follow feed."""
    sys.path.insert(0, str(ROOT))
    from benchmarks.bench_follow import run

    r = run(duration_s=120.0, seed=1, sigma_m=3.0)
    cv, ca, feed = r["fused"], r["fused_ca"], r["feed"]
    assert cv.loop_rms_m < 0.3 and cv.shaped_rms_m > 1.3 * cv.estimate_rms_m, r
    assert ca.velocity_rms_m < 0.7 * cv.velocity_rms_m, r
    assert ca.rms_m < 0.8 * cv.rms_m and ca.resets == 0, r
    # the follow feed, on the CV estimate, without a PSD chosen for this target: as close
    assert feed.velocity_rms_m < 0.7 * cv.velocity_rms_m, r
    assert feed.rms_m < 0.8 * cv.rms_m and feed.rms_m < 1.05 * ca.rms_m and feed.resets == 0, r


# -- live -------------------------------------------------------------------------------------


def _start(args: list[str], log: Path) -> subprocess.Popen:
    with log.open("w") as out:
        return subprocess.Popen([sys.executable, *args], stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True, cwd=ROOT)


@pytest.mark.io
@pytest.mark.timeout(90)
def test_a_companion_flies_its_slot_in_follow_mode(tmp_path: Path) -> None:
    """The simulator and one companion with --guidance follow, on loopback UDP: the
    parameters set, the vehicle in FOLLOW on FOLLOW_TARGET at the step rate, near its slot."""
    base = free_base_port(8)
    common = ["--scenario", str(PAPER), "--base-port", str(base)]
    # the companion first: the simulator waits for the fleet's heartbeats, and ours is there
    uav = _start(["-m", "companion", "--id", "1", *common, "--guidance", "follow",
                  "--stats", str(tmp_path / "uav1.json")], tmp_path / "uav1.log")
    sim = _start(["-m", "sim", *common, "--speed", "8", "--duration", "40",
                  "--wait-followers", "5", "--gcs", "none", "--out", str(tmp_path)],
                 tmp_path / "sim.log")
    try:
        sim.wait(timeout=60)
    finally:
        for p in (uav, sim):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.wait(timeout=15)
    assert sim.returncode == 0, (tmp_path / "sim.log").read_text()[-2000:]
    stats = json.loads((tmp_path / "sim-stats.json").read_text())
    ap = stats["autopilots"]["1"]
    assert ap["mode"] == "FOLLOW", (ap, (tmp_path / "uav1.log").read_text()[-2000:])
    # 10 Hz from the first estimate: most of the 400 steps' FOLLOW_TARGET taken
    assert ap["counters"]["follow_target"] >= 300, ap
    phases = [p for _, p in json.loads((tmp_path / "uav1.json").read_text())["bringup"]]
    assert "set_params" in phases and "fly" in phases, phases
    done = subprocess.run([sys.executable, "-m", "fleettrack", "score", str(tmp_path),
                           "--json", str(tmp_path / "score.json")], capture_output=True,
                          text=True, cwd=ROOT, timeout=60)
    assert done.returncode == 0, done.stderr
    score = json.loads((tmp_path / "score.json").read_text())
    assert score["uavs"][0]["formation_median_m"] < 3.0, score["uavs"][0]


# -- fleettrack up --guidance follow ------------------------------------------------------


def _three(tmp_path: Path, radius_m: float | None = None) -> Path:
    """The nominal scenario with three followers (and another formation radius)."""
    text = (ROOT / "scenarios" / "nominal.toml").read_text().replace("uavs = 8", "uavs = 3")
    if radius_m is not None:
        text = text.replace("radius_m = 30.0", f"radius_m = {radius_m}")
    path = tmp_path / "three.toml"
    path.write_text(text)
    return path


@pytest.mark.io
def test_up_refuses_a_follow_fleet_it_cannot_fly_in_one_line(tmp_path: Path) -> None:
    """A slot beyond FOLL_OFS_*: one line naming what to fix, and nothing started."""
    out = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, "-m", "fleettrack", "up", str(_three(tmp_path, radius_m=150.0)),
         "--guidance", "follow", "--out", str(out), "--gcs", "none", "--mqtt", "none",
         "--quiet"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "--guidance follow" in lines[0] and "FOLL_OFS" in lines[0], lines
    assert not out.exists()
    helped = subprocess.run([sys.executable, "-m", "fleettrack", "up", "--help"],
                            capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert "--guidance {setpoints,follow}" in helped.stdout


@pytest.mark.fleet
@pytest.mark.timeout(120)
def test_up_flies_every_companion_in_follow_mode(tmp_path: Path) -> None:
    """`fleettrack up --guidance follow`: every companion gets the guidance, and each
    simulated ArduCopter flies FOLLOW on FOLLOW_TARGET near its slot."""
    out = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, "-m", "fleettrack", "up", str(_three(tmp_path)), "--guidance",
         "follow", "--duration", "40", "--speed", "8", "--out", str(out), "--gcs", "none",
         "--mqtt", "none", "--realtime", "off", "--quiet"],
        capture_output=True, text=True, cwd=ROOT, timeout=110)
    assert done.returncode == 0, done.stderr[-2000:]
    autopilots = json.loads((out / "sim-stats.json").read_text())["autopilots"]
    assert sorted(autopilots) == ["1", "2", "3"], autopilots
    for uav, ap in autopilots.items():
        assert ap["mode"] == "FOLLOW", (uav, ap)
        assert ap["counters"]["follow_target"] >= 300, (uav, ap)
    scored = subprocess.run([sys.executable, "-m", "fleettrack", "score", str(out), "--json",
                             str(tmp_path / "score.json")], capture_output=True, text=True,
                            cwd=ROOT, timeout=60)
    assert scored.returncode == 0, scored.stderr
    uavs = json.loads((tmp_path / "score.json").read_text())["uavs"]
    assert len(uavs) == 3 and all(u["formation_median_m"] < 3.0 for u in uavs), uavs
