"""A capture's fix gaps everywhere a capture is read or flown: `tlog info`
lists them, `up` warns of them, the simulator reads the capture as montecarlo does
(`targets.capture_truth`), carries the gaps in the run header and the live score
leaves them out. The capture is the real ArduSub one with two fix dropouts cut in."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fleettrack.cli import main
from fleettrack.evaluation import metrics
from fleettrack.evaluation.runlog import load_run, score_run, truth_gaps_of
from fleettrack.launcher import free_base_port
from fleettrack.mavlink import framing
from fleettrack.scenario import load_scenario
from fleettrack.targets import capture_truth, read_fixes
from fleettrack.tlog import TlogWriter, read_tlog

REPO = Path(__file__).resolve().parents[1]
SMALL = REPO.parent / "shared" / "data" / "ardusub_small.tlog"
REAL_FLIGHT = REPO / "scenarios" / "real-flight.toml"
pytestmark = pytest.mark.skipif(not SMALL.is_file(), reason=f"{SMALL} not found")

DROPOUTS_S = ((30.0, 45.0), (100.0, 108.0))
"""Seconds from the first fix in which the cut capture has no GLOBAL_POSITION_INT."""


def cut_capture(path: Path, dropouts_s=DROPOUTS_S) -> Path:
    """The real capture with its position fixes removed inside `dropouts_s` (by the
    autopilot's boot clock, the one the target path runs on); every other record kept."""
    boot0 = None
    with TlogWriter(path) as tlog:
        for rec in read_tlog(SMALL).records:
            if rec.ok and rec.msgid == framing.MSG_GLOBAL_POSITION_INT and rec.msg.lat:
                boot0 = rec.msg.time_boot_ms / 1e3 if boot0 is None else boot0
                t = rec.msg.time_boot_ms / 1e3 - boot0
                if any(a <= t < b for a, b in dropouts_s):
                    continue
            tlog.write(rec.t_us, rec.raw, framed=True)
    return path


@pytest.fixture(scope="module")
def cut(tmp_path_factory) -> Path:
    return cut_capture(tmp_path_factory.mktemp("capture") / "cut.tlog")


@pytest.mark.slow  # cuts and reads the real capture (~1.2 s)
def test_the_cut_capture_has_the_two_gaps_montecarlo_finds(cut: Path) -> None:
    sc = load_scenario(REAL_FLIGHT)
    gaps = capture_truth(cut, sc).gaps_s
    assert len(gaps) == 2
    for (a, b), (lo, hi) in zip(gaps, DROPOUTS_S, strict=True):
        assert lo - 0.5 < a <= lo and hi <= b < hi + 0.5  # the fixes either side of the cut
    assert capture_truth(SMALL, sc).gaps_s == ()  # the capture itself has none


@pytest.mark.slow  # reads the real capture four times (~2 s)
def test_tlog_info_lists_the_fix_gaps_in_json_and_text(
        cut: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "200")  # table cells unwrapped
    expected = capture_truth(cut, load_scenario(REAL_FLIGHT)).gaps_s
    assert main(["tlog", "info", "--json", str(cut)]) == 0
    info = json.loads(capsys.readouterr().out)
    (fg,) = info["fix_gaps"]
    assert (fg["sysid"], fg["compid"], fg["target"], fg["max_gap_s"]) == (1, 1, True, 5.0)
    assert fg["count"] == 2
    assert fg["gaps"] == [[pytest.approx(a, abs=1e-3), pytest.approx(b, abs=1e-3)]
                          for a, b in expected]
    assert fg["total_s"] == pytest.approx(sum(b - a for a, b in expected), abs=2e-3)
    longest = max(expected, key=lambda g: g[1] - g[0])
    assert fg["longest_s"] == pytest.approx(longest[1] - longest[0], abs=2e-3)
    assert fg["longest"] == [pytest.approx(longest[0], abs=1e-3),
                             pytest.approx(longest[1], abs=1e-3)]
    assert fg["fixes"] == read_fixes(cut).t_s.size
    assert main(["tlog", "info", str(cut)]) == 0
    text = capsys.readouterr().out
    assert "fix gaps (no position fix for > 5 s)" in text
    table = text[text.index("fix gaps (no position fix"):]
    (row,) = [ln for ln in table.splitlines() if "│ yes" in ln]
    assert [c.strip() for c in row.split("│")[1:-1]] == [
        "1/1", "yes", f"{fg['fixes']}", "2", f"{fg['total_s']:.1f}", f"{fg['longest_s']:.1f}",
        ", ".join(f"{a:.1f}-{b:.1f}" for a, b in expected)]
    # the whole capture: no gap at 5 s, and one at a threshold below its longest spacing
    assert main(["tlog", "info", "--json", str(SMALL)]) == 0
    assert json.loads(capsys.readouterr().out)["fix_gaps"][0]["count"] == 0
    assert main(["tlog", "info", "--json", "--max-gap", "0.4", str(SMALL)]) == 0
    assert json.loads(capsys.readouterr().out)["fix_gaps"][0]["count"] == 1


@pytest.mark.heavy
def test_tlog_info_refuses_a_bad_max_gap(cut: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for bad in ("0", "-1", "nan"):
        assert main(["tlog", "info", "--max-gap", bad, str(cut)]) == 2
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(err) == 1 and "--max-gap" in err[0]


def test_a_header_without_gaps_or_with_bad_ones_scores_everything() -> None:
    assert truth_gaps_of({}) == ()
    assert truth_gaps_of({"truth_gaps_s": [[1, 2.5], "x", [3], [4, "5"]]}) == ((1.0, 2.5),)
    assert truth_gaps_of({"truth_gaps_s": "nonsense"}) == ()


@pytest.mark.fleet
@pytest.mark.timeout(240)
def test_up_warns_of_the_gaps_and_the_live_score_leaves_them_out(
        cut: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sc = load_scenario(REAL_FLIGHT)
    expected = capture_truth(cut, sc).gaps_s
    out = tmp_path / "run"
    code = main(["up", "--scenario", str(REAL_FLIGHT), "--target-from", str(cut),
                 "--duration", "60", "--speed", "10", "--out", str(out), "--gcs", "none",
                 "--mqtt", "none", "--realtime", "off", "--quiet",
                 "--base-port", str(free_base_port(sc.n_uavs))])
    err = capsys.readouterr().err
    assert code == 0, err + (out / "sim.log").read_text()
    # the console warns of each gap before the fleet starts
    a, b = expected[0]
    assert f"warning: {cut}: no fix from {a:.1f} s to {b:.1f} s" in " ".join(err.split())
    # the simulator read the capture as montecarlo does, and said so in the run header
    run = load_run(out / "run.tlog")
    assert truth_gaps_of(run.info) == expected
    assert "fix gap" in (out / "sim.log").read_text()
    # the live score leaves the gap inside the 60 s run out, and says how much
    summary = json.loads((out / "score.json").read_text())
    gap_in_run = min(b, 60.0) - a
    assert summary["tracking"]["unscored_s"] == pytest.approx(gap_in_run, abs=0.25)
    # ... as montecarlo's window would: the same figures from the run without the gaps
    window = ((run.t_s >= sc.score_from_s - 1e-9) & ~np.isnan(run.truth[:, 0])
              & ~metrics.in_intervals(run.t_s, expected))
    err2 = ((run.est_x[:, :, :2] - run.truth[:, None, :2]) ** 2).sum(axis=-1)
    per_uav = metrics.rmse(err2[window], axis=0)
    assert [u["rmse_estimate_m"] for u in summary["uavs"]] == pytest.approx(list(per_uav),
                                                                            rel=1e-9)
    run.info["truth_gaps_s"] = []  # the header's gaps are what leaves them out
    assert score_run(run)["tracking"]["unscored_s"] == 0.0
