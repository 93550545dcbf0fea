"""The follow feed (`core.follow_feed`): the adaptive constant-acceleration filter a
companion flying `--guidance follow` runs on what the fleet's estimate learns each step."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_scene

from companion.guidance import FollowGuidance
from fleettrack.core import models
from fleettrack.core.follow_feed import FollowFeed
from fleettrack.core.kalman import TrackFilter
from fleettrack.core.types import FINAL_STAGE, Estimate, Observation
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.mavlink.enums import (
    FOLLOW_TARGET_CAP_ACCEL,
    FOLLOW_TARGET_CAP_POS,
    FOLLOW_TARGET_CAP_VEL,
)
from fleettrack.mavlink.geo import Home

DT = 0.1
ACCEL = np.array([0.4, -0.3])


def _truth(t: float) -> np.ndarray:
    """A target accelerating steadily from (8, 6) m/s."""
    return np.array([8.0, 6.0]) * t + 0.5 * ACCEL * t * t


def _fleet_and_feed(fleet_model: models.MotionModel, steps: int, seed: int
                    ) -> tuple[FollowFeed, TrackFilter, list[tuple[np.ndarray, np.ndarray]]]:
    """A fleet's estimate as one filter (its centralized twin) on 4 observers at 1 Hz, the
    feed on it, and an AdaptiveCA filter run straight on the same observations (each
    step's observations combined in information form: what the feed can recover)."""
    rng = np.random.default_rng(seed)
    n = models.AXES * fleet_model.order
    x0 = np.zeros(n)
    P0 = np.diag([9.0, 9.0, 100.0, 100.0][:n])
    fleet = TrackFilter(fleet_model, x0, P0, 0.0)
    feed = FollowFeed(fleet_model)
    direct: TrackFilter | None = None
    outs = []
    R = np.eye(2) * 9.0
    for k in range(steps + 1):
        t = k * DT
        zs = [_truth(t) + rng.normal(0.0, 3.0, 2) for _ in range(4)] if k % 10 == 5 else []
        if k:
            fleet.predict_to(t)
        z_c = R_c = None
        if zs:
            info = sum(np.linalg.inv(R) for _ in zs)
            R_c = np.linalg.inv(info)
            z_c = R_c @ sum(np.linalg.inv(R) @ z for z in zs)
        if k:
            fleet.adapt(z_c, R_c)
            for z in zs:
                fleet.update(z, R)
            extra = fleet.inflation()
            if extra is not None:
                fleet.set_state(fleet.x, fleet.P + extra)
        x_feed, P_feed = feed.step(Estimate(1, t, FINAL_STAGE, fleet.x.copy(), fleet.P.copy()))
        if direct is None:
            direct = TrackFilter(models.AdaptiveCA(), x_feed, P_feed, t)
        else:
            direct.predict_to(t)
            direct.adapt(z_c, R_c)
            if z_c is not None and R_c is not None:
                direct.update(z_c, R_c)
            extra = direct.inflation()
            assert extra is not None
            direct.set_state(direct.x, direct.P + extra)
        outs.append((x_feed, direct.x.copy()))
    assert direct is not None
    return feed, direct, outs


def test_the_feed_is_the_adaptive_ca_filter_of_the_fleets_observations() -> None:
    """Oracle: on a fleet whose estimate is one filter of a fixed model, the feed's
    estimate is the AdaptiveCA filter run on the same observations (to rounding), and
    it carries the target's acceleration that the fleet's model has not."""
    feed, _, outs = _fleet_and_feed(models.ConstantVelocity(0.05), 400, seed=3)
    for x_feed, x_direct in outs:
        np.testing.assert_allclose(x_feed, x_direct, rtol=1e-6, atol=1e-6)
    assert feed.observations == 40 and feed.restarts == 0
    assert np.linalg.norm(outs[-1][0][4:6] - ACCEL) < 0.2, outs[-1][0]


def test_on_an_adaptive_fleet_the_feed_takes_its_inflation_off() -> None:
    """An AdaptiveCV fleet publishes its posterior plus its level's inflation. The feed
    reads the level on the steps without observations: it takes exactly the steps with
    observations, and once the levels have settled (20 s) it is within 0.5 m of the
    direct filter (the level moves a little within each observation's step)."""
    feed, _, outs = _fleet_and_feed(models.AdaptiveCV(), 400, seed=3)
    assert feed.observations == 40 and feed.restarts == 0 and feed.inflation > 0
    late = np.array([a - b for a, b in outs[200:]])
    assert np.abs(late[:, :2]).max() < 0.5 and np.abs(late[:, 4:]).max() < 0.05
    assert np.linalg.norm(outs[-1][0][4:6] - ACCEL) < 0.2, outs[-1][0]


def test_the_feed_restarts_from_a_fleet_estimate_it_cannot_have_come_from() -> None:
    """A fleet estimate far outside the feed's gate (a reset) starts the feed again there;
    the same step given twice changes nothing."""
    feed = FollowFeed(models.ConstantVelocity(0.05))
    P = np.diag([1.0, 1.0, 0.5, 0.5])
    x = np.array([0.0, 0.0, 5.0, 0.0])
    first = feed.step(Estimate(1, 0.0, FINAL_STAGE, x, P))
    again = feed.step(Estimate(1, 0.0, FINAL_STAGE, x, P))
    np.testing.assert_array_equal(first[0], again[0])
    moved = feed.step(Estimate(1, 0.1, FINAL_STAGE, np.array([100.0, 0.0, 5.0, 0.0]), 0.5 * P))
    assert feed.restarts == 1 and moved[0][0] == 100.0 and moved[0][4:].tolist() == [0, 0]


def test_follow_guidance_sends_the_feeds_acceleration_from_a_cv_fleet() -> None:
    """A three-follower ICF fleet on a CV model, observations at 1 Hz: by default the
    FOLLOW_TARGET carries POS, VEL and ACCEL, its acceleration near the target's; with
    `[follow] model = "fleet"` it carries the fused estimate's, without ACCEL."""
    scene = make_scene(n=3, q_a=0.05, x0=np.array([0.0, 0.0, 8.0, 6.0]))
    home = Home(47.0, 8.0, 400.0)
    kinds = {name: FollowGuidance(1, 20.0, home, (30.0, 0.0), 100, feed_model=name)
             for name in ("adaptive-ca", "fleet")}
    rng = np.random.default_rng(5)
    decoder = mc.Codec(1, 1)
    encoder = mc.Codec(ids.TARGET_SYSTEM, ids.COMPANION_COMPONENT)
    got = {}
    for k in range(1, 401):
        t = k * DT
        obs: dict[int, Observation | None] = {
            i: Observation(t, tuple(_truth(t) + rng.normal(0.0, 3.0, 2)), (9.0, 9.0))
            for i in (1, 2, 3)} if k % 10 == 0 else {}
        scene.step(t, obs)
        for name, guidance in kinds.items():
            (msg,) = guidance.messages(scene.followers[0], flying=True)
            got[name] = decoder.decode(encoder.encode(msg))[0]
    pos_vel = FOLLOW_TARGET_CAP_POS | FOLLOW_TARGET_CAP_VEL
    feed, fleet = got["adaptive-ca"], got["fleet"]
    assert feed.est_capabilities == pos_vel | FOLLOW_TARGET_CAP_ACCEL
    assert fleet.est_capabilities == pos_vel
    north, east = ACCEL[1], ACCEL[0]
    assert list(feed.acc[:2]) == pytest.approx([north, east], abs=0.2)
    assert kinds["adaptive-ca"]._feed[0].restarts == 0


def test_the_shaping_limits_are_set_at_bring_up_only_when_named() -> None:
    """FOLL_ACCEL_NE and FOLL_JERK_NE join the bring-up's parameters when the scenario's
    [follow] names them; otherwise the autopilot keeps its own (older ArduPilot versions
    have neither, and the bring-up waits for every echo)."""
    home = Home(47.0, 8.0, 400.0)
    plain = dict(FollowGuidance(1, 20.0, home, (30.0, 0.0), 100).params())
    shaped = dict(FollowGuidance(1, 20.0, home, (30.0, 0.0), 100,
                                 shaping=(5.0, 20.0)).params())
    assert "FOLL_ACCEL_NE" not in plain and "FOLL_JERK_NE" not in plain
    assert shaped["FOLL_ACCEL_NE"] == 5.0 and shaped["FOLL_JERK_NE"] == 20.0
    assert {k: v for k, v in shaped.items() if not k.endswith("_NE")} == plain
