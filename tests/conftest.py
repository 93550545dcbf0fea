"""Shared helpers for the core and evaluation tests: scenarios, a hand-driven follower scene."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fleettrack.core.follower import Follower, FollowerConfig, FusionConfig
from fleettrack.core.models import ConstantVelocity
from fleettrack.core.types import Estimate, Observation, Verdict
from fleettrack.scenario import Scenario

REPO = Path(__file__).resolve().parents[1]
SCENARIO_DIR = REPO / "scenarios"
SHIPPED_SCENARIOS = sorted(SCENARIO_DIR.glob("*.toml"))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


def shortened(scenario: Scenario, duration_s: float) -> Scenario:
    """The scenario cut to `duration_s`; faults starting in its last third start at half-time."""
    half = duration_s / 2.0
    faults = tuple(
        dataclasses.replace(f, start_s=half) if f.start_s > 2.0 * duration_s / 3.0 else f
        for f in scenario.faults
    )
    return dataclasses.replace(scenario, duration_s=duration_s,
                               score_from_s=min(scenario.score_from_s, half), faults=faults)


@dataclass
class Scene:
    """N followers on a ring driven by hand: the test decides observations and link cuts.

    Each step: every follower begins the step with its observation, each fusion
    stage's messages go to the ring neighbours unless the directed link
    (src, dst) is cut, then the finals go round the same way.
    """

    followers: list[Follower]
    verdicts: list[Verdict] = field(default_factory=list)
    finals: list[list[Estimate]] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.followers)

    def step(self, t_s: float, observations: dict[int, Observation | None],
             cut: Iterable[tuple[int, int]] = ()) -> list[Verdict]:
        cut = set(cut)
        new: list[Verdict] = []
        messages: list[Estimate] = []
        for f in self.followers:
            start = f.begin_step(t_s, observations.get(f.config.uav))
            new.extend(start.verdicts)
            messages.append(start.message)

        def deliver(msgs: list[Estimate]) -> None:
            for f in self.followers:
                for j in f.config.neighbours:
                    if (j, f.config.uav) not in cut:
                        f.receive(msgs[j - 1])

        for _ in range(self.followers[0].config.fusion.rounds):
            deliver(messages)
            messages = [f.advance() for f in self.followers]
        deliver(messages)
        self.finals.append(messages)
        self.verdicts.extend(new)
        return new


def make_scene(n: int = 3, rule: str = "icf", iterations: int = 3, q_a: float = 0.01,
               dt_s: float = 0.1, x0: np.ndarray | None = None,
               P0: np.ndarray | None = None) -> Scene:
    model = ConstantVelocity(q_a)
    x0 = np.array([0.0, 0.0, 8.0, 6.0]) if x0 is None else x0
    P0 = np.diag([100.0, 100.0, 9.0, 9.0]) if P0 is None else P0
    fusion = FusionConfig(rule=rule, iterations=iterations)  # type: ignore[arg-type]
    followers = [
        Follower(FollowerConfig(uav=i, n=n, model=model, dt_s=dt_s, fusion=fusion), x0, P0, 0.0)
        for i in range(1, n + 1)
    ]
    return Scene(followers)


def cv_truth(t_s: float) -> np.ndarray:
    """The scenes' target: constant velocity (8, 6) m/s from the origin."""
    return np.array([8.0 * t_s, 6.0 * t_s])


def observe(rng: np.random.Generator, t_s: float, sigma_m: float = 3.0,
            offset_m: tuple[float, float] = (0.0, 0.0),
            truth: Callable[[float], np.ndarray] = cv_truth) -> Observation:
    z = truth(t_s) + np.asarray(offset_m) + sigma_m * rng.standard_normal(2)
    return Observation(t_s, (float(z[0]), float(z[1])), (sigma_m**2, sigma_m**2))


def filterpy_filter(sc: Any) -> tuple[Any, np.ndarray]:
    """A plain filterpy Kalman filter at the scenario's prior with its motion model, and
    the model's input vector: the reference the engine's filters are held to."""
    from filterpy.kalman import KalmanFilter

    from fleettrack.core import models

    model = sc.model()
    x0, P0 = sc.prior()
    kf = KalmanFilter(dim_x=x0.size, dim_z=2)
    kf.x, kf.P = x0.copy(), P0.copy()
    kf.H = models.position_H(model.order)
    kf.F, kf.Q = models.F(model, sc.dt_s), models.Q(model, sc.dt_s)
    kf.B = np.eye(x0.size)
    return kf, models.u(model, sc.dt_s)


def inner_loop(values: Iterable[Any], fast: set[str], key: Callable[[Any], str] = str) -> list[Any]:
    """Parameters for a parametrized test: those named in `fast` run in `make test-fast`,
    the others are marked `slow` (the whole set still runs in `make test`)."""
    return [pytest.param(v, id=key(v), marks=() if key(v) in fast else pytest.mark.slow)
            for v in values]


@pytest.fixture
def netns() -> Iterator[Any]:
    """A network-namespace harness of three companions (tests/netns_fixture.py), removed
    after the test; the test is skipped, with the reason, where none can be made."""
    from fleettrack.netns import unavailable
    from tests.netns_fixture import make_netns

    why = unavailable()
    if why is not None:
        pytest.skip(f"no network namespaces here: {why}")
    with make_netns(3) as net:
        yield net


# --------------------------------------------------------------------------- the `fleet` marker
# Every test that flies a real fleet carries `@pytest.mark.fleet`; every other test that
# starts a process, opens a socket or runs an event loop (which opens one) carries
# `@pytest.mark.io` (or its module's `pytestmark`); one that stays in the process but
# takes seconds carries `@pytest.mark.heavy`. `make test-fast` runs none of them (`-m
# "not fleet and not slow and not io and not heavy"`): the pure and in-process tier.
# The guard below fails a test without `fleet` or `io` (`slow` is no excuse: `make test`
# runs the slow in-process tests on workers) during whose set-up or call this process
# started a fleet, a process or a socket, so nothing of that kind slips into the tier.

_fleets_started = 0
_io_opened: list[str] = []


def _count_io(cls: type, method: str, what: str) -> None:
    original = getattr(cls, method)

    def counted(self: object, *args: object, **kwargs: object) -> object:
        _io_opened.append(what)
        return original(self, *args, **kwargs)

    setattr(cls, method, counted)


@pytest.hookimpl(tryfirst=True)
def pytest_configure(config: pytest.Config) -> None:
    import multiprocessing.process
    import socket
    import subprocess

    from fleettrack.launcher import Fleet

    start = Fleet.start

    def counted_start(self: Fleet, *args: object, **kwargs: object) -> object:
        global _fleets_started
        _fleets_started += 1
        return start(self, *args, **kwargs)

    Fleet.start = counted_start  # type: ignore[method-assign]
    _count_io(subprocess.Popen, "__init__", "a process")
    _count_io(socket.socket, "__init__", "a socket")
    _count_io(multiprocessing.process.BaseProcess, "start", "a process")


@pytest.hookimpl(wrapper=True)
def _fleet_guard(item: pytest.Item) -> Iterator[None]:
    """Around a test's set-up and call: did it start a fleet, a process or a socket
    without the marker that keeps it out of the fast tier and off make test's workers?"""
    before, opened_before = _fleets_started, len(_io_opened)
    try:
        return (yield)
    finally:
        marked = {m for m in ("fleet", "io") if item.get_closest_marker(m)}
        opened = sorted(set(_io_opened[opened_before:]))
        if _fleets_started > before and "fleet" not in marked:
            pytest.fail(f"{item.nodeid} flies a fleet but is not marked @pytest.mark.fleet",
                        pytrace=False)
        if opened and not marked:
            pytest.fail(f"{item.nodeid} opens {' and '.join(opened)} but is not marked "
                        "@pytest.mark.io (the fast tier opens none)", pytrace=False)


pytest_runtest_setup = pytest_runtest_call = _fleet_guard
