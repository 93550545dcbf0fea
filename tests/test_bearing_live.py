"""The real fleet with bearing sensors: nine processes over UDP, LANDING_TARGET from each
follower's detector, the vehicle's pose from its own autopilot, fused by consensus."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fleettrack.evaluation.runlog import load_run
from tests.fleet_helpers import ROOT, fleet_spec, fly

pytestmark = [pytest.mark.fleet, pytest.mark.timeout(240)]


def test_live_bearing_fleet_holds_the_track(tmp_path) -> None:
    spec = fleet_spec(tmp_path, scenario=ROOT / "scenarios" / "bearing.toml", duration_s=30.0)
    _, codes = fly(spec)
    assert codes["sim"] == 0, (tmp_path / "sim.log").read_text()[-3000:]
    sim = json.loads((tmp_path / "sim-stats.json").read_text())
    assert sim["finished"] and sim["missing"] == [], sim
    run = load_run(tmp_path / "run.tlog")
    # the run's scoring compares with position observations: a bearing has none, so
    # the estimates are scored against the truth here
    k = (run.t_s >= run.scenario.score_from_s) & ~np.isnan(run.truth[:, 0])
    e = run.est_x[k, :, :2] - run.truth[k, None, :2]
    assert not np.isnan(e).any()  # every follower published every scored step
    rmse = np.sqrt((e**2).sum(-1).mean(0))
    nees = np.einsum("kni,knij,knj->kn", e, np.linalg.inv(run.est_P[k][..., :2, :2]), e) / 2
    print(f"live bearing fleet: RMSE {rmse.round(2)} m, NEES {nees.mean(0).round(2)}")
    assert rmse.max() < 1.5, rmse
    assert (nees.mean(0) < 3.0).all(), nees.mean(0)
