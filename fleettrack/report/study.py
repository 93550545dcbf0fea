"""A scale study (`benchmarks/bench_scale.py --out FILE`): its file format, and the figure
of the decentralized/centralized RMSE ratio against the fleet's size N, one panel per
topology, one line per fusion rule, with the delayed-information bound for the same
graph and rounds as the reference (dashed).

The study is JSON, `{"study": "scale", "scenario": ..., "runs": ..., "seed": ...,
"rows": [ROW, ...]}`, or CSV with one ROW per line under a header of the same names. A ROW:

- `topology` (text, e.g. "ring", "ring-k (k=2)"), `n` (followers), `rule`, `rounds`;
- `bound`: the bound's fleet-mean RMSE over the centralized one (required);
- `ratio`, `nees`: the Monte Carlo's (empty or absent for a bound-only row);
- optional: `messages_sent`, `messages_received` (per follower per step), `rmse_m`,
  `bound_rmse_m`, `centralized_m`, `worst_ratio`, `seconds`.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

STUDY_KIND = "scale"
FIGURE = "ratio_vs_n.png"


class StudyError(ValueError):
    """A study file that cannot be read: the message says which file and what to fix."""


@dataclass(frozen=True)
class StudyRow:
    topology: str
    n: int
    rule: str
    rounds: int
    bound: float
    ratio: float | None = None
    nees: float | None = None
    messages_sent: int | None = None
    messages_received: int | None = None
    rmse_m: float | None = None
    bound_rmse_m: float | None = None
    centralized_m: float | None = None
    worst_ratio: float | None = None
    seconds: float | None = None


@dataclass(frozen=True)
class Study:
    rows: tuple[StudyRow, ...]
    scenario: str = ""
    runs: int | None = None
    seed: int | None = None

    def topologies(self) -> list[str]:
        return list(dict.fromkeys(r.topology for r in self.rows))

    def rules(self) -> list[str]:
        return list(dict.fromkeys(r.rule for r in self.rows))

    def to_json(self) -> dict[str, Any]:
        return {"study": STUDY_KIND, "scenario": self.scenario, "runs": self.runs,
                "seed": self.seed, "rows": [asdict(r) for r in self.rows]}


_REQUIRED = ("topology", "n", "rule", "rounds", "bound")
_INT = {"n", "rounds", "messages_sent", "messages_received"}
_TEXT = {"topology", "rule"}


def _row(raw: dict[str, Any], where: str) -> StudyRow:
    missing = [k for k in _REQUIRED if raw.get(k) in (None, "")]
    if missing:
        raise StudyError(f"{where}: no {', '.join(missing)} (a study row needs "
                         f"{', '.join(_REQUIRED)})")
    values: dict[str, Any] = {}
    for f in fields(StudyRow):
        v = raw.get(f.name)
        if v is None or v == "":
            continue
        if f.name in _TEXT:
            values[f.name] = str(v)
            continue
        try:
            num = float(v)
        except (TypeError, ValueError):
            raise StudyError(f"{where}: {f.name} must be a number, got {v!r}") from None
        if not math.isfinite(num):
            raise StudyError(f"{where}: {f.name} must be finite, got {v!r}")
        if f.name in _INT:
            if num != int(num) or num < (1 if f.name in ("n", "rounds") else 0):
                raise StudyError(f"{where}: {f.name} must be a whole number"
                                 f"{' >= 1' if f.name in ('n', 'rounds') else ''}, got {v!r}")
            values[f.name] = int(num)
        else:
            values[f.name] = num
    return StudyRow(**values)


def load_study(path: str | Path) -> Study:
    """Read a study file (.json or .csv); StudyError (one line) if it is not one."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise StudyError(f"{p}: cannot read it ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise StudyError(f"{p}: not a text file (a study is JSON or CSV from "
                         f"benchmarks/bench_scale.py --out)") from None
    meta: dict[str, Any] = {}
    if p.suffix.lower() == ".csv":
        reader = csv.DictReader(text.splitlines())
        if not reader.fieldnames or not set(_REQUIRED) <= set(reader.fieldnames):
            raise StudyError(f"{p}: its CSV header must name {', '.join(_REQUIRED)} "
                             f"(got {', '.join(reader.fieldnames or []) or 'nothing'})")
        raw_rows: Sequence[Any] = list(reader)
        where = [f"{p}: line {i + 2}" for i in range(len(raw_rows))]
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise StudyError(f"{p}: not JSON ({exc.msg} at line {exc.lineno}); a study is "
                             f"JSON or CSV from benchmarks/bench_scale.py --out") from None
        if isinstance(data, dict):
            if data.get("study") != STUDY_KIND or not isinstance(data.get("rows"), list):
                raise StudyError(f"{p}: not a scale study (expected {{\"study\": "
                                 f"\"{STUDY_KIND}\", \"rows\": [...]}}, from "
                                 f"benchmarks/bench_scale.py --out)")
            meta = data
            raw_rows = data["rows"]
        elif isinstance(data, list):
            raw_rows = data
        else:
            raise StudyError(f"{p}: not a scale study (a JSON object with \"rows\")")
        where = [f"{p}: row {i + 1}" for i in range(len(raw_rows))]
    if not raw_rows:
        raise StudyError(f"{p}: the study has no rows")
    rows = []
    for raw, w in zip(raw_rows, where, strict=True):
        if not isinstance(raw, dict):
            raise StudyError(f"{w}: a row must be an object of named values")
        rows.append(_row(raw, w))
    runs, seed = meta.get("runs"), meta.get("seed")
    return Study(tuple(rows), str(meta.get("scenario") or ""),
                 runs if isinstance(runs, int) else None,
                 seed if isinstance(seed, int) else None)


def write_study(study: Study, path: str | Path) -> Path:
    """As JSON, or CSV when the name ends in .csv."""
    p = Path(path)
    if p.suffix.lower() == ".csv":
        with p.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=[f.name for f in fields(StudyRow)])
            w.writeheader()
            for r in study.rows:
                w.writerow({k: ("" if v is None else v) for k, v in asdict(r).items()})
    else:
        p.write_text(json.dumps(study.to_json(), indent=2) + "\n")
    return p


def ratio_figure(study: Study) -> Any:
    """The figure (matplotlib): per topology, each rule's Monte Carlo ratio against N
    (solid, markers) and the bound for each number of rounds (dashed, black), with 1.0
    (the centralized filter) in grey."""
    from fleettrack.report.figures import _colours, _plt

    plt = _plt()
    topologies = study.topologies()
    rules = study.rules()
    colour = dict(zip(rules, _colours(len(rules)), strict=True))
    fig, axes = plt.subplots(1, len(topologies), figsize=(5.0 * len(topologies), 4.0),
                             sharey=True, squeeze=False)
    for ax, topo in zip(axes.flat, topologies, strict=True):
        rows = [r for r in study.rows if r.topology == topo]
        sizes = sorted({r.n for r in rows})
        ax.axhline(1.0, color="0.7", lw=0.8)
        for rounds in sorted({r.rounds for r in rows}):
            b = {r.n: r.bound for r in rows if r.rounds == rounds}
            ns = sorted(b)
            ax.plot(ns, [b[n] for n in ns], "--", color="black", lw=1.2,
                    label=f"bound ({rounds} round{'s' if rounds != 1 else ''})")
        for rule in rules:
            pts = sorted((r.n, r.ratio) for r in rows if r.rule == rule and r.ratio is not None)
            if pts:
                ax.plot([n for n, _ in pts], [v for _, v in pts], "o-", color=colour[rule],
                        lw=1.5, ms=5, label=rule)
        ax.set_xscale("log", base=2)
        ax.set_xticks(sizes)
        ax.set_xticklabels([str(n) for n in sizes])
        ax.set_xlabel("followers N")
        ax.set_title(topo, fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    axes.flat[0].set_ylabel("decentralized / centralized RMSE")
    what = ", ".join(x for x in (study.scenario,
                                 f"{study.runs} runs" if study.runs else "",
                                 f"seed {study.seed}" if study.seed is not None else "") if x)
    fig.suptitle("ratio to the centralized filter against the fleet's size"
                 + (f" ({what})" if what else "") + "; dashed: the delayed-information bound",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    return fig


def study_report(path: str | Path, out_dir: str | Path | None = None) -> dict[str, Path]:
    """Read the study at `path` and write its figure into `out_dir` (default: beside the
    file, in `<name>-report/`); returns name -> path."""
    from fleettrack.report.figures import _save

    p = Path(path)
    study = load_study(p)
    out = Path(out_dir) if out_dir is not None else p.parent / f"{p.stem}-report"
    out.mkdir(parents=True, exist_ok=True)
    return {FIGURE: _save(ratio_figure(study), out / FIGURE)}
