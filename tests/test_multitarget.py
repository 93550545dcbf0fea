"""GOSPA and OSPA (fleettrack.evaluation.multitarget) against two oracles.

- Stone Soup's `GOSPAMetric` and `OSPAMetric` (the reference the issue names), on seeded
  random sets of varying and unequal sizes, empty sets included, to 1e-9: GOSPA's total
  and each of its parts, OSPA's distance.
- A brute force straight from the definitions (every partial assignment, every
  permutation) on tiny sets: it shares no code with the module, not even the cut-off
  trick that lets one rectangular assignment stand for GOSPA's partial ones.

Stone Soup's OSPA solves its assignment on the cut distances d_c rather than on d_c^p,
the quantity OSPA minimises; the two optima coincide for p = 1 and usually, not always,
for p > 1. So OSPA equals Stone Soup's exactly for p = 1, and for p > 1 it equals the
brute force, is never above Stone Soup's, and equals it wherever Stone Soup's assignment
is an optimal one.
"""

from __future__ import annotations

import datetime
import itertools
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from stonesoup.metricgenerator.ospametric import GOSPAMetric, OSPAMetric
from stonesoup.types.array import StateVector
from stonesoup.types.state import State

from fleettrack.evaluation.multitarget import gospa, gospa_series, ospa

ROOT = Path(__file__).resolve().parents[1]
T0 = datetime.datetime(2026, 1, 1)
TOL = 1e-9


def _states(points: np.ndarray) -> list[State]:
    return [State(StateVector(list(row)), timestamp=T0) for row in points]


def _random_sets(seed: int, count: int, max_size: int = 9, box_m: float = 40.0,
                 dim: int = 2) -> list[tuple[np.ndarray, np.ndarray]]:
    """Pairs (truths, estimates) of sizes 0..max_size each, in a box a few c wide, so
    that some pairs fall beyond c and some within."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        m, n = rng.integers(0, max_size + 1, size=2)
        X = rng.uniform(0.0, box_m, size=(m, dim))
        # Estimates: some near a truth (a tracker's), the rest anywhere (clutter).
        near = min(int(rng.integers(0, n + 1)), m)
        Y = np.concatenate([X[:near] + rng.normal(0.0, 3.0, size=(near, dim)),
                            rng.uniform(0.0, box_m, size=(n - near, dim))])
        out.append((X, rng.permutation(Y)))
    return out


# ---- brute force, from the definitions -----------------------------------------------------


def _dist(x: np.ndarray, y: np.ndarray) -> float:
    return math.sqrt(sum((a - b) ** 2 for a, b in zip(x, y, strict=True)))


def _gospa_brute(X: np.ndarray, Y: np.ndarray, c: float, p: float) -> tuple[float, ...]:
    """min over every partial assignment gamma of sum_gamma d^p + c^p/2 (m + n - 2|gamma|),
    with the parts of the minimiser: (total^(1/p), localisation, missed, false)."""
    m, n = len(X), len(Y)
    best: tuple[float, ...] = (math.inf,)
    for k in range(min(m, n) + 1):
        for rows in itertools.combinations(range(m), k):
            for cols in itertools.permutations(range(n), k):
                loc = sum(_dist(X[i], Y[j]) ** p for i, j in zip(rows, cols, strict=True))
                missed, false = c**p / 2 * (m - k), c**p / 2 * (n - k)
                total = loc + missed + false
                if total < best[0]:
                    best = (total, loc, missed, false)
    return (best[0] ** (1 / p), *best[1:])


def _ospa_brute(X: np.ndarray, Y: np.ndarray, c: float, p: float) -> float:
    if len(X) > len(Y):
        X, Y = Y, X
    m, n = len(X), len(Y)
    if n == 0:
        return 0.0
    best = min(sum(min(_dist(X[i], Y[j]), c) ** p for i, j in enumerate(perm))
               for perm in itertools.permutations(range(n), m))
    return ((best + c**p * (n - m)) / n) ** (1 / p)


# ---- against Stone Soup --------------------------------------------------------------------


@pytest.mark.parametrize("c, p", [(10.0, 2.0), (10.0, 1.0), (5.0, 3.0), (25.0, 2.0)])
def test_gospa_equals_stone_soups_total_and_parts(c: float, p: float) -> None:
    reference = GOSPAMetric(c=c, p=p)
    checked = 0
    for X, Y in _random_sets(seed=28, count=150):
        ours = gospa(X, Y, c=c, p=p)
        if len(X) == 0 and len(Y) == 0:  # Stone Soup needs a state for the timestamp
            assert ours.distance == 0.0
            continue
        theirs = reference.compute_gospa_metric(_states(Y), _states(X))[0].value
        for part in ("distance", "localisation", "missed", "false"):
            assert getattr(ours, part) == pytest.approx(float(theirs[part]), rel=TOL, abs=TOL), (
                f"{part}: m={len(X)} n={len(Y)}")
        checked += 1
    assert checked > 140


def test_the_random_sets_cover_the_cases_that_matter() -> None:
    """Empty on either side, unequal sizes both ways, pairs beyond c and pairs within."""
    sets = _random_sets(seed=28, count=150)
    sizes = {(len(X) == 0, len(Y) == 0, np.sign(len(X) - len(Y))) for X, Y in sets}
    assert {(True, False, -1), (False, True, 1), (False, False, -1), (False, False, 1),
            (False, False, 0)} <= sizes
    parts = [gospa(X, Y, c=10.0) for X, Y in sets]
    assert sum(g.localisation > 0 and g.missed > 0 and g.false > 0 for g in parts) > 20


def test_ospa_equals_stone_soups_for_p_1() -> None:
    reference = OSPAMetric(c=10.0, p=1.0)
    for X, Y in _random_sets(seed=8, count=150):
        if len(X) == 0 and len(Y) == 0:
            assert ospa(X, Y, c=10.0, p=1.0) == 0.0
            continue
        theirs = float(reference.compute_OSPA_distance(_states(Y), _states(X)).value)
        assert ospa(X, Y, c=10.0, p=1.0) == pytest.approx(theirs, rel=TOL, abs=TOL)


@pytest.mark.parametrize("p", [2.0, 3.0])
def test_ospa_against_stone_soup_for_p_above_1(p: float) -> None:
    """Equal wherever Stone Soup's assignment (optimal for sum d_c) is optimal for
    sum d_c^p too, which is most sets; never above it anywhere."""
    c = 10.0
    reference = OSPAMetric(c=c, p=p)
    equal = 0
    sets = [(X, Y) for X, Y in _random_sets(seed=9, count=150) if len(X) + len(Y) > 0]
    for X, Y in sets:
        ours = ospa(X, Y, c=c, p=p)
        theirs = float(reference.compute_OSPA_distance(_states(Y), _states(X)).value)
        assert ours <= theirs + TOL
        equal += ours == pytest.approx(theirs, rel=TOL, abs=TOL)
    assert equal >= 0.9 * len(sets)


# ---- against the definitions ---------------------------------------------------------------


@pytest.mark.parametrize("c, p", [(10.0, 2.0), (10.0, 1.0), (4.0, 3.0)])
def test_gospa_equals_the_brute_force_on_tiny_sets(c: float, p: float) -> None:
    for X, Y in _random_sets(seed=41, count=120, max_size=4, box_m=20.0):
        g = gospa(X, Y, c=c, p=p)
        want = _gospa_brute(X, Y, c, p)
        got = (g.distance, g.localisation, g.missed, g.false)
        assert got == pytest.approx(want, rel=1e-12, abs=1e-12), f"m={len(X)} n={len(Y)}"


@pytest.mark.parametrize("c, p", [(10.0, 2.0), (10.0, 1.0), (4.0, 3.0)])
def test_ospa_equals_the_brute_force_on_tiny_sets(c: float, p: float) -> None:
    for X, Y in _random_sets(seed=42, count=120, max_size=4, box_m=20.0):
        assert ospa(X, Y, c=c, p=p) == pytest.approx(_ospa_brute(X, Y, c, p), rel=1e-12,
                                                     abs=1e-12)


def test_stone_soups_ospa_is_above_the_optimum_on_a_set_made_for_it() -> None:
    """Why p > 1 is not held to Stone Soup exactly. Truths X1 = (0, 0), X2 = (-3, h),
    estimates Y1 = (0, 0), Y2 = (3, h), h = sqrt(0.61): in order the distances are 0 and
    6 (sum 6, squares 36), crossed 3.1 and 3.1 (sum 6.2, squares 19.22). Stone Soup
    minimises the sum and takes the first; OSPA minimises the squares (c = 10, p = 2):
    sqrt(19.22 / 2) = 3.1, where Stone Soup reports sqrt(36 / 2)."""
    h = math.sqrt(0.61)
    X = np.array([[0.0, 0.0], [-3.0, h]])
    Y = np.array([[0.0, 0.0], [3.0, h]])
    assert ospa(X, Y, c=10.0, p=2.0) == pytest.approx(3.1, rel=1e-12)
    assert _ospa_brute(X, Y, 10.0, 2.0) == pytest.approx(3.1, rel=1e-12)
    theirs = OSPAMetric(c=10.0, p=2.0).compute_OSPA_distance(_states(Y), _states(X)).value
    assert float(theirs) == pytest.approx(math.sqrt(18.0), rel=1e-12)
    # GOSPA's assignment in Stone Soup is on d_c^p: it agrees with ours here.
    theirs_g = GOSPAMetric(c=10.0, p=2.0).compute_gospa_metric(_states(Y), _states(X))[0].value
    assert gospa(X, Y, c=10.0).distance == pytest.approx(float(theirs_g["distance"]), rel=TOL)
    assert gospa(X, Y, c=10.0).localisation == pytest.approx(19.22, rel=1e-12)


# ---- properties ----------------------------------------------------------------------------


def test_the_parts_add_up_and_the_counts_match() -> None:
    c, p = 10.0, 2.0
    for X, Y in _random_sets(seed=3, count=100):
        g = gospa(X, Y, c=c, p=p)
        assert g.distance**p == pytest.approx(g.localisation + g.missed + g.false, rel=1e-12,
                                              abs=1e-12)
        assert g.missed == c**p / 2 * g.n_missed and g.false == c**p / 2 * g.n_false
        assert g.n_assigned + g.n_missed == len(X) and g.n_assigned + g.n_false == len(Y)
        if g.n_assigned:
            d = np.linalg.norm(X[g.truth_index] - Y[g.estimate_index], axis=1)
            assert np.all(d < c)
            assert g.localisation == pytest.approx(float(np.sum(d**p)), rel=1e-12)
        assert len(set(g.truth_index)) == len(g.truth_index)
        assert len(set(g.estimate_index)) == len(g.estimate_index)


def test_swapping_the_sets_swaps_missed_and_false_and_keeps_ospa() -> None:
    for X, Y in _random_sets(seed=4, count=80):
        a, b = gospa(X, Y, c=10.0), gospa(Y, X, c=10.0)
        assert a.distance == pytest.approx(b.distance, rel=1e-12, abs=1e-12)
        assert (a.missed, a.false) == (b.false, b.missed)
        assert ospa(X, Y, c=10.0) == pytest.approx(ospa(Y, X, c=10.0), rel=1e-12, abs=1e-12)


def test_the_order_of_the_rows_does_not_matter() -> None:
    rng = np.random.default_rng(5)
    for X, Y in _random_sets(seed=5, count=60):
        a = gospa(X, Y, c=10.0)
        b = gospa(rng.permutation(X), rng.permutation(Y), c=10.0)
        assert (a.distance, a.localisation, a.missed, a.false) == pytest.approx(
            (b.distance, b.localisation, b.missed, b.false), rel=1e-12, abs=1e-12)


def test_known_values() -> None:
    """By hand: one truth at the origin, c = 10, p = 2."""
    origin = np.zeros((1, 2))
    assert gospa(origin, origin, c=10.0).distance == 0.0
    g = gospa(origin, [[3.0, 4.0]], c=10.0)  # 5 m away: localisation 25
    assert (g.distance, g.localisation, g.missed, g.false) == (5.0, 25.0, 0.0, 0.0)
    g = gospa(origin, [[30.0, 40.0]], c=10.0)  # beyond c: one missed, one false, 50 each
    assert (g.distance, g.localisation, g.missed, g.false) == (10.0, 0.0, 50.0, 50.0)
    assert (g.n_missed, g.n_false, g.n_assigned) == (1, 1, 0)
    g = gospa(np.zeros((0, 2)), np.ones((3, 2)), c=10.0)  # three false: 150
    assert (g.distance, g.missed, g.false) == (math.sqrt(150.0), 0.0, 150.0)
    g = gospa([], [], c=10.0)
    assert (g.distance, g.localisation, g.missed, g.false, g.n_assigned) == (0.0, 0.0, 0.0,
                                                                              0.0, 0)
    assert ospa(origin, [[3.0, 4.0]], c=10.0) == 5.0
    assert ospa(origin, np.zeros((0, 2)), c=10.0) == 10.0
    assert ospa([], [], c=10.0) == 0.0
    # m = 1, n = 2, one exact: (1/2 (0 + 10^2))^(1/2)
    assert ospa(origin, [[0.0, 0.0], [1.0, 1.0]], c=10.0) == pytest.approx(math.sqrt(50.0))


def test_the_series_is_the_steps_one_by_one() -> None:
    sets = _random_sets(seed=6, count=40)
    series = gospa_series([X for X, _ in sets], [Y for _, Y in sets], c=10.0)
    for t, (X, Y) in enumerate(sets):
        g = gospa(X, Y, c=10.0)
        assert (series.distance[t], series.localisation[t], series.missed[t], series.false[t],
                series.n_missed[t], series.n_false[t]) == (g.distance, g.localisation,
                                                           g.missed, g.false, g.n_missed,
                                                           g.n_false)
    want = math.sqrt(sum(gospa(X, Y, c=10.0).distance ** 2 for X, Y in sets) / len(sets))
    assert series.rms() == pytest.approx(want, rel=1e-12)
    assert gospa_series([], [], c=10.0).rms() == 0.0
    with pytest.raises(ValueError, match="steps differ"):
        gospa_series([np.zeros((1, 2))], [], c=10.0)


@pytest.mark.parametrize("call", [
    lambda: gospa(np.zeros((2, 2)), np.zeros((2, 3)), c=10.0),
    lambda: gospa(np.zeros(3), np.zeros((2, 3)), c=10.0),
    lambda: gospa(np.zeros((2, 2)), np.zeros((2, 2)), c=0.0),
    lambda: gospa(np.zeros((2, 2)), np.zeros((2, 2)), c=10.0, p=0.5),
    lambda: gospa(np.zeros((2, 2)), np.zeros((2, 2)), c=10.0, p=math.inf),
    lambda: gospa(np.full((1, 2), np.nan), np.zeros((2, 2)), c=10.0),
    lambda: ospa(np.zeros((2, 2)), np.zeros((2, 3)), c=10.0),
    lambda: ospa(np.zeros((2, 2)), np.zeros((2, 2)), c=-1.0),
], ids=["dimensions differ", "not 2-d", "c 0", "p below 1", "p inf", "nan", "ospa dims",
        "ospa c<0"])
def test_bad_input_is_refused(call) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError):
        call()


@pytest.mark.io
def test_the_benchmark_runs_and_its_equality_check_holds() -> None:
    """benchmarks/bench_gospa.py asserts ours equal to Stone Soup's on its own sets before
    it times them; a few sets keep it from rotting."""
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_gospa.py"),
                           "--k", "3", "--sets", "5", "--repeat", "1"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "GOSPA ours" in done.stdout
