"""A scenario file's tables read field by field, and the error every check raises.

`Table` reads one TOML table: each value's type, range and physical limit
(`core.limits.LIMITS`) checked, each error a `ScenarioError` naming the field
(`faults[1].uav`) and what is allowed, and the fields it did not read refused.
"""

from __future__ import annotations

from typing import Any

from fleettrack.core import limits


class ScenarioError(ValueError):
    """A scenario file is wrong; the message names the field and the problem."""


class Table:
    """A TOML table with its path, handing out typed, checked values."""

    def __init__(self, data: dict[str, Any], path: str):
        if not isinstance(data, dict):
            raise ScenarioError(f"{path}: must be a table, got {type(data).__name__}")
        self.data = data
        self.path = path
        self.used: set[str] = set()

    def name_of(self, key: str) -> str:
        """The field's full name, as errors name it (`faults[1].uav`)."""
        return f"{self.path}.{key}" if self.path else key

    def raw(self, key: str) -> Any:
        """The field's value unchecked (None when absent), counted as read."""
        self.used.add(key)
        return self.data.get(key)

    def number(self, key: str, default: float, *, lo: float | None = None,
               hi: float | None = None, lo_open: bool = False, limit: str | None = None
               ) -> float:
        """A number within [lo, hi] and, with `limit`, within that row of
        `core.limits.LIMITS` (its physical range)."""
        v = self.raw(key)
        if v is None:
            return default
        if not limits.finite_number(v):
            raise ScenarioError(f"{self.name_of(key)}: must be a finite number, "
                                f"got {limits.shown(v)}")
        v = float(v)
        if lo is not None and (v < lo or (lo_open and v == lo)):
            op = ">" if lo_open else ">="
            raise ScenarioError(f"{self.name_of(key)}: must be {op} {lo}, got {v}")
        if hi is not None and v > hi:
            raise ScenarioError(f"{self.name_of(key)}: must be <= {hi}, got {v}")
        if limit is not None:
            limited(self.name_of(key), v, limit)
        return v

    def integer(self, key: str, default: int, *, lo: int | None = None,
                hi: int | None = None) -> int:
        v = self.raw(key)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, int):
            raise ScenarioError(f"{self.name_of(key)}: must be an integer, got {v!r}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise ScenarioError(f"{self.name_of(key)}: must be in {lo}..{hi}, "
                                f"got {limits.shown(v)}")
        return v

    def choice(self, key: str, default: str, allowed: tuple[str, ...]) -> str:
        v = self.raw(key)
        if v is None:
            return default
        if v not in allowed:
            raise ScenarioError(
                f"{self.name_of(key)}: {v!r} is not one of {', '.join(allowed)}"
            )
        return str(v)

    def string(self, key: str, default: str | None) -> str | None:
        v = self.raw(key)
        if v is None:
            return default
        if not isinstance(v, str):
            raise ScenarioError(f"{self.name_of(key)}: must be a string, got {v!r}")
        if "\0" in v:
            raise ScenarioError(f"{self.name_of(key)}: must not hold a NUL character")
        return v

    def boolean(self, key: str, default: bool) -> bool:
        v = self.raw(key)
        if v is None:
            return default
        if not isinstance(v, bool):
            raise ScenarioError(f"{self.name_of(key)}: must be true or false, got {v!r}")
        return v

    def pair(self, key: str, default: tuple[float, float], limit: str) -> tuple[float, float]:
        """[east, north], each within the row `limit` of `core.limits.LIMITS`."""
        v = self.raw(key)
        if v is None:
            return default
        if (
            not isinstance(v, list)
            or len(v) != 2
            or not all(limits.finite_number(e) for e in v)
        ):
            raise ScenarioError(f"{self.name_of(key)}: must be [east, north] numbers, "
                                f"got {limits.shown(v)}")
        for e in v:
            limited(self.name_of(key), float(e), limit)
        return float(v[0]), float(v[1])

    def table(self, key: str) -> Table:
        v = self.raw(key)
        return Table({} if v is None else v, self.name_of(key))

    def check_unknown(self, allowed: set[str] | None = None) -> None:
        extra = set(self.data) - (allowed if allowed is not None else self.used)
        if extra:
            known = ", ".join(sorted(allowed if allowed is not None else self.used))
            raise ScenarioError(
                f"{self.name_of(sorted(extra)[0])}: unknown field (known here: {known})"
            )


def limited(name: str, value: float, limit: str) -> float:
    try:
        return limits.check(name, value, limit)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
