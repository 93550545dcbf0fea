"""Monte Carlo figures with tolerances that fail if the scheme breaks; the CLI's JSON."""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

import pytest

from fleettrack import cli
from fleettrack.core.follower import FusionConfig
from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.scenario import Scenario, load_scenario
from tests.conftest import SCENARIO_DIR

RUNS = 20
SEED = 7


def load(stem: str, **changes) -> Scenario:
    return dataclasses.replace(load_scenario(SCENARIO_DIR / f"{stem}.toml"), **changes)


_cache: dict[tuple, dict] = {}


def summary(stem: str, rule: str = "icf", runs: int = RUNS, seed: int = SEED) -> dict:
    key = (stem, rule, runs, seed)
    if key not in _cache:
        _cache[key] = evaluate(load(stem, fusion=FusionConfig(rule=rule)), runs, seed)  # type: ignore[arg-type]
    return _cache[key]


def ratios(s: dict) -> dict[int, float]:
    c = s["centralized"]["rmse_m"]
    return {u["id"]: u["rmse_estimate_m"] / c for u in s["uavs"]}


def fault_entry(s: dict, type_: str) -> dict:
    (entry,) = [f for f in s["fdi"]["faults"] if f["type"] == type_]
    return entry


@pytest.mark.heavy
def test_nominal_is_near_centralized_and_consistent() -> None:
    s = summary("nominal")
    assert s["runs"] == RUNS and len(s["uavs"]) == 8
    for uav, ratio in ratios(s).items():
        assert 1.0 - 1e-6 < ratio < 1.08, f"UAV-{uav}: {ratio:.3f} x centralized"
    for u in s["uavs"]:
        assert 0.7 < u["nees"] < 1.3, f"UAV-{u['id']}: NEES {u['nees']:.2f}"
        assert u["rmse_measurement_m"] == pytest.approx(4.243, rel=0.03)  # sigma 3 m, 2-D
    assert 0.3 < s["centralized"]["rmse_m"] < 0.5
    by_kind = s["fdi"]["false_alarms_by_kind_per_10k_steps"]
    assert by_kind["LOC"] == 0.0 and by_kind["CN"] == 0.0
    assert by_kind["SENSOR"] < 5.0  # DESIGN.md: about 2-4 onsets per 10,000 node-steps
    assert s["fdi"]["faults"] == []


@pytest.mark.heavy
@pytest.mark.parametrize("stem", ["paper", "paper-lti"])
def test_paper_case_keeps_uav5_near_centralized(stem: str) -> None:
    s = summary(stem)
    r = ratios(s)
    assert r[5] < 1.4, f"UAV-5 under LOC: {r[5]:.2f} x centralized"
    assert max(r.values()) < 1.4
    assert all(0.7 < u["nees"] < 1.5 for u in s["uavs"])
    for type_ in ("loc", "cn"):
        f = fault_entry(s, type_)
        assert f["detected_fraction"] == 1.0
        assert f["detected_within_1s_fraction"] == 1.0
        assert f["median_delay_s"] <= 1.0
        assert f["isolated_fraction"] == 1.0
    assert fault_entry(s, "loc")["uav"] == 5
    assert sorted(fault_entry(s, "cn")["uav"]) == [3, 4]
    by_kind = s["fdi"]["false_alarms_by_kind_per_10k_steps"]
    assert by_kind["LOC"] == 0.0 and by_kind["CN"] == 0.0


@pytest.mark.heavy
def test_local_only_fails_the_paper_case() -> None:
    """The bar above discriminates: without fusion UAV-5 predicts open loop."""
    local = ratios(summary("paper", rule="local"))
    fused = ratios(summary("paper"))
    assert local[5] > 5.0, f"local UAV-5 only {local[5]:.2f} x centralized"
    assert local[5] > 4.0 * fused[5]
    assert min(local.values()) > 1.5  # one sensor each is far from eight


def test_ci_is_consistent_and_keeps_uav5_tracking() -> None:
    s = summary("paper", rule="ci")
    r = ratios(s)
    assert r[5] < 2.0
    assert all(u["nees"] < 1.3 for u in s["uavs"])  # conservative, never overconfident


@pytest.mark.heavy
def test_bias_is_detected_and_isolated_to_uav2() -> None:
    s = summary("bias")
    f = fault_entry(s, "bias")
    assert f["uav"] == 2 and f["kind"] == "SENSOR" and f["onset_s"] == 30.0
    assert f["detected_fraction"] == 1.0
    assert f["detected_within_1s_fraction"] == 1.0
    assert f["median_delay_s"] <= 0.6  # DESIGN.md: 0.3-0.4 s
    assert f["isolated_fraction"] >= 0.95
    assert f["after_isolation_ratio_to_fault_free"] < 1.12  # DESIGN.md: within 5-10 %
    by_kind = s["fdi"]["false_alarms_by_kind_per_10k_steps"]
    assert by_kind["SENSOR"] < 5.0 and by_kind["LOC"] == 0.0 and by_kind["CN"] == 0.0


def test_evaluate_is_deterministic_for_a_seed() -> None:
    sc = load("paper", duration_s=30.0)
    a, b = evaluate(sc, 3, 11), evaluate(sc, 3, 11)
    c = evaluate(sc, 3, 12)
    a.pop("seconds"), b.pop("seconds"), c.pop("seconds")
    assert a == b
    assert a["uavs"] != c["uavs"]


def test_cli_writes_the_json_summary(tmp_path: Path, capsys) -> None:
    text = (SCENARIO_DIR / "paper.toml").read_text()
    scenario = tmp_path / "short.toml"
    scenario.write_text(text.replace("duration_s = 120.0", "duration_s = 30.0"))
    out = tmp_path / "mc.json"
    rc = cli.main(["montecarlo", "--scenario", str(scenario), "--runs", "4", "--seed", "3",
                   "--json", str(out), "--quiet"])
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["scenario"] == "paper"
    assert data["runs"] == 4 and data["seed"] == 3
    assert [u["id"] for u in data["uavs"]] == list(range(1, 9))
    for u in data["uavs"]:
        for key in ("rmse_measurement_m", "rmse_estimate_m", "nees"):
            assert key in u
        assert isinstance(u["rmse_estimate_m"], float) and u["rmse_estimate_m"] > 0
        assert isinstance(u["nees"], float) and u["nees"] > 0
    # UAV-5 has no observation in the scored window (LOC from its start): null, not NaN
    measured = {u["id"]: u["rmse_measurement_m"] for u in data["uavs"]}
    assert measured.pop(5) is None
    assert all(isinstance(v, float) and 3.5 < v < 5.0 for v in measured.values())
    assert isinstance(data["centralized"]["rmse_m"], float)
    fdi = data["fdi"]
    assert isinstance(fdi["false_alarms_per_10k_steps"], float)
    assert {(f["type"], json.dumps(f["uav"])) for f in fdi["faults"]} == {
        ("cn", "[3, 4]"), ("loc", "5")}
    for f in fdi["faults"]:
        for key in ("uav", "type", "onset_s", "detected_fraction", "median_delay_s",
                    "isolated_fraction"):
            assert key in f
        assert f["onset_s"] == 20.0 and f["detected_fraction"] == 1.0
    assert "UAV" in capsys.readouterr().out  # the table went to stdout


def test_cli_reports_a_bad_scenario(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[sensor]\nsigma_m = -1\n")
    rc = cli.main(["montecarlo", "--scenario", str(bad), "--runs", "2", "--quiet"])
    assert rc == 2
    assert "sensor.sigma_m" in capsys.readouterr().err
    assert cli.main(["montecarlo", "--scenario", str(bad), "--runs", "0", "--quiet"]) == 2


def test_cli_takes_the_scenario_as_argument_or_option(tmp_path: Path, capsys) -> None:
    text = (SCENARIO_DIR / "paper.toml").read_text()
    scenario = tmp_path / "short.toml"
    scenario.write_text(text.replace("duration_s = 120.0", "duration_s = 30.0"))
    outs = [tmp_path / "positional.json", tmp_path / "option.json"]
    assert cli.main(["montecarlo", str(scenario), "--runs", "2", "--json", str(outs[0]),
                     "--quiet"]) == 0
    assert cli.main(["montecarlo", "--scenario", str(scenario), "--runs", "2",
                     "--json", str(outs[1]), "--quiet"]) == 0
    first, second = (json.loads(p.read_text()) for p in outs)
    assert first["uavs"] == second["uavs"]
    capsys.readouterr()
    assert cli.main(["montecarlo", "--runs", "2", "--quiet"]) == 2
    assert "name a scenario: fleettrack montecarlo SCENARIO.toml" in capsys.readouterr().err
    assert cli.main(["montecarlo", str(scenario), "--scenario", "other.toml", "--quiet"]) == 2
    assert "two scenarios given" in capsys.readouterr().err


@pytest.mark.slow  # the same runs twice, in chunks and whole (~0.9 s)
def test_runs_in_chunks_give_the_same_figures(monkeypatch) -> None:
    """Memory is bounded by simulating the runs chunk by chunk; no figure moves."""
    from fleettrack.evaluation import montecarlo

    sc = load("bias", duration_s=40.0)  # a sensor fault: the fault-free pass is chunked too
    whole = evaluate(sc, 5, 3)
    monkeypatch.setattr(montecarlo, "CHUNK_NODE_STEPS", 2 * sc.n_uavs * sc.steps)
    seen: list[int] = []
    parts = evaluate(sc, 5, 3, progress=lambda _what, done, _total: seen.append(done))
    whole.pop("seconds"), parts.pop("seconds")
    assert parts == whole
    assert seen == sorted(seen) and seen[-1] <= 2 * sc.steps and seen[-1] > 1.5 * sc.steps


def assert_same_figures(a, b, rel: float) -> None:
    """Two summaries alike: the same keys and texts, numbers within `rel`."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for key in a:
            assert_same_figures(a[key], b[key], rel)
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same_figures(x, y, rel)
    elif isinstance(a, float) and not isinstance(a, bool):
        assert b == pytest.approx(a, rel=rel, abs=1e-300, nan_ok=True)
    else:
        assert a == b


def test_relay_figures_do_not_depend_on_the_chunks(monkeypatch) -> None:
    """The relay mirror's chunks are `chunk_scale` times the runs; the figures do not
    depend on the chunks (here 2 runs each, with link loss: runs that know apart) beyond
    rounding: a chunk whose runs know alike sums what they know as differences of prefix
    sums, one whose runs know apart as per-run products (`RelayBatch._known`)."""
    from fleettrack.evaluation import montecarlo
    from fleettrack.evaluation.batch_rules import BATCH_RULES

    sc = load("nominal", duration_s=25.0)
    sc = dataclasses.replace(sc, fusion=dataclasses.replace(sc.fusion, rule="relay"),
                             fdi=dataclasses.replace(sc.fdi, sensor_test="prediction"),
                             links=dataclasses.replace(sc.links, loss_p=0.2))
    scale = BATCH_RULES["relay"].chunk_scale
    whole = evaluate(sc, 5, 3)
    sizes: list[int] = []
    generate = montecarlo.generate
    monkeypatch.setattr(montecarlo, "generate",
                        lambda s, n, *a, **k: sizes.append(n) or generate(s, n, *a, **k))
    monkeypatch.setattr(montecarlo, "CHUNK_NODE_STEPS", 2 * sc.n_uavs * sc.steps // scale)
    parts = evaluate(sc, 5, 3)
    whole.pop("seconds"), parts.pop("seconds")
    assert sizes == [2, 2, 1]
    assert_same_figures(parts, whole, rel=1e-12)


@pytest.mark.heavy
def test_the_study_commands_run_on_small_pages_and_put_numpy_back(monkeypatch, tmp_path
                                                                  ) -> None:
    """`fleettrack montecarlo` and the sweep's workers run `evaluate` with numpy's huge-page
    advice off (the kernel's compaction cost more than the engine; docs/performance.md)
    and put it back after; `evaluate` itself leaves numpy's process-wide setting alone."""
    import numpy as np

    from fleettrack.evaluation import montecarlo
    from fleettrack.sweep import work

    state = np._core.multiarray
    seen: list[bool] = []  # numpy's huge-page advice as each chunk ran
    real = montecarlo.run_batch

    def run_batch(*args, **kw):  # the engine, noting the setting first
        seen.append(state._get_madvise_hugepage())
        return real(*args, **kw)

    monkeypatch.setattr(montecarlo, "run_batch", run_batch)
    before = state._set_madvise_hugepage(True)
    try:
        evaluate(load("nominal", duration_s=25.0), 2, 1)
        assert seen and all(seen)  # the library: as the process has it
        seen.clear()
        scenario = SCENARIO_DIR / "nominal.toml"
        assert cli.main(["montecarlo", str(scenario), "--runs", "2", "--duration", "25",
                         "--quiet", "--json", str(tmp_path / "mc.json")]) == 0
        assert seen and not any(seen) and state._get_madvise_hugepage() is True
        seen.clear()
        data = tomllib.loads(scenario.read_text())
        data.setdefault("run", {})["duration_s"] = 25.0
        work.run_cells([(0, data, "nominal")], 2, 1)
        assert seen and not any(seen) and state._get_madvise_hugepage() is True
    finally:
        state._set_madvise_hugepage(before)
