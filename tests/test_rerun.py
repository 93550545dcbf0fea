"""`fleettrack rerun`: a real fleet's run fed back through fresh cores reproduces it exactly."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from fleettrack.cli import main
from fleettrack.core import fusion
from fleettrack.scenario import load_scenario
from tests.fleet_helpers import fly_short_run
from tools.rerun import RerunError, read_recording, rerun

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "scenarios" / "paper.toml"

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run_tlog(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return fly_short_run(tmp_path_factory)


@pytest.fixture(scope="module")
def recording(run_tlog: Path):
    return read_recording(run_tlog)


@pytest.fixture(scope="module")
def baseline(run_tlog: Path, recording):
    return rerun(run_tlog, recording=recording)


@pytest.mark.fleet
def test_unchanged_core_reproduces_every_estimate(baseline):
    assert len(baseline.followers) == 8
    for f in baseline.followers:
        assert f.verdict == "identical to 1e-09", (f.uav, f.why)
        assert f.finals_compared >= 240 and f.steps_differing == 0
        assert f.max_abs_x <= 1e-9 and f.max_abs_P <= 1e-9 and f.max_abs_stage <= 1e-9
        # every round the rerun found cut, the live companion counted as timed out or cut
        assert f.live_rounds_timed_out is not None
        assert f.rounds_cut_live <= f.live_rounds_timed_out + f.live_rounds_cut
    assert baseline.identical


@pytest.mark.fleet
def test_strict_rerun_explains_what_differs(run_tlog, recording, baseline):
    strict = rerun(run_tlog, strict=True, recording=recording)
    for f, b in zip(strict.followers, baseline.followers, strict=True):
        if b.rounds_cut_live == 0:
            assert f.verdict.startswith("identical")
        else:
            assert f.verdict == "differs" and f.first_diff_step is not None


@pytest.mark.fleet
def test_perturbed_consensus_is_reported(run_tlog, recording, monkeypatch):
    original = fusion.consensus_packed

    def slower(own, neighbours, epsilon=1.0 / 3.0):
        return original(own, neighbours, epsilon=0.3)

    monkeypatch.setattr(fusion, "consensus_packed", slower)
    result = rerun(run_tlog, uavs=(1, 4, 5), recording=recording)  # 4: CN, 5: LOC
    assert not result.identical
    for f in result.followers:
        assert f.verdict == "differs"
        assert f.first_diff_step is not None and f.first_diff_step <= 1
        assert f.max_abs_x > 1e-6


@pytest.mark.fleet
def test_a_different_scenario_is_reported(run_tlog, recording):
    sc = load_scenario(PAPER)
    other = dataclasses.replace(sc, fusion=dataclasses.replace(sc.fusion, iterations=2))
    result = rerun(run_tlog, scenario=other, uavs=(2, 6), recording=recording)
    assert all(f.verdict == "differs" for f in result.followers)


@pytest.mark.fleet
def test_cli(run_tlog, tmp_path):
    out = tmp_path / "rerun.json"
    assert main(["rerun", str(run_tlog.parent), "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["identical"] and len(data["followers"]) == 8
    assert main(["rerun", str(tmp_path / "nope.tlog")]) == 2


def test_not_a_run(tmp_path):
    from pymavlink.dialects.v20 import common

    from fleettrack.tlog.writer import TlogWriter

    mav = common.MAVLink(None, srcSystem=1, srcComponent=1)
    path = tmp_path / "x.tlog"
    with TlogWriter(path) as w:
        w.write(1, bytes(mav.heartbeat_encode(2, 3, 0, 0, 4).pack(mav)))
    with pytest.raises(RerunError, match="not a fleettrack run"):
        rerun(path)
