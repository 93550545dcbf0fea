"""Real captures as target paths: fleettrack.targets.truth_from_tlog."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common

from fleettrack.mavlink.geo import Home
from fleettrack.scenario import load_scenario, parse_scenario
from fleettrack.targets import read_fixes, truth_from_tlog
from fleettrack.tlog.writer import TlogWriter

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
SMALL = DATA / "ardusub_small.tlog"
ZERO_FIXES = DATA / "ardusub_pymavlink_bug_2023-04-18_11-03-34.tlog"
HOME = Home(47.0, 8.0, 400.0)
T0_US = 1_700_000_000_000_000


def curve(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A smooth, turning path in ENU metres: east 20 sin(0.1 t), north 3 t."""
    return 20.0 * np.sin(0.1 * t), 3.0 * t


def curve_velocity(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return 2.0 * np.cos(0.1 * t), np.full_like(t, 3.0)


def write_capture(path: Path, duration_s: float = 60.0, rate_hz: float = 1.0, sysid: int = 1,
                  zero_at: tuple[int, ...] = (), jump_at: tuple[int, ...] = (),
                  extra: list[tuple[int, float]] | None = None) -> Path:
    """GLOBAL_POSITION_INT along `curve` from `sysid`; fixes numbered from 0."""
    mav = common.MAVLink(None, srcSystem=sysid, srcComponent=1)
    rows = []
    for i in range(int(duration_s * rate_hz) + 1):
        t = i / rate_hz
        e, n = (float(v) for v in curve(np.array(t)))
        if i in jump_at:
            e += 500.0
        lat, lon, alt = HOME.from_enu(e, n, 0.0)
        lat_e7, lon_e7 = round(lat * 1e7), round(lon * 1e7)
        if i in zero_at:
            lat_e7 = lon_e7 = 0
        msg = mav.global_position_int_encode(int(1000 + t * 1000), lat_e7, lon_e7,
                                             round(alt * 1000), 0, 0, 0, 0, 65535)
        rows.append((T0_US + int(t * 1e6), bytes(msg.pack(mav))))
    for other, t in extra or []:
        m2 = common.MAVLink(None, srcSystem=other, srcComponent=1)
        msg = m2.global_position_int_encode(int(t * 1000), 470_000_000, 80_000_000, 0, 0, 0, 0,
                                            0, 65535)
        rows.append((T0_US + int(t * 1e6), bytes(msg.pack(m2))))
    rows.sort(key=lambda r: r[0])
    with TlogWriter(path) as w:
        for t_us, raw in rows:
            w.write(t_us, raw)
    return path


def scenario(duration_s: float = 50.0, model: str = "cv", position=(5.0, -5.0)):
    return parse_scenario({"run": {"duration_s": duration_s, "dt_s": 0.1},
                           "target": {"model": model, "position_m": list(position)}})


def expected(sc, t: np.ndarray) -> np.ndarray:
    e, n = curve(t)
    e0, n0 = curve(np.array(0.0))
    return np.stack([e - e0 + sc.target.position_m[0], n - n0 + sc.target.position_m[1]], -1)


def test_interpolates_a_1hz_stream_onto_the_clock(tmp_path):
    sc = scenario()
    truth = truth_from_tlog(write_capture(tmp_path / "c.tlog"), sc)
    t = sc.dt_s * np.arange(1, sc.steps + 1)
    assert truth.shape == (sc.steps, 4)
    err = np.linalg.norm(truth[:, :2] - expected(sc, t), axis=-1)
    assert err.max() < 0.1, err.max()
    ve, vn = curve_velocity(t)
    verr = np.hypot(truth[:, 2] - ve, truth[:, 3] - vn)
    assert np.percentile(verr, 95) < 0.05 and verr.max() < 0.2, (verr.max(), verr.mean())


def test_skips_zero_fixes_and_jumps_and_says_so(tmp_path, caplog):
    sc = scenario()
    path = write_capture(tmp_path / "c.tlog", zero_at=(10, 11, 30), jump_at=(20,))
    with caplog.at_level(logging.WARNING, logger="fleettrack.targets"):
        truth = truth_from_tlog(path, sc)
    text = caplog.text
    assert "skipped 3 zero fixes" in text and "skipped 1 fixes" in text, text
    fx = read_fixes(path)
    assert (fx.zero_fixes, fx.jumps) == (3, 1)
    t = sc.dt_s * np.arange(1, sc.steps + 1)
    err = np.linalg.norm(truth[:, :2] - expected(sc, t), axis=-1)
    assert err.max() < 0.25, err.max()
    assert np.hypot(truth[:, 2], truth[:, 3]).max() < 4.0  # no 500 m blip


def test_short_capture_holds_the_last_position(tmp_path, caplog):
    sc = scenario(duration_s=30.0)
    path = write_capture(tmp_path / "c.tlog", duration_s=20.0)
    with caplog.at_level(logging.WARNING, logger="fleettrack.targets"):
        truth = truth_from_tlog(path, sc)
    assert "holds its last position" in caplog.text
    tail = truth[sc.dt_s * np.arange(1, sc.steps + 1) > 20.0]
    assert np.all(tail[:, 2:] == 0.0)
    assert np.ptp(tail[:, :2], axis=0).max() == 0.0


def test_lti_model_gives_positions_only(tmp_path):
    sc = scenario(model="lti")
    truth = truth_from_tlog(write_capture(tmp_path / "c.tlog"), sc)
    assert truth.shape == (sc.steps, 2)


def test_picks_the_system_with_most_fixes_or_the_one_asked_for(tmp_path):
    path = write_capture(tmp_path / "c.tlog", sysid=7,
                         extra=[(3, t) for t in (1.0, 2.0, 3.0)])
    assert read_fixes(path).sysid == 7
    assert read_fixes(path, sysid=3).sysid == 3
    with pytest.raises(ValueError, match="system 9"):
        read_fixes(path, sysid=9)


def test_clear_errors(tmp_path):
    sc = scenario()
    with pytest.raises(ValueError, match="no such capture"):
        truth_from_tlog(tmp_path / "missing.tlog", sc)
    empty = tmp_path / "empty.tlog"
    mav = common.MAVLink(None, srcSystem=1, srcComponent=1)
    with TlogWriter(empty) as w:
        w.write(T0_US, bytes(mav.heartbeat_encode(2, 3, 0, 0, 4).pack(mav)))
    with pytest.raises(ValueError, match=r"empty\.tlog.*no GLOBAL_POSITION_INT"):
        truth_from_tlog(empty, sc)


@pytest.mark.heavy
@pytest.mark.skipif(not ZERO_FIXES.exists(), reason="real capture not available")
def test_capture_with_only_zero_fixes_is_refused():
    with pytest.raises(ValueError, match="only zero fixes"):
        truth_from_tlog(ZERO_FIXES, scenario())


@pytest.mark.skipif(not SMALL.exists(), reason="real capture not available")
def test_real_capture_loads_as_a_plausible_path():
    sc = load_scenario(REPO / "scenarios" / "real-flight.toml")
    truth = truth_from_tlog(SMALL, sc)
    assert truth.shape == (sc.steps, 4) and np.all(np.isfinite(truth))
    assert np.allclose(truth[0, :2], sc.target.position_m, atol=0.1)
    speed = np.hypot(truth[:, 2], truth[:, 3])
    accel = np.linalg.norm(np.diff(truth[:, 2:], axis=0), axis=-1) / sc.dt_s
    assert speed.max() < 1.5 and accel.max() < 3.0, (speed.max(), accel.max())
    # the velocity is the derivative of the position
    dpos = np.diff(truth[:, :2], axis=0) / sc.dt_s
    mid = 0.5 * (truth[1:, 2:] + truth[:-1, 2:])
    assert np.abs(dpos - mid).max() < 0.01


@pytest.mark.skipif(not SMALL.exists(), reason="real capture not available")
@pytest.mark.slow  # a Monte Carlo over the real capture (~1 s)
def test_fleet_tracks_the_real_capture_well():
    """The goal: every follower's estimate RMSE < 0.5 x the raw measurement RMSE."""
    from fleettrack.evaluation.montecarlo import evaluate

    sc = load_scenario(REPO / "scenarios" / "real-flight.toml")
    summary = evaluate(sc, 4, 1, truth=truth_from_tlog(SMALL, sc))
    raw = sc.sensor.sigma_m * math.sqrt(2.0)  # what a follower without observations would get
    for u in summary["uavs"]:
        meas = u["rmse_measurement_m"] or raw  # UAV-5 is under LOC in the scored window
        assert u["rmse_estimate_m"] < 0.5 * meas, u
