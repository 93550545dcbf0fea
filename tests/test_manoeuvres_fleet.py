"""The real fleet on a manoeuvring target with a biased sensor: nine processes over UDP,
the neighbour-observation sensor test working from what the wire carries (the neighbours'
first-round messages). Fed the recorded inputs, fresh cores reproduce every estimate."""

from __future__ import annotations

import pytest

from fleettrack.core.types import FaultKind, VerdictState
from tests.fleet_helpers import ROOT, fleet_spec, fly, record_and_score
from tools.rerun import rerun

pytestmark = [pytest.mark.fleet, pytest.mark.timeout(240)]

SCENARIO = ROOT / "scenarios" / "manoeuvre-bias.toml"


def test_live_fleet_isolates_the_biased_sensor_during_manoeuvres(tmp_path) -> None:
    spec = fleet_spec(tmp_path, scenario=SCENARIO, duration_s=40.0)
    _, codes = fly(spec)
    assert codes["sim"] == 0, codes  # (clean exits of every process: tests/test_fleet.py)
    run, score = record_and_score(tmp_path)
    sensor = [(t, r, st) for t, r, k, st, _s, _p in run.verdicts if k is FaultKind.SENSOR]
    onsets = [(t, r) for t, r, st in sensor if st is VerdictState.DETECTED]
    assert onsets and {r for _, r in onsets} == {2}, sensor  # the biased one, nobody else
    assert 30.0 < onsets[0][0] <= 31.0
    assert not [v for v in run.verdicts if v[2] is FaultKind.TRACK]
    assert score["mean"]["rmse_estimate_m"] < 1.5
    result = rerun(tmp_path / "run.tlog")
    for f in result.followers:
        assert f.verdict == "identical to 1e-09", (f.uav, f.why)
