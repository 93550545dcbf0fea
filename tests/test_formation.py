"""Formation slots on a circle around the estimate; the Follower's setpoint."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleettrack.core.formation import Formation
from fleettrack.core.types import Setpoint
from tests.conftest import make_scene, observe


@pytest.mark.parametrize("n", [1, 3, 8, 13])
def test_slots_are_evenly_spaced_on_the_circle(n: int) -> None:
    f = Formation(n, 30.0)
    pts = np.array([f.slot_offset(i) for i in range(1, n + 1)])
    np.testing.assert_allclose(np.hypot(pts[:, 0], pts[:, 1]), 30.0, rtol=1e-12)
    np.testing.assert_allclose(pts[0], [30.0, 0.0], atol=1e-12)  # UAV-1 due east
    if n > 1:
        angles = np.unwrap(np.arctan2(pts[:, 1], pts[:, 0]))
        np.testing.assert_allclose(np.diff(angles), 2 * math.pi / n, rtol=1e-12)
        np.testing.assert_allclose(pts.sum(axis=0), 0.0, atol=1e-9)  # centred on the target


def test_phase_rotates_every_slot() -> None:
    f = Formation(4, 10.0, phase_rad=math.pi / 2)
    np.testing.assert_allclose(f.slot_offset(1), [0.0, 10.0], atol=1e-12)
    np.testing.assert_allclose(f.slot_offset(2), [-10.0, 0.0], atol=1e-12)


def test_setpoint_moves_with_the_target() -> None:
    f = Formation(8, 30.0)
    sp = f.setpoint(3, 12.5, (100.0, -20.0), (8.0, 6.0))
    assert isinstance(sp, Setpoint)
    assert sp.t_s == 12.5
    np.testing.assert_allclose(sp.position_m, [100.0, -20.0 + 30.0], atol=1e-12)
    assert sp.velocity_mps == (8.0, 6.0)
    assert f.setpoint(1, 0.0, (0.0, 0.0)).velocity_mps == (0.0, 0.0)


@pytest.mark.parametrize(("n", "radius", "uav"), [(0, 1.0, 1), (3, -1.0, 1), (3, 1.0, 0),
                                                   (3, 1.0, 4)])
def test_invalid_formations_and_slots(n, radius, uav) -> None:
    with pytest.raises(ValueError):
        Formation(n, radius).slot_offset(uav)


def test_follower_setpoint_from_its_published_estimate() -> None:
    rng = np.random.default_rng(3)
    scene = make_scene(4)
    with pytest.raises(RuntimeError):
        scene.followers[0].setpoint()
    for k in range(1, 100):
        t = 0.1 * k
        scene.step(t, {i: observe(rng, t) for i in range(1, 5)})
    for f in scene.followers:
        sp = f.setpoint()
        x = f.final.x
        dx, dy = f.formation.slot_offset(f.config.uav)
        assert sp.t_s == pytest.approx(9.9)
        np.testing.assert_allclose(sp.position_m, [x[0] + dx, x[1] + dy], rtol=1e-12)
        np.testing.assert_allclose(sp.velocity_mps, x[2:], rtol=1e-12)
        np.testing.assert_allclose(sp.velocity_mps, [8.0, 6.0], atol=0.5)
