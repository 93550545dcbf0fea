"""Sweeps: spec and cells, task plan, table, resume; on a real Dask scheduler and workers.

The cluster tests start `dask scheduler` and two `dask worker` processes on
127.0.0.1 (ports chosen by the system), and hold every table to a
single-process oracle: `evaluate()` of each cell's scenario with the spec's
runs and seed, compared bit for bit.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from fleettrack import cli
from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.sweep import SweepError, expand, load_sweep, parse_sweep, set_field, table
from fleettrack.sweep import plot as sweep_plot
from fleettrack.sweep.plan import cell_cost, chunk
from fleettrack.sweep.progress import Throughput, format_s
from fleettrack.sweep.store import SweepDir
from tests.conftest import SCENARIO_DIR

PAPER = SCENARIO_DIR / "paper.toml"

# 8 small cells: 30 s flights, 3 runs each (a few tenths of a second per cell)
SPEC = f"""
base = "{PAPER}"
runs = 3
seed = 5
[axes]
"run.duration_s" = [30.0]
"fusion.rule" = ["icf", "ci"]
"sensor.sigma_m" = [1.0, 3.0]
"faults[1].start_s" = [10.0, 20.0]
"""


def write_spec(tmp_path: Path, text: str = SPEC, name: str = "grid.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def oracle_rows(spec_path: Path) -> list[dict[str, Any]]:
    """The single-process run: montecarlo's evaluate per cell, flattened."""
    spec = load_sweep(spec_path)
    return [table.cell_row(c.index, c.values, spec.runs, spec.seed,
                           evaluate(c.scenario, spec.runs, spec.seed))
            for c in expand(spec)]


def exact(rows: list[dict[str, Any]]) -> list[str]:
    """Rows as text that differs when any bit of any float differs (repr round-trips)."""
    return [json.dumps(r, sort_keys=True) for r in rows]


def same_csv(csv_rows: list[dict[str, Any]], rows: list[dict[str, Any]]) -> bool:
    def eq(a: Any, b: Any) -> bool:
        if a is None or b is None:
            return (a is None or (isinstance(a, float) and math.isnan(a))) and \
                   (b is None or (isinstance(b, float) and math.isnan(b)))
        if isinstance(a, int | float) and isinstance(b, int | float):
            return float(a) == float(b) or (math.isnan(a) and math.isnan(b))
        return str(a) == str(b)

    return len(csv_rows) == len(rows) and all(
        set(c) == set(r) and all(eq(c[k], r[k]) for k in r) for c, r in zip(csv_rows, rows,
                                                                           strict=True))


def read_csv(out: Path) -> list[dict[str, Any]]:
    import pyarrow.csv as pcsv

    return list(pcsv.read_csv(out / "results.csv").to_pylist())


# -- spec and cells -----------------------------------------------------------------


def test_cells_are_the_grid_first_axis_slowest(tmp_path: Path) -> None:
    spec = load_sweep(write_spec(tmp_path))
    cells = expand(spec)
    assert len(cells) == spec.n_cells == 8
    assert [c.values[1][1] for c in cells] == ["icf"] * 4 + ["ci"] * 4
    assert [c.values[3][1] for c in cells] == [10.0, 20.0] * 4
    c = cells[5]  # ci, sigma 1.0, LOC from 20 s
    assert (c.scenario.fusion.rule, c.scenario.sensor.sigma_m) == ("ci", 1.0)
    assert c.scenario.faults[1].start_s == 20.0 and c.scenario.faults[0].start_s == 20.0
    assert c.scenario.duration_s == 30.0
    assert c.label() == ('cell 5 (run.duration_s=30.0, fusion.rule="ci", sensor.sigma_m=1.0, '
                         'faults[1].start_s=20.0)')


def test_base_is_found_beside_the_spec(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b.toml").write_text(PAPER.read_text())
    spec = load_sweep(write_spec(tmp_path, 'base = "sub/b.toml"\nruns = 2\n'))
    assert spec.base_file == str(tmp_path / "sub" / "b.toml")
    assert spec.n_cells == 1 and spec.seed == 1


@pytest.mark.parametrize(("axes", "message"), [
    ('"fleet.uavs" = [8, 2]',
     'cell 1 (fleet.uavs=2): fleet.uavs: must be in 3..99, got 2'),
    ('"fleet.uavs" = [8, 4]',
     'cell 1 (fleet.uavs=4): faults[1].uav: 5 is not a follower id 1..4 (or "all")'),
    ('"fusion.rule" = ["icf", "bogus"]',
     "cell 1 (fusion.rule=\"bogus\"): fusion.rule: 'bogus' is not one of icf, ci, local"),
    ('"fleet.uavz" = [8]', "cell 0 (fleet.uavz=8): fleet.uavz: unknown field"),
    ('"faults[2].p" = [0.1]', "the base scenario has 2 faults entries, so faults[2] does not"),
    ('"fleet.uavs.x" = [1]', "fleet.uavs holds a value, not a table"),
    ('"fdi.alpha" = [0.01, 0.6]', "cell 1 (fdi.alpha=0.6): fdi.alpha: must be <= 0.5"),
])
def test_bad_cells_get_the_validators_error_naming_the_cell(tmp_path: Path, axes: str,
                                                            message: str) -> None:
    spec = load_sweep(write_spec(tmp_path, f'base = "{PAPER}"\nruns = 2\n[axes]\n{axes}\n'))
    with pytest.raises(SweepError, match=None) as info:
        expand(spec)
    assert message in str(info.value)


@pytest.mark.parametrize(("data", "message"), [
    ({"base": str(PAPER)}, "runs: must be an integer >= 1"),
    ({"base": str(PAPER), "runs": 0}, "runs: must be an integer >= 1"),
    ({"base": str(PAPER), "runs": 2, "seed": -1}, "seed: must be an integer >= 0"),
    ({"runs": 2}, "base: missing"),
    ({"base": "nowhere.toml", "runs": 2}, "base: no scenario file"),
    ({"base": str(PAPER), "runs": 2, "axis": {}}, "axis: unknown field"),
    ({"base": str(PAPER), "runs": 2, "axes": {"fleet.uavs": 8}}, "must be a non-empty list"),
    ({"base": str(PAPER), "runs": 2, "axes": {"fleet.uavs": []}}, "must be a non-empty list"),
    ({"base": str(PAPER), "runs": 2, "axes": {"fleet.uavs": [8, 8]}}, "repeated value"),
    ({"base": str(PAPER), "runs": 2, "axes": {"fleet": {"uavs": [8]}}}, "quote dotted fields"),
    ({"base": str(PAPER), "runs": 2, "axes": {"fleet..uavs": [8]}}, "is not a field name"),
])
def test_bad_specs_say_what_to_fix(data: dict, message: str) -> None:
    with pytest.raises(SweepError) as info:
        parse_sweep(data)
    assert message in str(info.value)


def test_set_field_reaches_faults_and_new_tables() -> None:
    data: dict[str, Any] = {"faults": [{"type": "loc", "uav": 1}, {"type": "cn"}]}
    set_field(data, "faults[1].direction", "forward")
    set_field(data, "links.loss_p", 0.1)
    assert data == {"faults": [{"type": "loc", "uav": 1}, {"type": "cn", "direction": "forward"}],
                    "links": {"loss_p": 0.1}}


def test_the_cli_rejects_a_bad_cell_before_anything_runs(tmp_path: Path, capsys) -> None:
    spec = write_spec(tmp_path, f'base = "{PAPER}"\nruns = 2\n[axes]\n"fleet.uavs" = [8, 2]\n')
    out = tmp_path / "out"
    assert cli.main(["sweep", str(spec), "--out", str(out)]) == 2
    assert "cell 1 (fleet.uavs=2): fleet.uavs: must be in 3..99" in capsys.readouterr().err
    assert not out.exists()


# -- plan and progress ----------------------------------------------------------------


@pytest.mark.parametrize("workers", [1, 2, 5])
@pytest.mark.parametrize("n", [1, 7, 500])
def test_chunks_cover_every_cell_once_in_order_and_shrink(n: int, workers: int) -> None:
    costs = [1.0 + (i % 3) for i in range(n)]
    plan = chunk(costs, workers)
    assert [i for r in plan for i in r] == list(range(n))
    sizes = [sum(costs[i] for i in r) for r in plan]
    total = sum(costs)
    # no task above the cap (unless a single cell), and the tail ends in single cells
    assert all(s <= total / (8 * workers) + 1e-9 or len(r) == 1 for s, r in zip(sizes, plan,
                                                                              strict=True))
    assert len(plan[-1]) == 1
    if n == 500:
        assert 8 * workers <= len(plan) < 100 * workers  # few tasks: overhead stays small


def test_chunk_rejects_nonsense() -> None:
    with pytest.raises(ValueError, match="workers"):
        chunk([1.0], 0)
    with pytest.raises(ValueError, match="costs"):
        chunk([1.0, math.nan], 1)
    assert chunk([], 2) == []


def test_cost_grows_with_runs_followers_and_a_second_pass(tmp_path: Path) -> None:
    spec = load_sweep(write_spec(tmp_path, f'base = "{PAPER}"\nruns = 2\n[axes]\n'
                                           f'"fleet.uavs" = [8, 16]\n'))
    a, b = expand(spec)
    assert cell_cost(b.scenario, 2) == 2 * cell_cost(a.scenario, 2)
    assert cell_cost(a.scenario, 4) == 2 * cell_cost(a.scenario, 2)
    bias = expand(parse_sweep({"base": str(SCENARIO_DIR / "bias.toml"), "runs": 2}))[0]
    assert cell_cost(bias.scenario, 2) == 2 * cell_cost(a.scenario, 2)  # fault-free pass too


def test_relay_costs_its_window_refilter(tmp_path: Path) -> None:
    """relay refilters D + 1 steps (D = ceil(diameter / rounds) - 1) and merges: on the ring
    of 8 (diameter 4, 3 rounds) D = 1, of 64 (diameter 32) D = 10; ICF is 3 rounds + 1."""
    spec = load_sweep(write_spec(tmp_path, f'base = "{PAPER}"\nruns = 2\n[axes]\n'
                                           f'"fleet.uavs" = [8, 64]\n'
                                           f'"fusion.rule" = ["icf", "relay"]\n'))
    cost = {(c.scenario.n_uavs, c.scenario.fusion.rule): cell_cost(c.scenario, 1)
            for c in expand(spec)}
    per = {key: v / (key[0] * 1200) for key, v in cost.items()}  # per follower-step
    assert per == {(8, "icf"): 4, (64, "icf"): 4, (8, "relay"): 3, (64, "relay"): 12}


def test_throughput_rate_and_time_left() -> None:
    meter = Throughput(total=100, skipped=40, window_s=60.0)
    meter.start(1000.0)
    assert meter.rate_per_s(1000.0) is None and meter.eta_s(1000.0) is None
    meter.record(10, 1005.0)  # 10 cells in 5 s; the 40 skipped don't count into the rate
    assert meter.done == 50
    assert meter.rate_per_s(1005.0) == 2.0
    assert meter.eta_s(1005.0) == 25.0
    assert meter.line(1005.0) == "50/100 cells, 2.00 cells/s, 0:25 left"
    for k in range(1, 11):  # later, faster: the window forgets the slow start
        meter.record(5, 1005.0 + 60.0 + k)
    assert meter.rate_per_s(1075.0) == pytest.approx(50 / 70, rel=0.2) or \
        meter.rate_per_s(1075.0) > 2.0
    assert format_s(3725.0) == "1:02:05"


# -- table and directory ------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_summary() -> dict:
    spec = parse_sweep({"base": str(SCENARIO_DIR / "bias.toml"), "runs": 2,
                        "axes": {"run.duration_s": [40.0]}})
    return evaluate(expand(spec)[0].scenario, 2, 3)


def test_a_row_holds_the_figures_of_montecarlo(tiny_summary: dict) -> None:
    row = table.cell_row(4, [("fleet.uavs", 8)], 2, 3, tiny_summary)
    m, fdi = tiny_summary["mean"], tiny_summary["fdi"]
    assert row["cell"] == 4 and row["fleet.uavs"] == 8 and row["runs"] == 2 and row["seed"] == 3
    assert row["mean_rmse_estimate_m"] == m["rmse_estimate_m"]
    assert row["centralized_rmse_m"] == tiny_summary["centralized"]["rmse_m"]
    assert row["ratio_to_centralized"] == m["ratio_to_centralized"]
    assert row["nees"] == m["nees"]
    assert row["nees_inconsistent_followers"] == len(m["nees_inconsistent_uavs"])
    assert row["false_alarms_per_10k_steps"] == fdi["false_alarms_per_10k_steps"]
    assert row["false_alarms_sensor_per_10k_steps"] == \
        fdi["false_alarms_by_kind_per_10k_steps"]["SENSOR"]
    f = fdi["faults"][0]
    assert (row["fault0_type"], row["fault0_uav"]) == ("bias", "2")
    for name in ("detected_fraction", "median_delay_s", "isolated_fraction",
                 "rmse_after_isolation_m", "after_isolation_ratio_to_fault_free"):
        assert row[f"fault0_{name}"] == f[name]


def test_parquet_and_csv_keep_every_bit(tmp_path: Path, tiny_summary: dict) -> None:
    rows = [table.cell_row(i, [("sensor.sigma_m", s), ("fusion.rule", "icf"),
                               ("target.velocity_mps", [8, 6])], 2, 3, tiny_summary)
            for i, s in enumerate([1.0, 2.5])]
    rows[1]["fault0_median_delay_s"] = None
    table.write(rows, tmp_path)
    back = table.read(tmp_path)
    rows_json = [dict(r, **{"target.velocity_mps": "[8, 6]"}) for r in rows]
    assert exact(back) == exact(rows_json)
    assert same_csv(read_csv(tmp_path), rows_json)


def test_a_directory_belongs_to_one_sweep(tmp_path: Path) -> None:
    spec = load_sweep(write_spec(tmp_path))
    cells = expand(spec)
    store = SweepDir.open(tmp_path / "out", spec)
    assert store.write_cell(cells[2], {"seconds": 1.0}) is True
    assert store.write_cell(cells[2], {"seconds": 2.0}) is False  # a second result: dropped
    assert SweepDir.open(tmp_path / "out", spec).done() == {2}
    more_runs = load_sweep(write_spec(tmp_path, SPEC.replace("runs = 3", "runs = 4"), "b.toml"))
    with pytest.raises(SweepError, match="runs 3 there, 4 in this spec"):
        SweepDir.open(tmp_path / "out", more_runs)
    other_axes = load_sweep(write_spec(tmp_path, SPEC.replace("[1.0, 3.0]", "[1.0]"), "c.toml"))
    with pytest.raises(SweepError, match="axes differ"):
        SweepDir.open(tmp_path / "out", other_axes)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x").write_text("")
    with pytest.raises(SweepError, match="not empty"):
        SweepDir.open(tmp_path / "junk", spec)


def test_plot_lines_and_their_errors(tmp_path: Path) -> None:
    rows = [{"cell": i, "fleet.uavs": u, "fusion.rule": r, "sensor.sigma_m": s, "runs": 2,
             "ratio": u * (2 if r == "ci" else 1) + s}
            for i, (u, r, s) in enumerate((u, r, s) for u in (16, 8) for r in ("icf", "ci")
                                           for s in (1.0, 3.0))]
    with pytest.raises(SweepError, match="axis sensor.sigma_m takes several values"):
        sweep_plot.lines(rows, "fleet.uavs", "ratio", "fusion.rule")
    with pytest.raises(SweepError, match="nope: no such column"):
        sweep_plot.lines(rows, "fleet.uavs", "nope", "fusion.rule")
    where = sweep_plot.parse_where(["sensor.sigma_m=3"])
    series = sweep_plot.lines(rows, "fleet.uavs", "ratio", "fusion.rule", where)
    assert series == {"ci": [(8, 19.0), (16, 35.0)], "icf": [(8, 11.0), (16, 19.0)]}
    png = sweep_plot.draw(series, "fleet.uavs", "ratio", "fusion.rule", tmp_path / "p.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(SweepError, match="FIELD=VALUE"):
        sweep_plot.parse_where(["fleet.uavs"])


# -- on a real cluster ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory):
    from fleettrack.sweep.cluster import LoopbackCluster

    with LoopbackCluster(2, tmp_path_factory.mktemp("dask")) as c:
        yield c


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict[str, Any]]]:
    d = tmp_path_factory.mktemp("grid")
    spec = write_spec(d)
    return spec, oracle_rows(spec)


@pytest.mark.slow  # real Dask processes
@pytest.mark.io
def test_a_real_cluster_gives_the_single_process_table(tmp_path: Path, cluster, grid,
                                                       capsys) -> None:
    spec, oracle = grid
    out = tmp_path / "out"
    assert cli.main(["sweep", str(spec), "--scheduler", cluster.address, "--workers", "2",
                     "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "8/8 cells" in err and "cells/s" in err and "left" in err
    rows = table.read(out)
    assert exact(rows) == exact(oracle)
    assert same_csv(read_csv(out), oracle)
    ran_on = {json.loads(f.read_text())["ran_on"] for f in (out / "cells").glob("*.json")}
    assert len(ran_on) == 2  # both workers took cells
    # and a cell equals `fleettrack montecarlo` of its own scenario file, bit for bit
    mc = tmp_path / "mc.json"
    assert cli.main(["montecarlo", "--scenario", str(out / "cells" / "c000005.toml"),
                     "--runs", "3", "--seed", "5", "--json", str(mc), "--quiet"]) == 0
    mc_row = table.flatten(json.loads(mc.read_text()))
    assert exact([mc_row]) == exact([{k: rows[5][k] for k in mc_row}])


@pytest.mark.slow  # real Dask processes
@pytest.mark.io
def test_resuming_runs_only_the_missing_cells(tmp_path: Path, cluster, grid) -> None:
    from fleettrack.sweep.cluster import run_sweep

    spec_path, oracle = grid
    spec = load_sweep(spec_path)
    cells = expand(spec)
    out = tmp_path / "out"
    first = run_sweep(spec, cells[:5] + cells[6:7], out, client=cluster.client)
    assert (first.computed, first.skipped) == (6, 0)
    before = {f.name: f.stat().st_mtime_ns for f in (out / "cells").glob("*.json")}
    second = run_sweep(spec, cells, out, client=cluster.client)
    assert (second.total, second.skipped, second.computed, second.duplicates) == (8, 6, 2, 0)
    after = {f.name: f.stat().st_mtime_ns for f in (out / "cells").glob("*.json")}
    assert {k: v for k, v in after.items() if k in before} == before  # untouched
    assert sorted(set(after) - set(before)) == ["c000005.json", "c000007.json"]
    assert exact(table.read(out)) == exact(oracle)
    third = run_sweep(spec, cells, out, client=cluster.client)
    assert (third.computed, third.tasks) == (0, 0)


@pytest.mark.slow  # real Dask processes
@pytest.mark.io
def test_the_default_local_cluster_gives_the_same_table(tmp_path: Path, grid) -> None:
    spec, oracle = grid
    out = tmp_path / "out"
    assert cli.main(["sweep", str(spec), "--workers", "2", "--out", str(out), "--quiet"]) == 0
    assert exact(table.read(out)) == exact(oracle)


@pytest.mark.slow  # real Dask processes
@pytest.mark.io
def test_a_worker_killed_mid_sweep_changes_nothing(tmp_path: Path, cluster, grid) -> None:
    """Last in the file: it leaves the module's cluster with one worker."""
    from fleettrack.sweep.cluster import run_sweep

    spec_path, oracle = grid
    spec = load_sweep(spec_path)
    cells = expand(spec)
    out = tmp_path / "out"
    victim = cluster.address_of("w1")
    outcome: dict[str, Any] = {}

    def sweep() -> None:
        try:
            outcome["run"] = run_sweep(spec, cells, out, client=cluster.client,
                                       tasks_per_worker=2)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the test thread
            outcome["error"] = exc

    t = threading.Thread(target=sweep)
    t.start()
    # kill w1 while it is running a task, once at least one cell is stored
    deadline = time.monotonic() + 120
    killed = False
    while t.is_alive() and time.monotonic() < deadline:
        busy = cluster.client.processing(workers=[victim]).get(victim) or ()
        stored = len(list((out / "cells").glob("*.json"))) if (out / "cells").is_dir() else 0
        if busy and stored >= 1:
            cluster.kill("w1")
            killed = True
            break
        time.sleep(0.01)
    t.join(timeout=180)
    assert not t.is_alive()
    assert "error" not in outcome, outcome.get("error")
    assert killed, "the sweep ended before w1 could be killed mid-task"
    run = outcome["run"]
    assert run.computed == 8 and run.total == 8
    rows = table.read(out)
    assert [r["cell"] for r in rows] == list(range(8))  # complete, no duplicate
    assert exact(rows) == exact(oracle)


def test_task_failures_say_what_to_do() -> None:
    from distributed.scheduler import KilledWorker

    from fleettrack.sweep.cluster import _raise_task_error

    with pytest.raises(SweepError, match="kept dying.*rerun the same command to resume"):
        _raise_task_error(KilledWorker("fleettrack-sweep-x-0", None, 3))
    with pytest.raises(SweepError, match="workers cannot import fleettrack"):
        _raise_task_error(ModuleNotFoundError("No module named 'fleettrack'"))
    with pytest.raises(ZeroDivisionError):  # anything else is a bug: raised as it is
        _raise_task_error(ZeroDivisionError("x"))
