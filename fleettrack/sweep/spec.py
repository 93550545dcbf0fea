"""Sweep specs: a base scenario, runs, a seed and axes; expanded into validated cells.

A spec is a TOML file:

    base = "scenarios/paper.toml"   # relative to the spec file, else to the working directory
    runs = 10
    seed = 1
    [axes]
    "fleet.uavs" = [8, 16]
    "sensor.sigma_m" = [1.0, 3.0]
    "faults[1].start_s" = [10.0, 20.0]

An axis is a dotted scenario field (`table.key`, `faults[i].key`, or a whole
top-level value); its values are what the scenario file would hold there. The
grid is the Cartesian product, first axis slowest. Each cell's scenario data
goes through the scenario validator (`parse_scenario`); its errors come back
prefixed with the cell, so a user sees which combination is wrong.
"""

from __future__ import annotations

import copy
import itertools
import json
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fleettrack.scenario import Scenario, ScenarioError, parse_scenario
from fleettrack.scenario.files import read_toml

MAX_CELLS = 100_000
"""A grid larger than this is refused: almost surely a typo in an axis."""

_SPEC_KEYS = ("base", "runs", "seed", "axes", "name", "description")
_PART = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?$")


class SweepError(ValueError):
    """A sweep spec, its cells or its output directory is wrong; the message says what to fix."""


@dataclass(frozen=True)
class Axis:
    field: str  # dotted scenario field, e.g. "fleet.uavs" or "faults[0].p"
    values: tuple[Any, ...]


@dataclass(frozen=True)
class SweepSpec:
    base_file: str  # as resolved, for messages
    base: dict[str, Any]  # the base scenario's TOML data
    runs: int
    seed: int
    axes: tuple[Axis, ...]
    name: str = "sweep"

    @property
    def n_cells(self) -> int:
        n = 1
        for a in self.axes:
            n *= len(a.values)
        return n

    def canonical(self) -> dict[str, Any]:
        """What identifies the sweep's figures: stored beside the results and compared on resume."""
        return {
            "base": self.base,
            "runs": self.runs,
            "seed": self.seed,
            "axes": [[a.field, list(a.values)] for a in self.axes],
        }


@dataclass(frozen=True)
class Cell:
    index: int
    values: tuple[tuple[str, Any], ...]  # (axis field, value), in axis order
    data: dict[str, Any]  # the cell's scenario as TOML data
    scenario: Scenario

    @property
    def key(self) -> str:
        return f"c{self.index:06d}"

    def label(self) -> str:
        return cell_label(self.index, self.values)


def cell_label(index: int, values: Sequence[tuple[str, Any]]) -> str:
    """How messages name a cell: `cell 3 (fleet.uavs=16, fusion.rule="ci")`."""
    inner = ", ".join(f"{f}={_show(v)}" for f, v in values)
    return f"cell {index} ({inner})" if inner else f"cell {index}"


def _show(v: Any) -> str:
    return json.dumps(v) if isinstance(v, str | list | dict) else repr(v)


# -- parsing ---------------------------------------------------------------------


def load_sweep(path: str | Path) -> SweepSpec:
    p = Path(path)
    data = read_toml(p, "sweep spec", SweepError)
    try:
        return parse_sweep(data, spec_dir=p.parent, name=p.stem)
    except SweepError as exc:
        raise SweepError(f"{p}: {exc}") from None


def parse_sweep(data: dict[str, Any], spec_dir: Path | None = None, name: str = "sweep",
                base: dict[str, Any] | None = None) -> SweepSpec:
    """Check a spec's own fields; `base` gives the base scenario's data instead of reading it."""
    extra = sorted(set(data) - set(_SPEC_KEYS))
    if extra:
        raise SweepError(f"{extra[0]}: unknown field (known: {', '.join(_SPEC_KEYS)})")
    runs = data.get("runs")
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise SweepError(f"runs: must be an integer >= 1 (runs per cell), got {runs!r}")
    seed = data.get("seed", 1)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SweepError(f"seed: must be an integer >= 0, got {seed!r}")
    base_file = "(given)"
    if base is None:
        ref = data.get("base")
        if not isinstance(ref, str) or not ref:
            raise SweepError("base: missing (the scenario file every cell starts from)")
        path = _resolve_base(ref, spec_dir)
        base_file = str(path)
        try:
            base = tomllib.loads(path.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise SweepError(f"base: {path} is not valid TOML: {exc}") from None
    raw_axes = data.get("axes", {})
    if not isinstance(raw_axes, dict):
        raise SweepError("axes: must be a table of \"dotted.field\" = [values]")
    axes = []
    for field_name, values in raw_axes.items():
        if isinstance(values, dict):  # an unquoted dotted key: fleet.uavs = [...] nests
            raise SweepError(f"axes.{field_name}: quote dotted fields, e.g. "
                             f"\"{field_name}.{next(iter(values), 'key')}\" = [...]")
        if not isinstance(values, list) or not values:
            raise SweepError(f"axes.\"{field_name}\": must be a non-empty list of values, "
                             f"got {values!r}")
        seen = [json.dumps(v, sort_keys=True, default=str) for v in values]
        if len(set(seen)) != len(seen):
            raise SweepError(f"axes.\"{field_name}\": repeated value in {values!r}")
        _split(field_name)  # syntax
        axes.append(Axis(field_name, tuple(values)))
    spec = SweepSpec(base_file, base, runs, seed, tuple(axes),
                     name=str(data.get("name", name)))
    if spec.n_cells > MAX_CELLS:
        raise SweepError(f"axes: {spec.n_cells} cells is more than {MAX_CELLS}; "
                         f"split the sweep")
    return spec


def _resolve_base(ref: str, spec_dir: Path | None) -> Path:
    candidates = [Path(ref)] if Path(ref).is_absolute() else [
        *(([spec_dir / ref]) if spec_dir is not None else []), Path(ref)]
    for c in candidates:
        if c.is_file():
            return c
    tried = " or ".join(str(c) for c in candidates)
    raise SweepError(f"base: no scenario file {tried}")


def _split(field_name: str) -> list[tuple[str, int | None]]:
    parts = []
    for part in field_name.split("."):
        m = _PART.match(part)
        if m is None:
            raise SweepError(f"axes.\"{field_name}\": {part!r} is not a field name "
                             f"(use table.key or faults[i].key)")
        parts.append((m.group(1), int(m.group(2)) if m.group(2) is not None else None))
    return parts


def set_field(data: dict[str, Any], field_name: str, value: Any) -> None:
    """Set a dotted field in scenario TOML data in place, creating tables on the way."""
    node: Any = data
    parts = _split(field_name)
    for depth, (key, index) in enumerate(parts):
        last = depth == len(parts) - 1
        if not isinstance(node, dict):
            where = ".".join(f"{k}[{i}]" if i is not None else k for k, i in parts[:depth])
            raise SweepError(f"axes.\"{field_name}\": {where} holds a value, not a table")
        if index is None:
            if last:
                node[key] = copy.deepcopy(value)
            else:
                node = node.setdefault(key, {})
            continue
        items = node.get(key)
        if not isinstance(items, list) or index >= len(items):
            have = len(items) if isinstance(items, list) else 0
            raise SweepError(f"axes.\"{field_name}\": the base scenario has {have} "
                             f"{key} entries, so {key}[{index}] does not exist")
        if last:
            items[index] = copy.deepcopy(value)
        else:
            node = items[index]


def expand(spec: SweepSpec) -> list[Cell]:
    """Every cell of the grid, each through the scenario validator; the first bad one raises."""
    cells = []
    grids = [a.values for a in spec.axes]
    for index, combo in enumerate(itertools.product(*grids)):
        values = tuple((a.field, v) for a, v in zip(spec.axes, combo, strict=True))
        data = copy.deepcopy(spec.base)
        label = cell_label(index, values)
        try:
            for f, v in values:
                set_field(data, f, v)
            scenario = parse_scenario(data, name=f"{spec.name}-{index}")
        except SweepError as exc:
            raise SweepError(f"{label}: {exc}") from None
        except ValueError as exc:  # ScenarioError, or a core config refusing a value
            raise SweepError(f"{label}: {exc}") from None
        cells.append(Cell(index, values, data, scenario))
    return cells


def scenario_of(data: dict[str, Any], name: str) -> Scenario:
    """What a worker runs: the same validator over the same data (already checked once)."""
    try:
        return parse_scenario(data, name=name)
    except ScenarioError as exc:  # pragma: no cover - expand() checked it first
        raise SweepError(f"{name}: {exc}") from None


def axis_fields(spec: SweepSpec) -> Sequence[str]:
    return [a.field for a in spec.axes]
