"""A radio-budget study (a sweep of `scenarios/sweeps/radio-budget.toml`): accuracy
against the bytes each follower sends, one panel per fleet size, one line per rule.

Its input is the sweep's `results.csv` (`fleettrack.sweep.table`): one row per cell,
with the axis `fleet.uavs`, the rule (the axis `fusion.rule`, or the column `rule` of
what flew), and the figures `bytes_per_s_per_follower`, `ratio_to_centralized`, `nees`,
`rounds`, `dropped_or_late_fraction` (a scenario with a `[radio]` has them), and
`encoding` where the table has it. A line is a rule in one encoding (the rule alone when
every cell flew doubles); its points are its cells at that N, in order of bytes; each is
labelled with the rounds it flew, and a cell where messages were dropped or late has an
open marker.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

FIGURE = "accuracy_vs_bytes.png"
TABLE = "accuracy_vs_bytes.md"
REQUIRED = ("cell", "fleet.uavs", "bytes_per_s_per_follower",
            "ratio_to_centralized", "nees", "rounds", "dropped_or_late_fraction")


class BudgetStudyError(ValueError):
    """Not a radio-budget sweep table: the message says which file and what it lacks."""


def is_budget_table(path: Path) -> bool:
    """A CSV whose header is a sweep table's (`cell`) with the radio's bytes."""
    try:
        with path.open(newline="") as fh:
            header = next(csv.reader(fh), [])
    except (OSError, UnicodeDecodeError):
        return False
    return "cell" in header and "bytes_per_s_per_follower" in header


def load_rows(path: Path) -> list[dict[str, Any]]:
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        names = reader.fieldnames or []
        missing = [c for c in REQUIRED if c not in names]
        if "fusion.rule" not in names and "rule" not in names:
            missing.append("fusion.rule")
        rule_column = "fusion.rule" if "fusion.rule" in names else "rule"
        if missing:
            raise BudgetStudyError(f"{path}: a radio-budget table needs the columns "
                                   f"{', '.join(missing)} (a sweep of a scenario with [radio])")
        rows = []
        for i, raw in enumerate(reader):
            try:
                rows.append({"n": int(raw["fleet.uavs"]), "rule": raw[rule_column],
                             "encoding": raw.get("encoding") or "float64",
                             "bytes_per_s": float(raw["bytes_per_s_per_follower"]),
                             "ratio": float(raw["ratio_to_centralized"]),
                             "nees": float(raw["nees"]), "rounds": int(float(raw["rounds"])),
                             "lost": float(raw["dropped_or_late_fraction"])})
            except ValueError as exc:
                raise BudgetStudyError(f"{path}: line {i + 2}: {exc}") from None
    if not rows:
        raise BudgetStudyError(f"{path}: the table has no rows")
    return rows


def _unique(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (N, rule, encoding, rounds): cells that flew the same (a rule of
    fixed rounds asked for more) are the same point. Each gets its line's name."""
    doubles = all(r["encoding"] == "float64" for r in rows)
    seen: dict[tuple[int, str, str, int], dict[str, Any]] = {}
    for r in rows:
        line = r["rule"] if doubles else f"{r['rule']} {r['encoding']}"
        seen.setdefault((r["n"], r["rule"], r["encoding"], r["rounds"]), {**r, "line": line})
    return sorted(seen.values(), key=lambda r: (r["n"], r["line"], r["bytes_per_s"]))


def figure(rows: list[dict[str, Any]]) -> Any:
    from fleettrack.report.figures import _plt

    plt = _plt()
    pts = _unique(rows)
    sizes = sorted({r["n"] for r in pts})
    rules = sorted({r["line"] for r in pts})
    cols = min(2, len(sizes))
    nrows = -(-len(sizes) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(5.2 * cols, 3.8 * nrows), squeeze=False)
    colours = {rule: f"C{i % 10}" for i, rule in enumerate(rules)}
    styles = {rule: ("-", "--", ":", "-.")[i // 10 % 4] for i, rule in enumerate(rules)}
    for ax, n in zip(axes.flat, sizes, strict=False):
        for rule in rules:
            line = [r for r in pts if r["n"] == n and r["line"] == rule]
            if not line:
                continue
            xs = [r["bytes_per_s"] for r in line]
            ys = [r["ratio"] for r in line]
            ax.plot(xs, ys, styles[rule], color=colours[rule], label=rule)
            for r in line:
                ax.plot(r["bytes_per_s"], r["ratio"], "o", color=colours[rule],
                        fillstyle="full" if r["lost"] == 0 else "none")
                ax.annotate(str(r["rounds"]), (r["bytes_per_s"], r["ratio"]),
                            textcoords="offset points", xytext=(4, 4), fontsize=7)
        ax.axhline(1.0, color="grey", lw=0.8)
        ax.set_xscale("log")
        ax.set_title(f"N = {n}", fontsize=10)
        ax.set_xlabel("bytes/s per follower")
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes.flat[len(sizes):]:
        ax.set_visible(False)
    for ax in axes[:, 0]:
        ax.set_ylabel("decentralized / centralized RMSE")
    axes.flat[0].legend(fontsize=8)
    fig.suptitle("accuracy against bytes per follower; labels: rounds per step; "
                 "open marker: messages dropped or late", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return fig


def table(rows: list[dict[str, Any]]) -> str:
    """The points as a Markdown table."""
    out = ["| N | rule | encoding | rounds | bytes/s per follower | x centralized | NEES "
           "| dropped or late |", "|---|---|---|---|---|---|---|---|"]
    for r in _unique(rows):
        out.append(f"| {r['n']} | {r['rule']} | {r['encoding']} | {r['rounds']} "
                   f"| {r['bytes_per_s']:,.0f} | {r['ratio']:.3f} | {r['nees']:.2f} "
                   f"| {r['lost']:.1%} |")
    return "\n".join(out) + "\n"


def budget_report(path: str | Path, out_dir: str | Path | None = None) -> dict[str, Path]:
    """The figure and the table of the sweep table at `path`, into `out_dir` (default:
    `<name>-report/` beside it)."""
    from fleettrack.report.figures import _save

    p = Path(path)
    rows = load_rows(p)
    out = Path(out_dir) if out_dir is not None else p.parent / f"{p.stem}-report"
    out.mkdir(parents=True, exist_ok=True)
    (out / TABLE).write_text(table(rows))
    return {FIGURE: _save(figure(rows), out / FIGURE), TABLE: out / TABLE}
