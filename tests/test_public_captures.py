"""Public captures of real vehicles (tests/data/README.md) flown as the target.

The stored copter capture is what its note says, and `scenarios/real-flight.toml`, the
one scenario for captures, tracks it without a per-target setting: the adaptive model's
fleet stays consistent and well ahead of the shipped constant-velocity PSD of a slow
vehicle, which grows overconfident once the copter flies off (figures against the best
hand-tuned PSD: benchmarks/bench_adaptive.py, docs/adaptive-model.md).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.mavlink import codec as mc
from fleettrack.scenario import load_scenario
from fleettrack.targets import capture_truth, fix_gaps, read_fixes
from fleettrack.tlog.reader import iter_tlog

ROOT = Path(__file__).resolve().parents[1]
COPTER = ROOT / "tests" / "data" / "dronekit_copter_flight.tlog"

pytestmark = [pytest.mark.skipif(not COPTER.exists(), reason=f"{COPTER} not present"),
              pytest.mark.heavy]


def test_the_copter_capture_is_what_its_note_says() -> None:
    fx = read_fixes(COPTER)
    assert fx.sysid == 1 and fx.t_s.size == 2684
    assert fx.t_s[-1] == pytest.approx(986.0, abs=1.0)
    (gap,) = fix_gaps(fx, 5.0)
    assert gap == pytest.approx((169.5, 188.3), abs=0.1)
    types = {r.msg.get_type() for r in iter_tlog(COPTER) if r.msg is not None}
    assert types == {"GLOBAL_POSITION_INT", "HEARTBEAT"}
    kinds = {r.msg.type for r in iter_tlog(COPTER)
             if r.msg is not None and r.msg.get_type() == "HEARTBEAT"}
    assert kinds == {mc.dialect.MAV_TYPE_QUADROTOR}


def test_real_flight_tracks_the_copter_without_tuning() -> None:
    """Hover, then 300 s of flying at up to 6-8 m/s: the adaptive model holds the track
    and its consistency, the slow-vehicle CV PSD does not."""
    base = dataclasses.replace(load_scenario(ROOT / "scenarios" / "real-flight.toml"),
                               duration_s=700.0)
    cap = capture_truth(str(COPTER), base)

    def fly(model: str, q_a: float | None = None) -> dict:
        t = dataclasses.replace(base.target, model=model)
        if q_a is not None:
            t = dataclasses.replace(t, q_a=q_a)
        return evaluate(dataclasses.replace(base, target=t), 2, 1, truth=cap.truth,
                        truth_gaps_s=cap.gaps_s)

    adaptive, cv = fly("adaptive"), fly("cv", 0.01)
    nees_ad = [u["nees"] for u in adaptive["uavs"]]
    nees_cv = [u["nees"] for u in cv["uavs"]]
    assert adaptive["tracking"]["lost_track_runs"] == 0
    assert min(nees_cv) > 5.0
    assert max(nees_ad) < 1.5
    assert adaptive["mean"]["rmse_estimate_m"] < 0.5 * cv["mean"]["rmse_estimate_m"]


def test_real_flights_rounds_keep_the_cut_ring_consistent() -> None:
    """The CN fault cuts the ring between UAV-3 and UAV-4 into a line of eight followers:
    icf's three rounds do not settle along it, and the cut pair claims too little error
    whatever the model (here CV at the PSD that tracks this copter best).
    `real-flight.toml`'s rounds do."""
    base = dataclasses.replace(load_scenario(ROOT / "scenarios" / "real-flight.toml"),
                               duration_s=700.0)
    base = dataclasses.replace(base, target=dataclasses.replace(base.target, model="cv",
                                                                q_a=1.0))
    cap = capture_truth(str(COPTER), base)

    def nees(iterations: int) -> list[float]:
        sc = dataclasses.replace(base, fusion=dataclasses.replace(base.fusion,
                                                                  iterations=iterations))
        s = evaluate(sc, 2, 1, truth=cap.truth, truth_gaps_s=cap.gaps_s)
        return [u["nees"] for u in s["uavs"]]

    few, shipped = nees(3), nees(base.fusion.iterations)
    assert max(few[2:4]) > 1.7  # UAV-3 and UAV-4
    assert max(shipped) < 1.4
