"""A metric against one axis, one line per value of another, from the sweep table."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fleettrack.sweep.spec import SweepError


def parse_where(items: Sequence[str]) -> list[tuple[str, Any]]:
    """["fleet.uavs=8", "fusion.rule=icf"] -> [(field, value)]; values read as JSON, else text."""
    out = []
    for item in items:
        name, sep, raw = item.partition("=")
        if not sep or not name:
            raise SweepError(f"--where {item!r}: write FIELD=VALUE, e.g. fleet.uavs=8")
        try:
            value = json.loads(raw)
        except ValueError:
            value = raw
        out.append((name, value))
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, int | float) and isinstance(b, int | float) and not isinstance(a, bool):
        return float(a) == float(b)
    return bool(a == b)


def lines(rows: Sequence[dict[str, Any]], x: str, y: str, hue: str | None = None,
          where: Sequence[tuple[str, Any]] = ()) -> dict[Any, list[tuple[Any, Any]]]:
    """{hue value: [(x, y)] sorted by x}; every other column that varies must be fixed."""
    if not rows:
        raise SweepError("the table has no rows")
    known = list(rows[0])
    for name in [x, y, *([hue] if hue else []), *(w[0] for w in where)]:
        if name not in rows[0]:
            raise SweepError(f"{name}: no such column (columns: {', '.join(known)})")
    sel = [r for r in rows if all(_same(r[f], v) for f, v in where)]
    if not sel:
        raise SweepError("no row matches " + ", ".join(f"{f}={v!r}" for f, v in where))
    axes = _axis_columns(rows)
    free = [a for a in axes if a not in (x, hue) and a not in {w[0] for w in where}
            and len({json.dumps(r[a]) for r in sel}) > 1]
    if free:
        choices = sorted({json.dumps(r[free[0]]) for r in sel})
        raise SweepError(f"axis {free[0]} takes several values here ({', '.join(choices)}): "
                         f"pick one with --where {free[0]}=VALUE, or plot it as --hue")
    out: dict[Any, list[tuple[Any, Any]]] = {}
    for r in sel:
        out.setdefault(r[hue] if hue else None, []).append((r[x], r[y]))
    for pts in out.values():
        pts.sort(key=lambda p: (p[0] is None, p[0]))
    return dict(sorted(out.items(), key=lambda kv: (kv[0] is None, str(kv[0]))))


def _axis_columns(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The columns between `cell` and `runs`: the sweep's axes."""
    names = list(rows[0])
    return names[names.index("cell") + 1:names.index("runs")]


def draw(series: dict[Any, list[tuple[Any, Any]]], x: str, y: str, hue: str | None,
         path: Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    numeric = all(isinstance(p[0], int | float) for pts in series.values() for p in pts)
    cats: list[Any] = sorted({p[0] for pts in series.values() for p in pts}, key=str)
    for value, pts in series.items():
        xs = [p[0] if numeric else cats.index(p[0]) for p in pts]
        ys = [float("nan") if p[1] is None else p[1] for p in pts]
        ax.plot(xs, ys, marker="o", label=f"{hue} = {value}" if hue else None)
    if not numeric:
        ax.set_xticks(range(len(cats)), [str(c) for c in cats])
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    if title:
        ax.set_title(title)
    if hue:
        ax.legend()
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
