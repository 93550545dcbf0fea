"""One self-contained `report.html`: the figures embedded as base64 PNG, the scores as tables."""

from __future__ import annotations

import base64
import html
from pathlib import Path

from fleettrack.report.figures import summary_rows

CAPTIONS = {
    "topview.png": "Formation around the target before and after the fault onsets "
                   "(the paper's Figs 1, 3, 5).",
    "trajectories.png": "Target truth and each follower's estimate (Figs 2, 4, 6).",
    "errors.png": "Error in measurement against error in estimation per follower (Figs 7-9).",
    "fdi.png": "Fault detection and isolation timeline.",
}

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1300px; color: #222; }
table { border-collapse: collapse; margin: 1em 0; }
th, td { border: 1px solid #ccc; padding: 3px 9px; text-align: right; }
th { background: #f0f0f0; }
tr.mean td { font-weight: bold; }
figure { margin: 1.5em 0; }
img { max-width: 100%; }
figcaption { color: #555; font-size: 0.9em; }
"""


def _table(head: list[str], rows: list[list[str]], cls_last: str | None = None) -> str:
    out = ["<table>", "<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    for i, row in enumerate(rows):
        cls = f' class="{cls_last}"' if cls_last and i == len(rows) - 1 else ""
        out.append(f"<tr{cls}>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _fdi_table(summary: dict) -> str:
    fdi = summary.get("fdi")
    if not fdi or not fdi.get("faults"):
        return "<p>No labelled fault.</p>"

    def f(v: object, d: int = 2) -> str:
        return "-" if v is None else f"{v:.{d}f}"  # type: ignore[str-format]

    head = ["fault", "UAV", "onset s", "detected", "<= 1 s", "median delay s", "isolated"]
    rows = [[str(x["type"]), str(x["uav"]), f(x["onset_s"], 1),
             f"{100 * x['detected_fraction']:.1f} %",
             f"{100 * x['detected_within_1s_fraction']:.1f} %", f(x["median_delay_s"]),
             f"{100 * x['isolated_fraction']:.1f} %"] for x in fdi["faults"]]
    return (_table(head, rows) + f"<p>False alarms: {fdi['false_alarms_per_10k_steps']:.2f} "
            "per 10,000 node-steps.</p>")


def write_html(summary: dict, figures: dict[str, Path], path: Path, title: str,
               source: str) -> Path:
    head, rows = summary_rows(summary)
    cent = summary.get("centralized", {}).get("rmse_m")
    lo, hi = summary["score_window_s"]
    parts = [
        "<!doctype html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        f"<p>Run <code>{html.escape(source)}</code>: scenario "
        f"<b>{html.escape(str(summary.get('scenario', '?')))}</b>, seed "
        f"{html.escape(str(summary.get('seed', '-')))}, {summary.get('steps', '?')} steps of "
        f"{summary.get('dt_s', '?')} s, scored {lo:g}-{hi:g} s. Centralized KF over all "
        f"delivered observations: {'-' if cent is None else f'{cent:.3f}'} m.</p>",
        "<h2>Tracking</h2>", _table(head, rows, cls_last="mean"),
        "<h2>Fault detection and isolation</h2>", _fdi_table(summary),
    ]
    for name, p in figures.items():
        if name == "summary.png":
            continue
        data = base64.b64encode(p.read_bytes()).decode("ascii")
        cap = CAPTIONS.get(name, name)
        parts.append(f'<figure><img alt="{html.escape(name)}" '
                     f'src="data:image/png;base64,{data}"><figcaption>{html.escape(cap)}'
                     "</figcaption></figure>")
    parts.append("</body></html>")
    path.write_text("\n".join(parts) + "\n", encoding="utf-8")
    return path
