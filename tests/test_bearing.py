"""Relative detections: the measurement model, its EKF update, the rules that take it."""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from fleettrack.core import bearing, models
from fleettrack.core.follower import Follower, FollowerConfig, FusionConfig
from fleettrack.core.kalman import TrackFilter
from fleettrack.core.types import Detection
from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.evaluation.relative import score_relative
from fleettrack.mavlink import messages
from fleettrack.scenario import ScenarioError, load_scenario, parse_scenario
from fleettrack.scenario.detector import detect


def detection(x: np.ndarray, vehicle: tuple[float, float, float], *, elevation: bool = False,
              rng: bool = False, target_up: float | None = None) -> Detection:
    az, el, r = bearing.line_of_sight(vehicle, (float(x[0]), float(x[1]), target_up or 0.0))
    return Detection(1.0, vehicle, az, math.radians(1.0) ** 2,
                     el if elevation else None, math.radians(1.0) ** 2,
                     r if rng else None, 4.0, target_up)


@pytest.mark.parametrize("elevation,rng,up", [(False, False, None), (True, True, 0.0),
                                              (False, True, None), (True, False, 2.0)])
def test_jacobian_is_the_derivative_of_h(elevation, rng, up):
    x = np.array([12.0, -7.0, 1.0, 2.0])
    det = detection(np.array([0.0, 0.0]), (3.0, 4.0, 25.0), elevation=elevation, rng=rng,
                    target_up=up)
    H = bearing.jacobian(x, det)
    num = np.empty_like(H)
    for j in range(4):
        d = np.zeros(4)
        d[j] = 1e-6
        num[:, j] = (bearing.h(x + d, det) - bearing.h(x - d, det)) / 2e-6
    np.testing.assert_allclose(H, num, atol=1e-8)
    assert H.shape[0] == 1 + (elevation and up is not None) + rng


def test_residual_wraps_the_bearing():
    a, b = np.array([math.radians(179.0)]), np.array([math.radians(-179.0)])
    assert bearing.residual(a, b)[0] == pytest.approx(math.radians(-2.0))


def test_body_frame_angles_turn_with_the_attitude():
    # level, yawed east: straight ahead is azimuth 90 deg; 10 deg right of it, 100 deg
    az, el = bearing.from_body(math.radians(10.0), 0.0, (0.0, 0.0, math.pi / 2))
    assert math.degrees(az) == pytest.approx(100.0)
    assert el == pytest.approx(0.0, abs=1e-12)
    # pitched down 30 deg, the image centre is 30 deg below the horizon
    az, el = bearing.from_body(0.0, 0.0, (0.0, math.radians(-30.0), 0.0))
    assert (math.degrees(az), math.degrees(el)) == pytest.approx((0.0, -30.0))
    g = np.random.default_rng(3)
    for _ in range(50):
        att = tuple(g.uniform(-0.5, 0.5, 2)) + (g.uniform(-math.pi, math.pi),)
        ax, ay = g.uniform(-0.6, 0.6, 2)
        back = bearing.to_body(*bearing.from_body(ax, ay, att), att)
        assert back == pytest.approx((ax, ay), abs=1e-9)


def test_ekf_update_is_filterpy_ekf_and_the_linearized_information():
    model = models.ConstantVelocity(0.1)
    x0 = np.array([10.0, 5.0, 1.0, 0.0])
    P0 = np.diag([25.0, 25.0, 4.0, 4.0])
    det = Detection(1.0, (-20.0, 0.0, 10.0), math.radians(80.0), math.radians(1.0) ** 2,
                    range_m=28.0, range_var_m2=1.0)
    f = TrackFilter(model, x0, P0, 1.0)
    f.update_detection(det, scale=2.0)
    # information form, linearized at the prior: Y+ = Y + H'(R/2)^-1 H,
    # y+ = Y x0 + H'(R/2)^-1 (z - h(x0) + H x0)
    z, R = bearing.measured(det)
    H = bearing.jacobian(x0, det)
    Ri = np.linalg.inv(R / 2.0)
    Y = np.linalg.inv(P0) + H.T @ Ri @ H
    y = np.linalg.inv(P0) @ x0 + H.T @ Ri @ (bearing.residual(z, bearing.h(x0, det)) + H @ x0)
    np.testing.assert_allclose(f.P, np.linalg.inv(Y), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(f.x, np.linalg.solve(Y, y), rtol=1e-9)


def follower(rule: str, uav: int = 1) -> Follower:
    cfg = FollowerConfig(uav, 4, models.ConstantVelocity(0.1), 0.1, FusionConfig(rule))
    return Follower(cfg, np.zeros(4), np.diag([100.0, 100.0, 4.0, 4.0]), 0.0)


def test_relay_refuses_a_detection_with_one_line():
    det = Detection(0.1, (30.0, 0.0, 10.0), -math.pi / 2, 1e-4)
    with pytest.raises(ValueError, match=r"^fusion rule 'relay' fuses position observations "
                                         r"only.*use fusion.rule = 'icf' or 'ci' or 'local'$"):
        follower("relay").begin_step(0.1, det)


@pytest.mark.parametrize("rule", ["local", "icf", "ci"])
def test_a_rule_takes_a_detection(rule):
    f = follower(rule)
    det = Detection(0.1, (30.0, 0.0, 10.0), math.radians(-80.0), 1e-4)
    start = f.begin_step(0.1, det)
    assert f.counters.observations_used == 1
    est = f.advance() if f.in_step else start.message
    while f.in_step:
        est = f.advance()
    # the bearing moved the estimate off the line of sight it contradicted (north of 0)
    assert est.x[1] > 0.5


# -- the scenario's detector and the per-follower reference ------------------------------

BEARING = Path(__file__).resolve().parents[1] / "scenarios" / "bearing.toml"


def bearing_scenario(**changes: object) -> str:
    """scenarios/bearing.toml with `table__key=value` set (replaced, or added)."""
    text = BEARING.read_text()
    for key, value in changes.items():
        table, name = key.split("__")
        line = re.compile(rf"^{name} = .*$", re.M)
        section = text.index(f"[{table}]\n")
        found = line.search(text, section)
        if found is not None and "\n[" not in text[section + 1:found.start()]:
            text = text[:found.start()] + f"{name} = {value}" + text[found.end():]
        else:
            text = text.replace(f"[{table}]\n", f"[{table}]\n{name} = {value}\n", 1)
    return text


@pytest.mark.parametrize("changes,message", [
    ({"fusion__rule": '"relay"'}, r"^sensor.kind \"bearing\": fusion rule 'relay' fuses "
                                  r"position observations only"),
    ({"fdi__sensor_test": '"neighbours"'}, r"^fdi.sensor_test: \"neighbours\" reads"),
    ({"sensor__fov_deg": "0"}, r"^sensor.fov_deg: must be > 0"),
    ({"sensor__kind": '"sonar"'}, r"^sensor.kind: 'sonar' is not one of position, bearing"),
])
def test_a_bearing_scenario_refuses_what_cannot_run(changes, message):
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(tomllib.loads(bearing_scenario(**changes)))


def test_the_adaptive_model_and_the_batch_engine_say_no():
    text = BEARING.read_text().replace('model = "cv"', 'model = "adaptive"')
    with pytest.raises(ScenarioError, match=r"^sensor.kind \"bearing\": the adaptive model"):
        parse_scenario(tomllib.loads(text))
    sc = load_scenario(BEARING)
    with pytest.raises(ValueError, match=r"^sensor.kind \"bearing\": the Monte Carlo engine "
                                         r"models position sensors only"):
        evaluate(sc, 1, 1)


def test_the_detector_sees_only_inside_its_field_of_view_and_range():
    sensor = load_scenario(BEARING).sensor  # 90 deg, 200 m
    noise = (0.0, 0.0)
    ahead = detect(sensor, 1.0, (0.0, 0.0, 0.0), 0.0, (10.0, 50.0, 0.0), noise)
    assert ahead is not None and ahead.bearing_rad == pytest.approx(math.atan2(10.0, 50.0))
    assert ahead.range_m is None
    assert detect(sensor, 1.0, (0.0, 0.0, 0.0), 0.0, (60.0, 50.0, 0.0), noise) is None  # 50 deg
    assert detect(sensor, 1.0, (0.0, 0.0, 0.0), 0.0, (0.0, 201.0, 0.0), noise) is None
    assert detect(sensor, 1.0, (0.0, 0.0, 0.0), math.pi, (0.0, -150.0, 0.0), noise) is not None
    noisy = detect(sensor, 1.0, (0.0, 0.0, 0.0), 0.0, (0.0, 50.0, 0.0), (2.0, 0.0))
    assert noisy is not None and math.degrees(noisy.bearing_rad) == pytest.approx(2.0)


@pytest.mark.heavy
def test_fused_bearings_hold_the_track_that_one_follower_loses():
    sc = load_scenario(BEARING)
    sc = dataclasses.replace(sc, duration_s=30.0, score_from_s=10.0)
    fused = score_relative(sc, 1, 7)
    assert fused.fleet_rmse_m < 1.5
    assert fused.nees.min() > 0.7 and fused.nees.max() < 1.5
    assert fused.lost_runs.sum() == 0 and fused.detected.min() == 1.0
    alone = score_relative(dataclasses.replace(sc, fusion=FusionConfig("local", 3)), 1, 7)
    assert alone.lost_runs.sum() >= sc.n_uavs // 2
    assert alone.fleet_rmse_m > 10.0


# -- LANDING_TARGET on the wire ----------------------------------------------------------


def test_a_landing_target_decodes_to_the_line_of_sight_it_was_made_from():
    from fleettrack.mavlink.codec import Codec
    from fleettrack.mavlink.generated import fleettrack as dialect

    tx, rx = Codec(1, 191), Codec(2, 191)
    g = np.random.default_rng(11)
    for _ in range(20):
        vehicle = (float(g.uniform(-50, 50)), float(g.uniform(-50, 50)), 20.0)
        target = (vehicle[0] + float(g.uniform(-40, 40)), vehicle[1] + float(g.uniform(-40, 40)),
                  0.0)
        az, el, rng = bearing.line_of_sight(vehicle, target)
        att = (float(g.uniform(-0.2, 0.2)), float(g.uniform(-0.2, 0.2)), az + g.uniform(-0.5, 0.5))
        ax, ay = bearing.to_body(az, el, att)
        sent = messages.landing_target_msg(2.5, ax, ay, distance_m=rng)
        local = dialect.MAVLink_local_position_ned_message(2500, vehicle[1], vehicle[0],
                                                           -vehicle[2], 0.0, 0.0, 0.0)
        attitude = dialect.MAVLink_attitude_message(2500, *att, 0.0, 0.0, 0.0)
        [got, lp, at] = rx.decode(b"".join(tx.encode(m) for m in (sent, local, attitude)))
        pose = messages.pose_from_msgs(lp, at)
        det = messages.detection_from_landing_target(got, pose, 1e-4, range_var_m2=1.0,
                                                     elevation_var_rad2=1e-4, target_up_m=0.0)
        assert det.t_s == 2.5 and det.vehicle_m == pytest.approx(vehicle, abs=1e-5)
        assert bearing.wrap(det.bearing_rad - az) == pytest.approx(0.0, abs=1e-5)  # float32
        assert det.elevation_rad == pytest.approx(el, abs=1e-5)
        assert det.range_m == pytest.approx(rng, rel=1e-6)
        # the model at the true target predicts what was measured
        z, _ = bearing.measured(det)
        r = bearing.residual(z, bearing.h(np.array([target[0], target[1], 0.0, 0.0]), det))
        np.testing.assert_allclose(r, 0.0, atol=1e-4)
    # no range configured (or distance 0): a bearing and nothing more
    bare = rx.decode(tx.encode(messages.landing_target_msg(1.0, 0.1, 0.0)))[0]
    det = messages.detection_from_landing_target(bare, pose, 1e-4, range_var_m2=1.0)
    assert det.range_m is None and det.elevation_rad is None


def test_a_landing_target_in_another_frame_is_refused():
    with pytest.raises(ValueError, match=r"^LANDING_TARGET frame must be MAV_FRAME_BODY_FRD"):
        messages.landing_target_msg(1.0, 0.0, 0.0, frame=8)
    msg = messages.landing_target_msg(1.0, 0.0, 0.0)
    msg.frame = 8
    pose = messages.VehiclePose((0.0, 0.0, 10.0), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"^LANDING_TARGET frame 8 is neither"):
        messages.detection_from_landing_target(msg, pose, 1e-4)
    # a local-frame detection is not turned by the attitude: angle_x is the azimuth
    local = messages.landing_target_msg(1.0, 0.3, 0.0, frame=1)
    turned = messages.VehiclePose((0.0, 0.0, 10.0), (0.1, 0.2, 2.0))
    assert messages.detection_from_landing_target(local, turned, 1e-4).bearing_rad == \
        pytest.approx(0.3, abs=1e-6)
