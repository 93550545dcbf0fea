"""The output directory of a sweep: its spec, one file per finished cell, the table.

    DIR/sweep.json          the spec as it identifies the figures (checked on resume)
    DIR/cells/c000042.json  one finished cell: axis values, scenario, montecarlo summary
    DIR/cells/c000042.toml  that cell's scenario, for `fleettrack montecarlo --scenario`
    DIR/results.parquet     the tidy table, one row per finished cell
    DIR/results.csv

A cell file is written whole and renamed into place, so a cell is either done
or not; a crash never leaves half a cell. Done cells are the files present, so
a resumed sweep skips exactly those, and a cell finished twice (a task that
ran again after its worker died) stays one file and one row.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from fleettrack.sweep import table
from fleettrack.sweep.spec import Cell, SweepError, SweepSpec

FORMAT = 1
SPEC_FILE = "sweep.json"
CELLS = "cells"


def _canon(obj: Any) -> Any:
    return json.loads(json.dumps(obj, sort_keys=True))


class SweepDir:
    def __init__(self, path: Path, spec: SweepSpec):
        self.path = path
        self.spec = spec
        self.cells_dir = path / CELLS

    @classmethod
    def open(cls, path: str | Path, spec: SweepSpec) -> SweepDir:
        """Create DIR for `spec`, or reopen it when it holds the same sweep; else SweepError."""
        p = Path(path)
        if p.exists() and not p.is_dir():
            raise SweepError(f"--out {p}: exists and is not a directory")
        stored = p / SPEC_FILE
        mine = _canon(spec.canonical())
        if stored.is_file():
            try:
                theirs = json.loads(stored.read_text(encoding="utf-8"))["spec"]
            except (ValueError, KeyError) as exc:
                raise SweepError(f"{stored}: unreadable ({exc}); remove DIR or use another "
                                 f"--out") from None
            if theirs != mine:
                why = _difference(theirs, mine)
                raise SweepError(f"--out {p}: holds a different sweep ({why}); "
                                 f"use another --out, or remove {p} to start over")
        elif p.is_dir() and any(p.iterdir()):
            raise SweepError(f"--out {p}: not empty and holds no {SPEC_FILE}; "
                             f"give a new or empty directory")
        else:
            p.mkdir(parents=True, exist_ok=True)
            _write_json(stored, {"format": FORMAT, "name": spec.name,
                                 "base_file": spec.base_file, "spec": mine})
        (p / CELLS).mkdir(exist_ok=True)
        return cls(p, spec)

    def done(self) -> set[int]:
        out = set()
        for f in self.cells_dir.glob("c*.json"):
            try:
                out.add(int(f.stem[1:]))
            except ValueError:
                continue
        return out

    def cell_file(self, index: int) -> Path:
        return self.cells_dir / f"c{index:06d}.json"

    def write_cell(self, cell: Cell, summary: dict[str, Any], ran_on: Any = None) -> bool:
        """Store a finished cell; False (and nothing written) when it is already stored."""
        target = self.cell_file(cell.index)
        if target.exists():
            return False
        import tomli_w

        scen = self.cells_dir / f"{cell.key}.toml"
        tmp = scen.with_name(f".{scen.name}.{os.getpid()}.tmp")
        tmp.write_text(tomli_w.dumps(cell.data), encoding="utf-8")
        os.replace(tmp, scen)
        _write_json(target, {"cell": cell.index, "values": [list(v) for v in cell.values],
                             "runs": self.spec.runs, "seed": self.spec.seed,
                             "ran_on": ran_on, "scenario": cell.data, "summary": summary})
        return True

    def read_cell(self, index: int) -> dict[str, Any]:
        return json.loads(self.cell_file(index).read_text(encoding="utf-8"))

    def rows(self, cells: Iterable[Cell]) -> list[dict[str, Any]]:
        done = self.done()
        rows = []
        for c in cells:
            if c.index in done:
                rec = self.read_cell(c.index)
                rows.append(table.cell_row(c.index, c.values, rec["runs"], rec["seed"],
                                           rec["summary"]))
        return rows

    def write_table(self, cells: Iterable[Cell]) -> tuple[Path, Path] | None:
        rows = self.rows(cells)
        return table.write(rows, self.path) if rows else None


def _difference(theirs: dict[str, Any], mine: dict[str, Any]) -> str:
    for key in ("runs", "seed"):
        if theirs.get(key) != mine.get(key):
            return f"{key} {theirs.get(key)} there, {mine.get(key)} in this spec"
    if theirs.get("axes") != mine.get("axes"):
        return "its axes differ from this spec's"
    if theirs.get("base") != mine.get("base"):
        return "its base scenario differs from this spec's"
    return "its spec differs"


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)
