"""A bearing-sensor scenario scored over the per-follower reference (`reference.run_reference`).

The batch engine models position sensors only (`batch.unsupported`); this runs the
followers' own core, one run after another, and gives what `score` reports for a fleet:
per follower the estimate RMSE, the position NEES per dimension (1 when the filter is
consistent), the share of scored steps it detected the target, and the runs it lost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fleettrack.evaluation.consistency import check_nees
from fleettrack.evaluation.reference import run_reference
from fleettrack.scenario import Scenario
from fleettrack.scenario.world import generate

LOST_M = 10.0
"""A run's follower has lost the track when its last estimate is further off than this."""


@dataclass(frozen=True)
class RelativeScore:
    rmse_m: np.ndarray  # (N,) over the scored steps of every run
    nees: np.ndarray  # (N,) mean position NEES per dimension
    nees_consistent: tuple[bool | None, ...]  # (N,) within its 99 % interval
    detected: np.ndarray  # (N,) share of scored steps with a detection used
    lost_runs: np.ndarray  # (N,) runs whose last estimate is beyond LOST_M

    @property
    def fleet_rmse_m(self) -> float:
        return float(np.sqrt(np.mean(self.rmse_m**2)))


def score_relative(scenario: Scenario, runs: int, seed: int) -> RelativeScore:
    world = generate(scenario, runs, seed)
    window = world.t_s >= scenario.score_from_s - 1e-9
    err2, nees, used, lost = [], [], [], []
    for r in range(runs):
        res = run_reference(world, r)
        e = res.x[:, :, :2] - world.truth[r][:, None, :2]
        Pp = res.P[:, :, :2, :2]
        nees.append(np.einsum("kni,knij,knj->kn", e, np.linalg.inv(Pp), e)[window] / 2.0)
        err2.append((e[window] ** 2).sum(-1))
        used.append(res.used[window])
        lost.append(np.sqrt((e[-1] ** 2).sum(-1)) > LOST_M)
    e2, ne = np.stack(err2, axis=1), np.stack(nees, axis=1)  # (K, R, N)
    checks = [check_nees(ne[:, :, i]) for i in range(scenario.n_uavs)]
    return RelativeScore(
        rmse_m=np.sqrt(e2.mean(axis=(0, 1))), nees=ne.mean(axis=(0, 1)),
        nees_consistent=tuple(None if c is None else c.consistent for c in checks),
        detected=np.stack(used, axis=1).mean(axis=(0, 1)),
        lost_runs=np.stack(lost).sum(axis=0))
