"""`fleettrack report`: PNG figures and a self-contained HTML page from a real run."""

from __future__ import annotations

import base64
import re
from pathlib import Path

import pytest

from fleettrack.cli import main
from tests.fleet_helpers import fly_short_run

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURES = ("topview.png", "trajectories.png", "errors.png", "fdi.png", "summary.png")

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tlog = fly_short_run(tmp_path_factory)
    out = tmp_path_factory.mktemp("report")
    assert main(["report", str(tlog.parent), "--out", str(out)]) == 0
    return out


@pytest.mark.fleet
def test_figures_are_valid_pngs(report_dir):
    for name in FIGURES:
        data = (report_dir / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 10_000, name


@pytest.mark.fleet
def test_html_embeds_the_figures_and_the_tables(report_dir):
    page = (report_dir / "report.html").read_text()
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(images) == 4
    assert all(base64.b64decode(img).startswith(PNG_MAGIC) for img in images)
    for uav in range(1, 9):
        assert re.search(rf"<tr><td>{uav}</td><td>", page), uav
    assert "<td>mean</td>" in page and "loc" in page and "cn" in page
    assert "src=\"http" not in page and "<link" not in page  # self-contained


def test_missing_run(tmp_path):
    assert main(["report", str(tmp_path / "nope")]) == 2


def test_no_header_of_the_summary_table_is_clipped():
    """Each header's text fits inside its cell (the "slot err m (median)" header was cut)."""
    from fleettrack.report.figures import summary_figure

    uav = {"id": 1, "rmse_measurement_m": 3.14159, "rmse_estimate_m": 1.23456,
           "ratio_to_centralized": 1.05, "nees": 1.38, "formation_median_m": 12.3,
           "nees_interval": [0.79, 1.24], "nees_consistent": False,
           "estimates_published": 1234}
    summary = {"uavs": [dict(uav, id=i) for i in range(1, 9)],
               "mean": {k: v for k, v in uav.items() if k != "id"},
               "centralized": {"rmse_m": 1.1}, "score_window_s": [20.0, 120.0],
               "scenario": "paper"}
    fig, table = summary_figure(summary)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    headers = [cell for (row, _), cell in table.get_celld().items() if row == 0]
    assert len(headers) == 8
    for cell in headers:
        text = cell.get_text().get_window_extent(renderer)
        box = cell.get_window_extent(renderer)
        assert box.x0 <= text.x0 and text.x1 <= box.x1, cell.get_text().get_text()
