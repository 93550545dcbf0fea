"""The locks agree with pyproject.toml, with each other and with what is installed.

`requirements/lock.txt` pins every dependency of the venv (runtime, dev, sweep and the
build backend) with its hashes; `requirements/image.txt` pins the container image's
(runtime and build backend) at the same versions. Both are pip-compile's output
(`make lock`). These checks fail when someone edits pyproject.toml without renewing
the locks, when the two locks drift apart, and when the running environment holds a
version other than the lock's.
"""

from __future__ import annotations

import importlib.metadata
import re
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest
from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements" / "lock.txt"
IMAGE_LOCK = ROOT / "requirements" / "image.txt"
PROJECT = "fleettrack"

_BLOCK = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)((?:[^\n]*\\\n)*[^\n]*)$", re.M)
_VIA = re.compile(r"^\s+#\s+(?:via\s+)?(.+?)\s*$")


@dataclass(frozen=True)
class Pin:
    version: str
    hashes: int
    via: frozenset[str]
    """What asked for it, as pip-compile notes it (`fleettrack (pyproject.toml)` for a
    direct requirement)."""


def read_lock(path: Path) -> dict[str, Pin]:
    text = path.read_text()
    pins: dict[str, Pin] = {}
    blocks = list(_BLOCK.finditer(text))
    for i, m in enumerate(blocks):
        end = blocks[i + 1].start() if i + 1 < len(blocks) else len(text)
        comments = text[m.end():end].splitlines()
        via = frozenset(v.group(1) for line in comments if (v := _VIA.match(line))
                        and not v.group(1).startswith(("The following", "-r", "-c")))
        pins[canonicalize_name(m.group(1))] = Pin(m.group(2), m.group(3).count("--hash=sha256:"),
                                                  via)
    return pins


def pyproject() -> dict:  # type: ignore[type-arg]
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def requirements(extras: bool) -> list[Requirement]:
    """pyproject's direct requirements that apply on this platform (markers evaluated)."""
    data = pyproject()
    raw = list(data["project"]["dependencies"]) + list(data["build-system"]["requires"])
    if extras:
        for group in data["project"]["optional-dependencies"].values():
            raw += group
    env = {**default_environment(), "extra": ""}
    reqs = [Requirement(r) for r in raw]
    return [r for r in reqs if r.marker is None or r.marker.evaluate(env)]


@pytest.fixture(scope="module")
def lock() -> dict[str, Pin]:
    return read_lock(LOCK)


@pytest.fixture(scope="module")
def image_lock() -> dict[str, Pin]:
    return read_lock(IMAGE_LOCK)


def test_every_pin_is_exact_and_hashed(lock: dict[str, Pin], image_lock: dict[str, Pin]) -> None:
    for name, pins in ((LOCK.name, lock), (IMAGE_LOCK.name, image_lock)):
        assert len(pins) > 20, f"{name}: too few pins read ({len(pins)}); is it pip-compile's?"
        unhashed = sorted(n for n, p in pins.items() if p.hashes == 0)
        assert not unhashed, f"{name}: pins without a hash: {unhashed} (run `make lock`)"
        assert PROJECT not in pins, f"{name} pins the project itself: a self-reference"
    text = LOCK.read_text() + IMAGE_LOCK.read_text()
    unpinned = [ln for ln in text.splitlines()
                if ln and not ln.startswith((" ", "#")) and "==" not in ln]
    assert not unpinned, f"lines that pin nothing: {unpinned}"


@pytest.mark.parametrize("extras", [True, False], ids=["venv lock", "image lock"])
def test_the_lock_satisfies_every_range_of_pyproject(lock: dict[str, Pin],
                                                     image_lock: dict[str, Pin],
                                                     extras: bool) -> None:
    pins = lock if extras else image_lock
    path = LOCK if extras else IMAGE_LOCK
    for req in requirements(extras):
        name = canonicalize_name(req.name)
        assert name in pins, f"{req} is in pyproject.toml but not in {path.name}: run `make lock`"
        assert req.specifier.contains(pins[name].version, prereleases=True), (
            f"{path.name} pins {name}=={pins[name].version}, outside pyproject's {req}: "
            "run `make lock`")


@pytest.mark.parametrize("extras", [True, False], ids=["venv lock", "image lock"])
def test_the_lock_holds_no_direct_requirement_that_pyproject_dropped(
        lock: dict[str, Pin], image_lock: dict[str, Pin], extras: bool) -> None:
    pins = lock if extras else image_lock
    direct = {canonicalize_name(r.name) for r in requirements(extras)}
    for name, pin in pins.items():
        asked_by_pyproject = any(v.endswith("(pyproject.toml)") for v in pin.via)
        if asked_by_pyproject:
            assert name in direct, (f"{name} is pinned as a direct requirement of "
                                    "pyproject.toml, which no longer asks for it: run `make lock`")


def test_the_image_takes_the_venvs_versions(lock: dict[str, Pin],
                                            image_lock: dict[str, Pin]) -> None:
    assert image_lock.keys() <= lock.keys(), (
        f"the image pins what the venv does not: {sorted(image_lock.keys() - lock.keys())}")
    differ = {n: (p.version, lock[n].version) for n, p in image_lock.items()
              if p.version != lock[n].version}
    assert not differ, f"image vs venv versions differ: {differ} (run `make lock`)"
    dev_only = {canonicalize_name(r.name) for r in requirements(True)} - {
        canonicalize_name(r.name) for r in requirements(False)}
    assert not dev_only & image_lock.keys(), (
        f"dev or sweep packages in the image's lock: {sorted(dev_only & image_lock.keys())}")


def test_this_environment_holds_the_locked_versions(lock: dict[str, Pin]) -> None:
    """What `make venv` installed is what the lock says (CI runs the tests in it)."""
    if Path(sys.prefix).resolve() != (ROOT / ".venv").resolve():
        pytest.skip(f"not the project's venv ({sys.prefix}); `make test` runs in .venv")
    installed = {canonicalize_name(d.metadata["Name"]): d.version
                 for d in importlib.metadata.distributions()}
    wrong = {n: (installed.get(n), p.version) for n, p in lock.items()
             if installed.get(n) != p.version}
    assert not wrong, f"installed vs locked (installed, locked): {wrong}; run `make venv`"


@pytest.mark.io
def test_no_tracked_file_is_one_the_tree_ignores() -> None:
    """Leftovers (merge .orig files, profiles, run directories) stay out of the tree."""
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    tracked_ignored = subprocess.run(
        ["git", "ls-files", "--cached", "--ignored", "--exclude-standard"], cwd=ROOT,
        capture_output=True, text=True, check=True).stdout.split()
    assert not tracked_ignored, f"tracked files that .gitignore excludes: {tracked_ignored}"
    assert (ROOT / "LICENSE").is_file(), "pyproject.toml names a license file: LICENSE"
