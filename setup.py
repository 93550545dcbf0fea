"""The package list, found: every package under fleettrack/ (a new rule's folder too),
companion and sim (run by name: `python -m companion`, `python -m sim`), and tools/
under a name of its own (`fleettrack_tools`, pyproject's package-dir): no `tools` in
site-packages. Everything else about the build is in pyproject.toml."""

from pathlib import Path

ROOT = Path(__file__).resolve().parent


def packages() -> list[str]:
    """What the wheel installs: each folder with an `__init__.py` under the three
    (tests/test_layering.py holds it to the tree)."""
    found = {".".join(p.parent.relative_to(ROOT).parts)
             for top in ("fleettrack", "companion", "sim")
             for p in (ROOT / top).rglob("__init__.py")}
    return [*sorted(found), "fleettrack_tools"]


if __name__ == "__main__":  # as setuptools' build backend runs it
    from setuptools import setup

    setup(packages=packages())
