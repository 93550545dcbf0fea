"""The multi-target world of a `[targets]` scenario: paths, detections, clutter. Seeded.

`truth(scenario)` draws the K targets' paths once from the scenario's `run.seed` (the
runs of a Monte Carlo share them, as a manoeuvre path is shared): states (steps, K, 4)
in the CV layout [x, y, vx, vy] and a presence mask (steps, K). `generate(scenario,
runs, seed)` then draws, per run from its own generator (run r is the same alone or
among 200), every follower's scans: each present target within the follower's field of
view detected with probability p_D (the follower's), with noise `sensor.sigma_m` per axis, and a
Poisson number (rate lambda) of clutter detections uniform over what the follower sees
(a disk of `fov_radius_m` around it, or the whole region). A scan's rows are sorted by
east: nothing in them says which target, or clutter, made a detection.

The followers hold their formation slots (`fleet.radius_m`) around the region's centre:
a fixed sensor layout, which only a field of view smaller than the region makes matter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fleettrack.core import models
from fleettrack.core.multitarget.types import Scan
from fleettrack.core.topology import formation_layout
from fleettrack.core.types import FloatArray
from fleettrack.scenario import Scenario
from fleettrack.scenario.multitarget import MEETING_VAR, TargetsSpec

BoolArray = NDArray[np.bool_]
TRUTH_STREAM = 0x7A59E7
"""The spawn key of the paths' draws, apart from every run's."""


@dataclass(frozen=True, eq=False)
class Truth:
    """The targets' states (steps, K, 4) at t_k = k dt, k = 1..steps, and presence
    (steps, K); a target's id is its column."""

    t_s: FloatArray
    x: FloatArray
    present: BoolArray

    def at(self, k: int) -> tuple[NDArray[np.int64], FloatArray]:
        """The ids and (n, 2) positions of the targets present at step index k."""
        ids = np.flatnonzero(self.present[k])
        return ids, self.x[k, ids, :2]


def _spec(scenario: Scenario) -> TargetsSpec:
    if scenario.targets is None:
        raise ValueError(f"{scenario.name}: no [targets] section (a multi-target scenario "
                         "names its targets there)")
    return scenario.targets


def truth(scenario: Scenario) -> Truth:
    """The K paths of the scenario's layout, drawn from its `run.seed`."""
    spec = _spec(scenario)
    K, dt = scenario.steps, scenario.dt_s
    t = dt * np.arange(1, K + 1, dtype=np.float64)
    rng = np.random.default_rng(np.random.SeedSequence([scenario.seed, TRUTH_STREAM]))
    F = models.F(spec.model(), dt)
    LQ = np.linalg.cholesky(models.Q(spec.model(), dt) + 1e-300 * np.eye(4)) \
        if spec.q_a > 0 else np.zeros((4, 4))
    n = spec.count
    x = np.zeros((K, n, 4))
    present = np.ones((K, n), dtype=bool)
    mid = (K - 1) // 2  # the middle step's index (Williams: step 41 of 81)
    cx, cy = spec.centre_m
    if spec.layout == "converging":
        x_mid = np.array([cx, cy, 0.0, 0.0]) + math.sqrt(MEETING_VAR) * rng.standard_normal(
            (n, 4))
        F_inv = np.linalg.inv(F)
        x[mid] = x_mid
        fwd, back = x_mid.copy(), x_mid.copy()
        for s in range(1, K - mid):
            fwd = fwd @ F.T + rng.standard_normal((n, 4)) @ LQ.T
            x[mid + s] = fwd
        for s in range(1, mid + 1):
            back = (back + rng.standard_normal((n, 4)) @ LQ.T) @ F_inv.T
            x[mid - s] = back
        present[mid:, :spec.dying] = False
    elif spec.layout == "crossing":
        heading = math.pi * np.arange(n) / n
        v = spec.speed_mps * np.stack([np.sin(heading), np.cos(heading)], axis=1)
        dt_mid = (np.arange(K) - mid)[:, None, None] * dt
        x[:, :, :2] = np.array([cx, cy]) + dt_mid * v[None]
        x[:, :, 2:] = v[None]
    elif spec.layout == "spread":
        W, H = spec.area_m
        start = np.zeros((n, 4))
        start[:, 0] = W * (0.1 + 0.8 * rng.random(n))
        start[:, 1] = H * (0.1 + 0.8 * rng.random(n))
        heading = 2.0 * math.pi * rng.random(n)
        start[:, 2] = spec.speed_mps * np.sin(heading)
        start[:, 3] = spec.speed_mps * np.cos(heading)
        cur = start
        for k in range(K):
            cur = cur @ F.T + rng.standard_normal((n, 4)) @ LQ.T
            x[k] = cur
    else:  # "list"
        for j, tp in enumerate(spec.targets):
            if tp.manoeuvre is not None:
                x[:, j] = tp.manoeuvre.truth(tp.position_m, dt, K, 2)
                continue
            cur = np.array([*tp.position_m, *tp.velocity_mps])
            for k in range(K):
                cur = F @ cur + LQ @ rng.standard_normal(4)
                x[k, j] = cur
    if spec.birth_s is not None:
        present &= t[:, None] >= np.array(spec.birth_s)[None] - 1e-9
    if spec.death_s is not None:
        present &= t[:, None] < np.array(spec.death_s)[None] - 1e-9
    return Truth(t, x, present)


def followers_m(scenario: Scenario) -> FloatArray:
    """(N, 2) where the followers sense from: their formation slots around the centre."""
    cx, cy = _spec(scenario).centre_m
    return formation_layout(scenario.n_uavs, scenario.radius_m) + np.array([cx, cy])


def region_area_m2(spec: TargetsSpec) -> float:
    """The area a follower's clutter falls on: its disk of view, or the region."""
    if spec.fov_radius_m > 0:
        return math.pi * spec.fov_radius_m**2
    return spec.area_m[0] * spec.area_m[1]


@dataclass(frozen=True, eq=False)
class TargetWorld:
    """R runs of one scenario: the shared truth and each run's scans, `z[r][k][i]` the
    (m, 2) detections of follower i (0-based) at step index k of run r."""

    scenario: Scenario
    truth: Truth
    followers_m: FloatArray
    z: list[list[list[FloatArray]]]
    R: FloatArray
    clutter_density: float

    @property
    def runs(self) -> int:
        return len(self.z)

    @property
    def steps(self) -> int:
        return int(self.truth.t_s.shape[0])

    def scan(self, r: int, k: int, i: int) -> Scan:
        spec = _spec(self.scenario)
        return Scan(float(self.truth.t_s[k]), self.z[r][k][i], self.R, spec.p_detect_of(i),
                    self.clutter_density)

    def scans(self, r: int, k: int) -> list[Scan]:
        """Every follower's scan at step index k of run r, follower 1 first."""
        return [self.scan(r, k, i) for i in range(self.scenario.n_uavs)]


def generate(scenario: Scenario, runs: int, seed: int, first_run: int = 0,
             paths: Truth | None = None) -> TargetWorld:
    """Draw runs first_run.. first_run + runs - 1 of seed `seed`."""
    spec = _spec(scenario)
    tr = truth(scenario) if paths is None else paths
    where = followers_m(scenario)
    K, n = tr.present.shape
    N = scenario.n_uavs
    sigma = scenario.sensor.sigma_m
    R = sigma**2 * np.eye(2)
    pos = tr.x[:, :, :2]  # (K, n, 2)
    visible = np.broadcast_to(tr.present[:, None, :], (K, N, n))
    if spec.fov_radius_m > 0:
        d = np.linalg.norm(pos[:, None, :, :] - where[None, :, None, :], axis=-1)
        visible = visible & (d <= spec.fov_radius_m)
    density = spec.clutter_rate / region_area_m2(spec)
    p_d = np.array([spec.p_detect_of(i) for i in range(N)])
    children = np.random.SeedSequence(seed).spawn(first_run + runs)[first_run:]
    out: list[list[list[FloatArray]]] = []
    for child in children:
        rng = np.random.default_rng(child)
        detected = visible & (rng.random((K, N, n)) < p_d[None, :, None])
        z_true = pos[:, None, :, :] + sigma * rng.standard_normal((K, N, n, 2))
        counts = rng.poisson(spec.clutter_rate, (K, N))
        u = rng.random((int(counts.sum()), 2))
        if spec.fov_radius_m > 0:  # uniform on each follower's disk
            owner = np.repeat(np.tile(np.arange(N), K), counts.reshape(-1))
            rho = spec.fov_radius_m * np.sqrt(u[:, 0])
            phi = 2.0 * math.pi * u[:, 1]
            clutter = where[owner] + np.stack([rho * np.sin(phi), rho * np.cos(phi)], axis=1)
        else:
            clutter = u * np.array(spec.area_m)
        ends = np.cumsum(counts.reshape(-1))
        run: list[list[FloatArray]] = []
        c = 0
        for k in range(K):
            row: list[FloatArray] = []
            for i in range(N):
                e = int(ends[k * N + i])
                z = np.concatenate([z_true[k, i][detected[k, i]], clutter[c:e]])
                c = e
                row.append(z[np.argsort(z[:, 0], kind="stable")])
            run.append(row)
        out.append(run)
    return TargetWorld(scenario, tr, where, out, R, density)
