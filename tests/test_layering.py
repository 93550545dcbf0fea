"""The layers hold: read every module's imports (and private reaches) with `ast`.

- The library (`fleettrack/`) never imports the application (`tools`, `sim`, `companion`).
- Inside the library a package imports only its own layer or lower ones (`RANK`).
- The core stays pure: no clock, no socket, no event loop, no processes.
- The simulator does not depend on the scoring package (`fleettrack.evaluation`).
- No module reaches a private attribute (``obj._x``) that it does not define itself.
"""

from __future__ import annotations

import ast
import functools
import importlib.util
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest

from fleettrack.rules import RULES

ROOT = Path(__file__).resolve().parents[1]
APPLICATION = {"tools", "sim", "companion", "tests", "benchmarks"}

RANK = {
    "core": 0,
    "ports": 1, "ratelog": 1, "runtime": 1, "mavlink": 1, "faults": 1, "paths": 1,
    "tlog": 2, "router": 2, "ptybridge": 2, "fleetfile": 2,
    "scenario": 3, "sim": 3,
    "evaluation": 4, "telemetry": 4, "targets": 4, "launcher": 4, "launch_checks": 4,
    "netns": 4,
    "report": 5, "sweep": 5, "web": 5,
    "cli": 6, "__main__": 6, "__init__": 6,
}
"""fleettrack.<name> may import fleettrack.<other> only when RANK[other] <= RANK[name]."""

RULE_PARTS = {"__init__": "core", "core": "core", "wire": "mavlink", "batch": "evaluation"}
"""A fusion rule's folder (`fleettrack/rules/NAME/`) spans layers: its `core` is the
core's (pure), its `wire` the MAVLink package's, its `batch` the evaluation package's; the
registry (`fleettrack/rules/__init__.py`) and each folder's `__init__` are the core's."""

CORE_FORBIDDEN = {"asyncio", "socket", "time", "selectors", "subprocess", "threading",
                  "multiprocessing", "signal", "datetime"}
PUBLIC_UNDERSCORE = {"_replace", "_asdict", "_fields", "_make", "_exit", "_field_defaults"}
PYMAVLINK_INTERNALS = {"fleettrack/mavlink/framing.py": {
    "_header", "_payload", "_crc", "_msgbuf", "_fieldnames", "_instance_field",
    "_instance_offset"}}
"""framing builds and packs pymavlink's message objects as pymavlink itself does: the one
place that knows their attributes (a pymavlink upgrade is checked by tests/test_framing.py)."""
NUMPY_INTERNALS = {"fleettrack/runtime.py": {"_core"}}
"""`small_pages` turns numpy's huge-page advice off at run time, which only numpy's own
`_core.multiarray._set_madvise_hugepage` does (looked up, so a numpy without it still
runs; tests/test_montecarlo.py checks it takes effect)."""


def _modules(*tops: str) -> Iterator[Path]:
    for top in tops:
        for path in sorted((ROOT / top).rglob("*.py")):
            if "generated" not in path.parts:
                yield path


@functools.cache
def _source(path: Path) -> tuple[str, ast.Module]:
    """A file's text and syntax tree, read once for every test here."""
    text = path.read_text()
    return text, ast.parse(text)


def _tree(path: Path) -> ast.Module:
    return _source(path)[1]


def _imports(tree: ast.AST) -> Iterator[tuple[int, str]]:
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.lineno, node.module
            for alias in node.names:  # `from fleettrack import cli` names a module too
                yield node.lineno, f"{node.module}.{alias.name}"


def _where(path: Path, line: int) -> str:
    return f"{path.relative_to(ROOT)}:{line}"


def _unit(path: Path) -> str:
    """The layer a library file belongs to: its package, or its module's name (a rule
    folder's file: its part's layer, `RULE_PARTS`)."""
    rel = path.relative_to(ROOT / "fleettrack")
    if rel.parts[0] == "rules":
        return RULE_PARTS[rel.stem]
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imported_unit(name: str) -> str | None:
    """The layer of an imported `fleettrack.` module (None: not a library layer)."""
    parts = name.split(".")
    if parts[0] != "fleettrack" or len(parts) < 2:
        return None
    if parts[1] == "rules":
        return RULE_PARTS.get(parts[3], "core") if len(parts) > 3 else "core"
    return parts[1] if parts[1] in RANK else None


def _core_modules() -> Iterator[Path]:
    """The pure core: `fleettrack/core/` and the rules' registry, folders and cores."""
    yield from _modules("fleettrack/core")
    yield from (p for p in _modules("fleettrack/rules") if _unit(p) == "core")


def test_the_library_never_imports_the_application() -> None:
    bad = [f"{_where(p, line)} imports {name}" for p in _modules("fleettrack")
           for line, name in _imports(_tree(p))
           if name.split(".")[0] in APPLICATION]
    assert bad == []


def test_the_tools_import_each_other_by_their_installed_name() -> None:
    """tools/ is installed as `fleettrack_tools`: `import tools...` works in the checkout
    only (it broke `fleettrack replay` everywhere else), so tools import each other
    relatively."""
    bad = [f"{_where(p, line)} imports {name}" for p in _modules("tools")
           for line, name in _imports(_tree(p))
           if name.split(".")[0] == "tools"]
    assert bad == []


@pytest.mark.io
def test_every_command_builds_its_parser_outside_the_checkout(tmp_path: Path) -> None:
    """What a user's machine sees: the installed package, from any directory."""
    import subprocess
    import sys

    script = ("from fleettrack.cli import build_parser, commands\n"
              "for name in commands():\n"
              "    build_parser([name])\n"
              "print(len(commands()))\n")
    done = subprocess.run([sys.executable, "-I", "-c", script], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr[-2000:]
    assert int(done.stdout) >= 13


def test_library_layers_import_only_downwards() -> None:
    bad = []
    for p in _modules("fleettrack"):
        unit = _unit(p)
        assert unit in RANK, f"{p.relative_to(ROOT)}: give `{unit}` a rank in RANK"
        for line, name in _imports(_tree(p)):
            other = _imported_unit(name)
            if other is None:
                continue
            if RANK[other] > RANK[unit]:
                bad.append(f"{_where(p, line)}: {unit} (rank {RANK[unit]}) imports {name} "
                           f"(rank {RANK[other]})")
    assert bad == []


def test_the_core_has_no_clock_socket_or_event_loop() -> None:
    bad = []
    for p in _core_modules():
        for line, name in _imports(_tree(p)):
            top = name.split(".")[0]
            if top in CORE_FORBIDDEN:
                bad.append(f"{_where(p, line)} imports {name}")
            if top == "fleettrack" and _imported_unit(name) != "core":
                bad.append(f"{_where(p, line)} imports {name} (outside the core)")
    assert bad == []


def test_the_simulator_and_companions_do_not_depend_on_scoring() -> None:
    bad = [f"{_where(p, line)} imports {name}" for p in _modules("sim", "companion")
           for line, name in _imports(_tree(p))
           if name.startswith(("fleettrack.evaluation", "tools"))]
    assert bad == []


def _defined_private(tree: ast.AST) -> set[str]:
    """Private names a module defines: functions, classes, names, attributes it sets on
    `self` or `cls`, class-level fields."""
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            out.add(node.name)
        elif (isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store)
              and isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")):
            out.add(node.attr)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            out.add(node.id)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            out.add(node.target.id)
        elif isinstance(node, ast.alias):
            out.add(node.asname or node.name.split(".")[-1])
    return {n for n in out if n.startswith("_")}


def _private_reaches(path: Path) -> Iterator[str]:
    tree = _tree(path)
    where = str(path.relative_to(ROOT))
    own = (_defined_private(tree) | PYMAVLINK_INTERNALS.get(where, set())
           | NUMPY_INTERNALS.get(where, set()))
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute):
            continue
        name = node.attr
        if not name.startswith("_") or name.startswith("__") or name in PUBLIC_UNDERSCORE:
            continue
        if isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"):
            continue
        if name in own:  # the module's own private (a sibling class or a helper of it)
            continue
        yield f"{_where(path, node.lineno)}: {ast.unparse(node)}"


@pytest.mark.parametrize("top", ["fleettrack", "tools", "sim", "companion"])
def test_no_private_attribute_is_reached_from_outside(top: str) -> None:
    assert [hit for p in _modules(top) for hit in _private_reaches(p)] == []


def test_the_package_installs_every_library_package_and_no_tools_package() -> None:
    spec = importlib.util.spec_from_file_location("fleettrack_setup", ROOT / "setup.py")
    assert spec is not None and spec.loader is not None
    setup = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(setup)  # defines `packages`; setup() runs only in a build
    packages = set(setup.packages())
    library = {".".join(p.parent.relative_to(ROOT).parts)
               for p in (ROOT / "fleettrack").rglob("__init__.py")}
    assert library <= packages, f"setup.py does not find: {library - packages}"
    assert {f"fleettrack.rules.{name}" for name in RULES} <= packages
    # sim and companion keep their names: `python -m sim` / `python -m companion` run them.
    assert {"sim", "companion", "fleettrack_tools"} <= packages
    assert not packages & {"tools", "tests", "benchmarks"}
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "packages" not in cfg  # one list: setup.py's
    assert cfg["package-dir"] == {"fleettrack_tools": "tools"}


def _owns_framing(rel: str) -> bool:
    """The MAVLink package and the rules' wire forms (`fleettrack/rules/NAME/wire.py`)."""
    return rel.startswith("fleettrack/mavlink/") or (
        rel.startswith("fleettrack/rules/") and rel.endswith("/wire.py"))


NOT_YET_ON_FRAMING: set[str] = set()
"""Files still to move onto fleettrack.mavlink.framing (the tlog reader: under way)."""


def _wire_literals(path: Path) -> Iterator[str]:
    """Start markers (0xFD, 0xFE) and message ids compared or listed as numbers."""
    from fleettrack.mavlink import framing

    ids = {v for k, v in vars(framing).items() if k.startswith("MSG_")}
    text, tree = _source(path)
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and type(node.value) is int:
            if node.value >= 42000 and node.value in ids:
                yield f"{_where(path, node.lineno)}: {node.value}"
            elif node.value in (0xFD, 0xFE):  # written as a start marker, or a plain number?
                seg = ast.get_source_segment(text, node) or ""
                if seg.lower() in ("0xfd", "0xfe"):
                    yield f"{_where(path, node.lineno)}: {seg}"
        if isinstance(node, ast.Compare):
            numbers = [x for x in (node.left, *node.comparators)
                       if isinstance(x, ast.Constant) and type(x.value) is int]
            if not numbers:
                continue
            names = [ast.unparse(x) for x in (node.left, *node.comparators)]
            if any(n.split(".")[-1] in ("mid", "msgid", "msg_id") for n in names):
                yield f"{_where(path, node.lineno)}: {ast.unparse(node)}"


def test_no_byte_offset_or_message_id_outside_the_mavlink_package() -> None:
    hits = [hit for p in _modules("fleettrack", "tools", "sim", "companion")
            if not _owns_framing(p.relative_to(ROOT).as_posix())
            and str(p.relative_to(ROOT)) not in NOT_YET_ON_FRAMING
            for hit in _wire_literals(p)]
    assert hits == []


MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 100
SIZED = ("fleettrack", "tools", "sim", "companion")
"""The hand-written code held to the sizes (`generated/` is written by the dialect's
generator and checked against it elsewhere)."""

LONG_MODULES: set[str] = set()
"""Modules still over `MAX_MODULE_LINES`. This list may only shrink: an entry that is
no longer over the limit fails the test until it is removed."""

LONG_FUNCTIONS: set[str] = set()
"""Functions still over `MAX_FUNCTION_LINES` (file::name). May only shrink, as above."""


def _sizes() -> tuple[dict[str, int], dict[str, int]]:
    modules: dict[str, int] = {}
    functions: dict[str, int] = {}
    for path in _modules(*SIZED):
        rel = path.relative_to(ROOT).as_posix()
        text, tree = _source(path)
        modules[rel] = len(text.splitlines())
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                key = f"{rel}::{node.name}"
                span = (node.end_lineno or node.lineno) - node.lineno + 1
                functions[key] = max(span, functions.get(key, 0))
    return modules, functions


def test_no_module_over_600_lines_and_no_function_over_100() -> None:
    modules, functions = _sizes()
    long_modules = {m for m, n in modules.items() if n > MAX_MODULE_LINES}
    long_functions = {f for f, n in functions.items() if n > MAX_FUNCTION_LINES}
    assert long_modules - LONG_MODULES == set(), (
        f"over {MAX_MODULE_LINES} lines, split by job: "
        f"{sorted((m, modules[m]) for m in long_modules - LONG_MODULES)}")
    assert long_functions - LONG_FUNCTIONS == set(), (
        f"over {MAX_FUNCTION_LINES} lines, split: "
        f"{sorted((f, functions[f]) for f in long_functions - LONG_FUNCTIONS)}")
    assert LONG_MODULES - long_modules == set(), "within the limit now: remove from LONG_MODULES"
    assert LONG_FUNCTIONS - long_functions == set(), (
        "within the limit now: remove from LONG_FUNCTIONS")
