"""Scenario files read: a TOML file's table (size, encoding and syntax checked), a
scenario loaded from its file, and the digest the fleet's processes compare.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from fleettrack.scenario.spec import Scenario, parse_scenario
from fleettrack.scenario.table import ScenarioError

TOML_MAX_BYTES = 1 << 20
"""A scenario or sweep file larger than this (1 MiB) is refused unread."""


def read_toml(path: Path, what: str, error: type[Exception]) -> dict[str, Any]:
    """A TOML file's table, or `error` in one line naming the file ("no such `what`",
    "not a regular file", too large, "not valid TOML: ...", nested too deep)."""
    import stat

    try:
        st = path.stat()
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except OSError as exc:
        raise error(f"{path}: cannot read it ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{path}: not a regular file (a {what} is a TOML file)")
    if st.st_size > TOML_MAX_BYTES:
        raise error(f"{path}: {st.st_size} bytes, more than the {TOML_MAX_BYTES} a {what} "
                    f"may have")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise error(f"{path}: not a TOML file this program reads: nested too deep") from None


def load_scenario(path: str | Path) -> Scenario:
    p = Path(path)
    data = read_toml(p, "scenario file", ScenarioError)
    try:
        return parse_scenario(data, name=p.stem, path=str(p))
    except ScenarioError as exc:
        raise ScenarioError(f"{p}: {exc}") from None
    except ValueError as exc:  # a core config refused a value the checks above let through
        raise ScenarioError(f"{p}: {exc}") from None


def scenario_digest(path: str | Path) -> bytes:
    """SHA-256 of a scenario file's canonical form: its table as JSON with sorted keys
    (comments, layout and key order do not count; any value does). The simulator and each
    companion compare theirs before a vehicle is armed."""
    import hashlib
    import json

    data = read_toml(Path(path), "scenario file", ScenarioError)
    canonical = json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                           default=str)
    return hashlib.sha256(canonical.encode("ascii")).digest()
