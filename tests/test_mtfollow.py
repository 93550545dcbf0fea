"""The formation's choice of the tracks it follows: the named target's, kept through a
crossing, re-acquired after a loss; the group's centroid; the scenario key."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fleettrack.core.multitarget.follow import NamedTarget, TrackFollow
from fleettrack.core.multitarget.types import Track, TrackStatus
from fleettrack.scenario import ScenarioError, load_scenario
from fleettrack.scenario.mtlive import track_follow

ROOT = Path(__file__).resolve().parents[1]
C = TrackStatus.CONFIRMED


def _tr(tid: int, t: float, x: float, y: float, vx: float = 0.0, vy: float = 0.0,
        status: TrackStatus = C) -> Track:
    return Track(tid, t, np.array([x, y, vx, vy]), np.eye(4), status)


def test_it_picks_the_confirmed_track_nearest_the_named_start() -> None:
    f = TrackFollow([NamedTarget(0.0, (10.0, 0.0))])
    assert f.update(0.1, [_tr(1, 0.1, 11.0, 0.0, status=TrackStatus.TENTATIVE)]) is None
    got = f.update(0.2, [_tr(1, 0.2, 11.0, 0.0, status=TrackStatus.TENTATIVE),
                         _tr(2, 0.2, 0.0, 0.0), _tr(3, 0.2, 9.0, 1.0)])
    assert got == (9.0, 1.0) and f.held == [3]


def test_it_waits_for_the_named_targets_birth() -> None:
    f = TrackFollow([NamedTarget(5.0, (10.0, 0.0))])
    assert f.update(1.0, [_tr(3, 1.0, 10.0, 0.0)]) is None and f.held == [None]
    assert f.update(5.0, [_tr(3, 5.0, 10.0, 0.0)]) == (10.0, 0.0)


def test_it_keeps_the_fleet_id_through_a_crossing() -> None:
    """Two targets cross: at the crossing the other track is nearer the start; the id holds."""
    f = TrackFollow([NamedTarget(0.0, (-10.0, 0.0))])
    for k in range(21):
        t = k * 1.0
        a = _tr(7, t, -10.0 + t, 0.0, 1.0, 0.0)  # the named one, east
        b = _tr(8, t, 10.0 - t, 0.0, -1.0, 0.0)  # the other, west
        got = f.update(t, [b, a])
        assert f.held == [7] and got == (a.x[0], 0.0)


def test_it_reacquires_the_track_nearest_the_prediction_after_a_loss() -> None:
    f = TrackFollow([NamedTarget(0.0, (0.0, 0.0))])
    f.update(0.0, [_tr(1, 0.0, 0.0, 0.0, 2.0, 0.0), _tr(2, 0.0, 30.0, 0.0)])
    assert f.update(3.0, [_tr(2, 3.0, 30.0, 0.0)]) == (30.0, 0.0)  # only another left
    f = TrackFollow([NamedTarget(0.0, (0.0, 0.0))])
    f.update(0.0, [_tr(1, 0.0, 0.0, 0.0, 2.0, 0.0)])
    # lost; two new tracks: the start's neighbour, and the one where it went (2 m/s x 5 s)
    got = f.update(5.0, [_tr(4, 5.0, 1.0, 0.0), _tr(5, 5.0, 10.5, 0.0)])
    assert f.held == [5] and got == (10.5, 0.0) and f.reacquired == 1


def test_a_target_past_its_end_is_followed_no_more() -> None:
    f = TrackFollow([NamedTarget(0.0, (0.0, 0.0), death_s=5.0), NamedTarget(0.0, (9.0, 0.0))])
    assert f.update(4.0, [_tr(1, 4.0, 0.0, 0.0), _tr(2, 4.0, 10.0, 0.0)]) == (5.0, 0.0)
    assert f.update(5.0, [_tr(1, 5.0, 0.0, 0.0), _tr(2, 5.0, 10.0, 0.0)]) == (10.0, 0.0)
    assert f.held == [None, 2]


def test_a_group_takes_distinct_tracks_and_centres_on_their_mean() -> None:
    f = TrackFollow([NamedTarget(0.0, (0.0, 0.0)), NamedTarget(0.0, (0.5, 0.0))])
    got = f.update(0.0, [_tr(1, 0.0, 0.2, 0.0), _tr(2, 0.0, 20.0, 0.0),
                         _tr(3, 0.0, 90.0, 0.0)])
    assert f.held == [1, 2] and got == pytest.approx((10.1, 0.0))


def _scenario(tmp_path: Path, follow: str) -> Path:
    text = (ROOT / "scenarios" / "williams15.toml").read_text().replace(
        "[targets]\n", f"[targets]\nfollow = {follow}\n")
    path = tmp_path / "follow.toml"
    path.write_text(text)
    return path


def test_the_scenario_names_the_followed_targets_by_their_start(tmp_path: Path) -> None:
    sc = load_scenario(_scenario(tmp_path, "[2, 0]"))
    assert sc.targets is not None and sc.targets.follow == (2, 0)
    f = track_follow(sc)
    assert f is not None and len(f.targets) == 2
    # converging: target 0 ends at the meeting (the middle step), target 2 lives on
    assert f.targets[1].death_s < sc.duration_s and f.targets[0].death_s == float("inf")
    assert track_follow(load_scenario(ROOT / "scenarios" / "williams15.toml")) is None


@pytest.mark.parametrize("bad", ["4", "-1", "[]", "[1, 1]", "true", "\"x\""])
def test_a_follow_out_of_range_is_refused_in_one_line(tmp_path: Path, bad: str) -> None:
    with pytest.raises(ScenarioError, match=r"targets\.follow: .*0\.\.3") as e:
        load_scenario(_scenario(tmp_path, bad))
    assert "\n" not in str(e.value)
