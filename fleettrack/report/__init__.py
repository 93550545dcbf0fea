"""Reports of a recorded run: the paper's figures as PNG files and one self-contained HTML page."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Report:
    out_dir: Path
    figures: dict[str, Path]
    html: Path
    summary: dict


def make_report(tlog: str | Path, out_dir: str | Path | None = None) -> Report:
    """Load, score and render a run: PNGs and report.html into `out_dir` (default: beside
    the tlog, in `report/`)."""
    from fleettrack.evaluation.runlog import load_run, score_run
    from fleettrack.report.figures import render_all
    from fleettrack.report.html import write_html

    tlog = Path(tlog)
    out = Path(out_dir) if out_dir is not None else tlog.parent / "report"
    run = load_run(tlog)
    summary = score_run(run)
    figures = render_all(run, summary, out)
    page = write_html(summary, figures, out / "report.html",
                      f"fleettrack report: {run.scenario.name}", str(tlog))
    return Report(out, figures, page, summary)


__all__ = ["Report", "make_report"]
