"""The fast tier stays the pure and in-process tests: its guard sees a process or a socket.

`make test-fast` deselects `fleet`, `slow`, `io` and `heavy`; tests/conftest.py counts
every process and socket this process makes and fails an unmarked test that made one.
These tests hold the guard itself to that, and the Makefile and pytest config to the tier.
"""

from __future__ import annotations

import multiprocessing.process
import re
import socket
import subprocess
import tomllib
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _conftest(request: pytest.FixtureRequest) -> Any:
    """The conftest module pytest loaded (not a second import of the file)."""
    plugins = request.config.pluginmanager.get_plugins()
    return next(p for p in plugins if isinstance(p, ModuleType) and hasattr(p, "_io_opened"))


def _guarded(request: pytest.FixtureRequest, item: Any) -> Iterator[None]:
    """The guard's wrapper (a generator: before the yield, the set-up or call, after)."""
    guard: Iterator[None] = _conftest(request)._fleet_guard(item)
    return guard


class _Item:
    """A test item carrying the given markers only."""

    def __init__(self, *markers: str) -> None:
        self.nodeid = "tests/test_x.py::test_x"
        self.markers = markers

    def get_closest_marker(self, name: str) -> object | None:
        return name if name in self.markers else None


def _open_and_forget(request: pytest.FixtureRequest, item: _Item) -> None:
    """Open a socket inside the guard of `item`, then take it off the counter, so that
    this test's own guard does not see it."""
    counted = _conftest(request)._io_opened
    before = len(counted)
    guard = _guarded(request, item)
    next(guard)
    try:
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM).close()
        with pytest.raises(StopIteration):
            next(guard)
    finally:
        del counted[before:]


def test_an_unmarked_test_that_opens_a_socket_is_failed(request: pytest.FixtureRequest
                                                        ) -> None:
    with pytest.raises(pytest.fail.Exception, match=r"opens a socket but is not marked "
                                                    r"@pytest\.mark\.io"):
        _open_and_forget(request, _Item())


@pytest.mark.parametrize("marker", ["io", "fleet"])
def test_a_marked_test_may_open_one(request: pytest.FixtureRequest, marker: str) -> None:
    _open_and_forget(request, _Item(marker))


def test_a_slow_test_that_opens_a_socket_is_failed_too(request: pytest.FixtureRequest
                                                       ) -> None:
    """`make test` runs the slow tests that are neither `io` nor `fleet` on workers."""
    with pytest.raises(pytest.fail.Exception, match=r"@pytest\.mark\.io"):
        _open_and_forget(request, _Item("slow"))


def test_processes_and_sockets_are_counted(request: pytest.FixtureRequest) -> None:
    """Every way a test starts a process or opens a socket goes through a counted call."""
    names = {"__init__": (subprocess.Popen, socket.socket),
             "start": (multiprocessing.process.BaseProcess,)}
    for method, classes in names.items():
        for cls in classes:
            assert getattr(cls, method).__qualname__.endswith("counted"), cls


def test_make_test_fast_deselects_every_tier_marker() -> None:
    make = (ROOT / "Makefile").read_text()
    fast = re.search(r"^test-fast:.*\n\t(.*)$", make, re.M)
    assert fast is not None
    assert '-m "not fleet and not slow and not io and not heavy"' in fast.group(1)
    # make test: the in-process tiers on workers, then every other test: nothing left out
    test = re.search(r"^test:.*\n\t(.*)\\\n\t(.*)$", make, re.M)
    assert test is not None, "make test: two pytest passes"
    first, second = (re.search(r' -m "([^"]*)"', line) for line in test.groups())
    assert first is not None and second is not None
    tiers = re.search(r"^IN_PROCESS := (.*)$", make, re.M)
    assert tiers is not None and tiers.group(1) == "not fleet and not io"
    assert (first.group(1), second.group(1)) == ("$(IN_PROCESS)", "not ($(IN_PROCESS))")
    assert " -n " in test.group(1) and " -n " not in test.group(2), "the second pass: serial"
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]
    declared = {m.split(":")[0] for m in cfg["ini_options"]["markers"]}
    assert {"fleet", "slow", "io", "heavy"} <= declared
