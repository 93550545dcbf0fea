"""`fleettrack report STUDY`: a scale study's ratio against N, drawn from the study's numbers."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fleettrack.cli import main
from fleettrack.report.study import (
    FIGURE,
    Study,
    StudyError,
    StudyRow,
    load_study,
    ratio_figure,
    write_study,
)

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

# made-up numbers, each distinct, so a figure drawn from anything else cannot match
RATIO = {("ring", "icf"): [1.03, 1.21, 1.65, 2.35], ("ring", "relay"): [1.005, 1.034, 1.11, 1.29],
         ("ring-k (k=2)", "icf"): [1.002, 1.05, 1.30, 1.81],
         ("ring-k (k=2)", "relay"): [1.001, 1.008, 1.044, 1.134]}
BOUND = {"ring": [1.004, 1.031, 1.108, 1.291], "ring-k (k=2)": [1.0005, 1.0072, 1.041, 1.133]}
SIZES = [8, 16, 32, 64]


def made_up() -> Study:
    rows = []
    for (topo, rule), ratios in RATIO.items():
        for i, n in enumerate(SIZES):
            rows.append(StudyRow(topo, n, rule, 3, BOUND[topo][i], ratios[i], 1.0 + i / 10,
                                 4, 8 if topo == "ring" else 16))
    rows.append(StudyRow("ring", 128, "icf", 3, 1.6))  # a bound-only row: no ratio drawn
    return Study(tuple(rows[::-1]), "nominal", 200, 1)  # order of the rows does not matter


def test_the_figure_is_drawn_from_the_studys_numbers() -> None:
    fig = ratio_figure(made_up())
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert [ax.get_title() for ax in axes] == ["ring", "ring-k (k=2)"]  # as the rows come
    for ax in axes:
        topo = ax.get_title()
        lines = {ln.get_label(): ln for ln in ax.get_lines() if not ln.get_label().startswith("_")}
        assert set(lines) == {"bound (3 rounds)", "icf", "relay"}
        for rule in ("icf", "relay"):
            assert list(lines[rule].get_xdata()) == SIZES
            np.testing.assert_array_equal(lines[rule].get_ydata(), RATIO[(topo, rule)])
        bound = lines["bound (3 rounds)"]
        assert bound.get_linestyle() == "--"
        sizes = SIZES + [128] if topo == "ring" else SIZES
        assert list(bound.get_xdata()) == sizes
        np.testing.assert_array_equal(bound.get_ydata(),
                                      BOUND[topo] + ([1.6] if topo == "ring" else []))
    assert "nominal, 200 runs, seed 1" in fig._suptitle.get_text()
    import matplotlib.pyplot as plt

    plt.close(fig)


@pytest.mark.parametrize("name", ["study.json", "study.csv"])
def test_report_writes_the_figure_of_a_study_file(tmp_path: Path, name: str) -> None:
    study = made_up()
    path = write_study(study, tmp_path / name)
    assert load_study(path) == study if name.endswith(".json") else \
        load_study(path).rows == study.rows  # CSV keeps the rows, not the run count
    out = tmp_path / "fig"
    assert main(["report", str(path), "--out", str(out)]) == 0
    data = (out / FIGURE).read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 10_000


@pytest.mark.parametrize(("name", "text", "says"), [
    ("s.json", "{not json", "not JSON"),
    ("s.json", '{"rows": []}', "not a scale study"),
    ("s.json", '{"study": "scale", "rows": []}', "no rows"),
    ("s.json", '{"study": "scale", "rows": [{"topology": "ring", "n": 8, "rule": "icf", '
               '"rounds": 3}]}', "row 1: no bound"),
    ("s.json", '{"study": "scale", "rows": [{"topology": "ring", "n": 8, "rule": "icf", '
               '"rounds": 3, "bound": "high"}]}', "bound must be a number, got 'high'"),
    ("s.csv", "topology,n,rule\nring,8,icf\n", "CSV header must name"),
    ("s.csv", "topology,n,rule,rounds,bound\nring,8.5,icf,3,1.0\n",
     "line 2: n must be a whole number >= 1"),
])
def test_a_bad_study_file_gets_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                               name: str, text: str, says: str) -> None:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(StudyError, match=says.replace("(", r"\(")):
        load_study(path)
    assert main(["report", str(path), "--out", str(tmp_path / "fig")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and says in err and str(path) in err
    assert not (tmp_path / "fig" / FIGURE).exists()


def test_a_missing_study_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["report", str(tmp_path / "none.json")]) == 2
    assert "no such file" in capsys.readouterr().err


@pytest.mark.io
def test_bench_scale_writes_a_study_that_report_draws(tmp_path: Path) -> None:
    nominal = (ROOT / "scenarios" / "nominal.toml").read_text()
    short = nominal.replace("duration_s = 120.0", "duration_s = 6.0").replace(
        "score_from_s = 20.0", "score_from_s = 2.0")
    assert short != nominal
    (tmp_path / "short.toml").write_text(short)
    study_path = tmp_path / "study.csv"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_scale.py"),
                    "--scenario", str(tmp_path / "short.toml"), "--runs", "2",
                    "--sizes", "8", "16", "--rules", "icf", "relay", "--topologies", "ring",
                    "--out", str(study_path)], check=True, capture_output=True, timeout=300)
    study = load_study(study_path)
    assert [(r.n, r.rule) for r in study.rows] == [(8, "icf"), (8, "relay"), (16, "icf"),
                                                   (16, "relay")]
    for r in study.rows:
        assert r.topology == "ring" and r.rounds == 3 and r.messages_sent == 4
        assert r.messages_received == 8 and r.ratio is not None and r.nees is not None
        assert 1.0 <= r.bound < 1.1 and r.ratio > 0.9
    assert main(["report", str(study_path), "--out", str(tmp_path / "fig")]) == 0
    assert (tmp_path / "fig" / FIGURE).read_bytes().startswith(PNG_MAGIC)
