"""NEES against its 99 % interval: the interval (scipy its oracle), the effective sample
count, and the verdict of `montecarlo` and `score` on consistent and overconfident fleets."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2 as scipy_chi2

from fleettrack import cli
from fleettrack.core.follower import FusionConfig
from fleettrack.evaluation.consistency import (
    autocorrelation_time,
    check_nees,
    mean_interval,
    warning_text,
)
from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.scenario import load_scenario
from tests.conftest import SCENARIO_DIR

WARNING = re.compile(r"warning: UAV-(\d+)'s NEES [0-9.]+ lies outside its 99 % interval "
                     r"\[[0-9.]+, [0-9.]+\]")


@pytest.mark.parametrize("dof", [1, 2, 7.5, 40, 333.3, 2_000, 1e5, 2e6])
def test_interval_is_scipys(dof: float) -> None:
    lo, hi = mean_interval(dof)
    assert lo == pytest.approx(scipy_chi2.ppf(0.005, dof) / dof, rel=1e-10)
    assert hi == pytest.approx(scipy_chi2.ppf(0.995, dof) / dof, rel=1e-10)
    lo95, hi95 = mean_interval(dof, confidence=0.95)
    assert lo95 == pytest.approx(scipy_chi2.ppf(0.025, dof) / dof, rel=1e-10)
    assert lo < lo95 < 1.0 < hi95 < hi


def test_interval_refuses_no_dof() -> None:
    with pytest.raises(ValueError, match="degrees of freedom"):
        mean_interval(0.0)


def ar1(phi: float, K: int, R: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    w = rng.standard_normal((K, R))
    x = np.empty((K, R))
    x[0] = w[0] / np.sqrt(1 - phi * phi)
    for k in range(1, K):
        x[k] = phi * x[k - 1] + w[k]
    return x


def test_autocorrelation_time_of_white_noise_is_one() -> None:
    x = np.random.default_rng(3).standard_normal((2000, 5))
    assert autocorrelation_time(x) == pytest.approx(1.0, abs=0.15)


@pytest.mark.parametrize("phi", [0.5, 0.9, 0.97])
def test_autocorrelation_time_of_ar1(phi: float) -> None:
    """tau of an AR(1) series is (1 + phi) / (1 - phi): 3, 19, 66 steps."""
    x = ar1(phi, 4000, 20, seed=11)
    assert autocorrelation_time(x) == pytest.approx((1 + phi) / (1 - phi), rel=0.15)


def test_autocorrelation_ignores_missing_samples() -> None:
    x = ar1(0.9, 4000, 20, seed=12)
    holes = x.copy()
    holes[::7] = np.nan  # every seventh step of every run missing
    holes[:500, 3] = np.nan
    assert autocorrelation_time(holes) == pytest.approx(autocorrelation_time(x), rel=0.1)


def correlated_nees(scale: float, K: int = 1000, R: int = 10, seed: int = 5) -> np.ndarray:
    """scale * chi-square(2) / 2 from two correlated Gaussian errors per step (AR(1))."""
    ex, ey = ar1(0.95, K, R, seed), ar1(0.95, K, R, seed + 1)
    var = 1.0 / (1 - 0.95**2)
    return scale * (ex * ex + ey * ey) / var / 2.0


def test_a_consistent_series_is_consistent_and_counts_its_correlation() -> None:
    nees = correlated_nees(1.0)
    c = check_nees(nees)
    assert c is not None and c.consistent and c.lo < 1.0 < c.hi
    # squared AR(1) errors decorrelate at phi^2: tau = (1 + phi^2) / (1 - phi^2), about 20
    assert 15 < c.tau_steps < 25
    assert c.effective_samples == pytest.approx(c.samples / c.tau_steps)
    # counted as independent, the same samples would give an interval ~4.5 x narrower
    lo_iid, hi_iid = mean_interval(2 * c.samples)
    assert (c.hi - c.lo) > 4 * (hi_iid - lo_iid)


def test_an_overconfident_series_is_not() -> None:
    c = check_nees(correlated_nees(1.3))
    assert c is not None and not c.consistent and c.overconfident
    c = check_nees(correlated_nees(0.7))
    assert c is not None and not c.consistent and not c.overconfident


def test_no_sample_no_verdict() -> None:
    assert check_nees(np.full((10, 2), np.nan)) is None


def test_warning_says_which_way() -> None:
    assert "claims less error" in warning_text(3, 7.6, (0.87, 1.14))
    assert "claims more error" in warning_text(3, 0.4, (0.87, 1.14))
    assert warning_text(3, 7.6, (0.87, 1.14)).startswith(
        "UAV-3's NEES 7.60 lies outside its 99 % interval [0.87, 1.14]")


def test_a_consistent_fleet_is_consistent_for_every_follower() -> None:
    """The paper's case with the relay rule (the centralized estimate at every follower)."""
    sc = load_scenario(SCENARIO_DIR / "paper.toml")
    sc = dataclasses.replace(sc, duration_s=60.0, fusion=FusionConfig(rule="relay"))
    s = evaluate(sc, 10, seed=7)
    for u in s["uavs"]:
        lo, hi = u["nees_interval"]
        assert lo < 1.0 < hi and hi - lo < 0.5
        assert u["nees_consistent"] is True, f"UAV-{u['id']}: {u['nees']:.2f} not in [{lo}, {hi}]"
    assert s["mean"]["nees_inconsistent_uavs"] == []


def short_copy(tmp_path: Path, stem: str, *edits: tuple[str, str]) -> Path:
    text = (SCENARIO_DIR / f"{stem}.toml").read_text()
    for old, new in edits:
        assert old in text
        text = text.replace(old, new)
    out = tmp_path / f"{stem}.toml"
    out.write_text(text)
    return out


def montecarlo(capsys, scenario: Path, tmp_path: Path, runs: int,
               duration_s: float) -> tuple[dict, list[int], str]:
    out = tmp_path / "mc.json"
    rc = cli.main(["montecarlo", "--scenario", str(scenario), "--runs", str(runs), "--seed", "3",
                   "--duration", str(duration_s), "--json", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "Traceback" not in err
    lines = " ".join(err.split()).split("warning: ")  # rich may wrap a long line
    warned = [int(m.group(1)) for part in lines if (m := WARNING.match("warning: " + part))]
    return json.loads(out.read_text()), warned, err


RELAY = (('rule = "icf"', 'rule = "relay"'),
         ('sensor_test = "neighbours"', 'sensor_test = "prediction"'))


@pytest.mark.parametrize("rule", ["icf", "relay"])
def test_a_filter_told_too_little_process_noise_is_warned_about(tmp_path, capsys,
                                                                rule: str) -> None:
    """The manoeuvring target with the filter's q_a 100 x below its tuned 1.0."""
    edits = (("q_a = 1.0", "q_a = 0.01"), *(RELAY if rule == "relay" else ()))
    sc = short_copy(tmp_path, "manoeuvre", *edits)
    data, warned, _ = montecarlo(capsys, sc, tmp_path, runs=3, duration_s=60.0)
    assert warned == list(range(1, 9))  # one line per follower
    for u in data["uavs"]:
        assert u["nees_consistent"] is False and u["nees"] > u["nees_interval"][1]
    assert data["mean"]["nees_inconsistent_uavs"] == list(range(1, 9))


def test_the_tuned_manoeuvre_is_not_warned_about(tmp_path, capsys) -> None:
    """The discriminating twin of the test above: same target and runs, its own q_a, and
    the relay rule (the centralized estimate; icf is itself a little overconfident)."""
    sc = short_copy(tmp_path, "manoeuvre", *RELAY)
    data, warned, err = montecarlo(capsys, sc, tmp_path, runs=3, duration_s=60.0)
    assert warned == [], err
    assert all(u["nees_consistent"] for u in data["uavs"])


def test_icf_at_32_followers_is_warned_about(tmp_path, capsys) -> None:
    """Known: icf is overconfident at scale (NEES about 2.7 at N = 32)."""
    data, warned, err = montecarlo(capsys, SCENARIO_DIR / "nominal-32.toml", tmp_path, runs=4,
                                   duration_s=40.0)
    assert warned == list(range(1, 33))
    # and before it flies: the size beyond which icf is known to be overconfident
    assert "icf is consistent up to N = 8" in " ".join(err.split())
    assert all(u["nees"] > 2.0 and u["nees_consistent"] is False for u in data["uavs"])


@pytest.mark.slow
@pytest.mark.fleet
def test_score_json_carries_the_verdict(tmp_path_factory, tmp_path, capsys) -> None:
    """`fleettrack score` of a real fleet's run (the same `score_tracking` as `up`'s)."""
    from tests.fleet_helpers import fly_short_run

    tlog = fly_short_run(tmp_path_factory)
    out = tmp_path / "score.json"
    assert cli.main(["score", str(tlog), "--json", str(out)]) == 0
    captured = capsys.readouterr()
    assert "NEES 99 %" in captured.out and "Traceback" not in captured.err
    data = json.loads(out.read_text())
    for u in data["uavs"]:
        lo, hi = u["nees_interval"]
        assert 0.0 < lo < 1.0 < hi
        assert u["nees_consistent"] is (lo <= u["nees"] <= hi)
        assert u["nees_effective_samples"] > 1.0
    flagged = [u["id"] for u in data["uavs"] if not u["nees_consistent"]]
    assert data["mean"]["nees_inconsistent_uavs"] == flagged
    warned = {int(m.group(1)) for m in WARNING.finditer(" ".join(captured.err.split()))}
    assert warned == set(flagged)


@pytest.mark.slow
@pytest.mark.fleet
@pytest.mark.timeout(240)
def test_up_warns_at_the_end_of_an_overconfident_run(tmp_path, capsys) -> None:
    """`fleettrack up` prints the warning from its own score (and writes it to score.json)."""
    from fleettrack.launcher import free_base_port

    sc = short_copy(tmp_path, "manoeuvre", ("q_a = 1.0", "q_a = 0.01"))
    out = tmp_path / "run"
    code = cli.main(["up", "--scenario", str(sc), "--duration", "40", "--speed", "10",
                     "--out", str(out), "--gcs", "none", "--mqtt", "none", "--realtime", "off",
                     "--quiet", "--base-port", str(free_base_port(8))])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "Traceback" not in err
    summary = json.loads((out / "score.json").read_text())
    flagged = [u["id"] for u in summary["uavs"] if u["nees_consistent"] is False]
    assert flagged == list(range(1, 9))
    warned = [int(m.group(1)) for m in WARNING.finditer(" ".join(err.split()))]
    assert warned == flagged
