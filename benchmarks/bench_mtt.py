"""Per-follower multi-target tracking per step: fleettrack's tracker against Stone Soup's.

    .venv/bin/python benchmarks/bench_mtt.py                  # K = 4 and 10, lambda = 10
    .venv/bin/python benchmarks/bench_mtt.py --k 10 --runs 5 --stonesoup-runs 1

The scene is scenarios/spread10.toml's (300 x 300 m, T = 1 s, q = 0.01, R = 4 I, p_D
0.9, Poisson clutter of rate --clutter per scan over the region, 81 steps) with K
targets; follower 1's scans of each run are fed, in the same process and run, to

- fleettrack's `Tracker` (GNN and JPDA associators, 4-of-5 initiation), the call
  `Tracker.step([scan])` timed per step, the confirmed `Track`s it returns included;
- Stone Soup's `MultiTargetTracker` with `GNNWith2DAssignment` over a
  `DistanceHypothesiser` (Mahalanobis, missed distance 3), a `KalmanPredictor` and
  `KalmanUpdater` on the same CV model, `MultiMeasurementInitiator` (min_points 2) and
  `UpdateTimeStepsDeleter` (3 steps), each step's `next()` timed: its detections are
  built before the clock starts.

Figures: per step mean and 99th percentile in milliseconds, over every step of every
run, one thread, both as wall time (`perf_counter`, which the machine's other load
stretches: say what ran beside) and as this process's CPU time (`process_time`, which
a busy machine's preemption does not count).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from fleettrack.core.multitarget.associate import ASSOCIATORS  # noqa: E402
from fleettrack.core.multitarget.tracker import Tracker  # noqa: E402
from fleettrack.evaluation import mtworld  # noqa: E402
from fleettrack.scenario import Scenario, load_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
T0 = datetime.datetime(2026, 1, 1)
console = Console()
if not console.is_terminal:
    console = Console(width=120)


def scene(k: int, clutter: float) -> Scenario:
    sc = load_scenario(ROOT / "scenarios" / "spread10.toml")
    assert sc.targets is not None
    return replace(sc, targets=replace(sc.targets, count=k, clutter_rate=clutter))


Times = list[tuple[float, float]]
"""Per step: (wall s, CPU s)."""


def ours(world: mtworld.TargetWorld, tracker: str) -> Times:
    assert world.scenario.targets is not None
    config = replace(world.scenario.targets, tracker=tracker).tracker_config()
    times = []
    for r in range(world.runs):
        tr = Tracker(config)
        scans = [world.scan(r, k, 0) for k in range(world.steps)]
        for scan in scans:
            t0, c0 = time.perf_counter(), time.process_time()
            tr.step([scan])
            times.append((time.perf_counter() - t0, time.process_time() - c0))
    return times


def stonesoup_gnn(world: mtworld.TargetWorld, runs: int) -> Times:
    from stonesoup.dataassociator.neighbour import GNNWith2DAssignment
    from stonesoup.deleter.time import UpdateTimeStepsDeleter
    from stonesoup.hypothesiser.distance import DistanceHypothesiser
    from stonesoup.initiator.simple import MultiMeasurementInitiator
    from stonesoup.measures import Mahalanobis
    from stonesoup.models.measurement.linear import LinearGaussian
    from stonesoup.models.transition.linear import (
        CombinedLinearGaussianTransitionModel,
        ConstantVelocity,
    )
    from stonesoup.predictor.kalman import KalmanPredictor
    from stonesoup.tracker.simple import MultiTargetTracker
    from stonesoup.types.detection import Detection
    from stonesoup.types.state import GaussianState
    from stonesoup.updater.kalman import KalmanUpdater

    spec = world.scenario.targets
    assert spec is not None
    q = spec.q_a
    # Stone Soup's state is [x, vx, y, vy]
    transition = CombinedLinearGaussianTransitionModel([ConstantVelocity(q), ConstantVelocity(q)])
    measurement = LinearGaussian(ndim_state=4, mapping=(0, 2), noise_covar=world.R)
    predictor = KalmanPredictor(transition)
    updater = KalmanUpdater(measurement)
    hypothesiser = DistanceHypothesiser(predictor, updater, measure=Mahalanobis(),
                                        missed_distance=3)
    associator = GNNWith2DAssignment(hypothesiser)
    times: Times = []
    for r in range(runs):
        steps = []
        for k in range(world.steps):
            t = T0 + datetime.timedelta(seconds=float(world.truth.t_s[k]))
            steps.append((t, {Detection(z.reshape(2, 1), timestamp=t,
                                        measurement_model=measurement)
                              for z in world.z[r][k][0]}))
        deleter = UpdateTimeStepsDeleter(time_steps_since_update=3)
        prior = GaussianState(np.array([[150.0], [0.0], [150.0], [0.0]]),
                              np.diag([150.0**2, spec.init_sigma_mps**2, 150.0**2,
                                       spec.init_sigma_mps**2]))
        initiator = MultiMeasurementInitiator(prior_state=prior, measurement_model=measurement,
                                              deleter=deleter, data_associator=associator,
                                              updater=updater, min_points=2)
        tracker = MultiTargetTracker(initiator=initiator, deleter=deleter,
                                     detector=steps, data_associator=associator,
                                     updater=updater)
        it = iter(tracker)
        while True:
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                next(it)
            except StopIteration:
                break
            times.append((time.perf_counter() - t0, time.process_time() - c0))
    return times


def figures(times: Times) -> tuple[float, float, float, float]:
    """(wall mean, wall p99, CPU mean, CPU p99) in ms."""
    a = np.array(times) * 1e3
    return (float(a[:, 0].mean()), float(np.percentile(a[:, 0], 99)),
            float(a[:, 1].mean()), float(np.percentile(a[:, 1], 99)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--k", type=int, nargs="+", default=[4, 10], help="targets (default 4 10)")
    ap.add_argument("--clutter", type=float, default=10.0, help="clutter per scan (default 10)")
    ap.add_argument("--runs", type=int, default=10, help="runs of 81 steps for ours (10)")
    ap.add_argument("--stonesoup-runs", type=int, default=1,
                    help="of those, runs given to Stone Soup (default 1)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    import stonesoup

    console.print(f"python {platform.python_version()}, stonesoup {stonesoup.__version__}, "
                  f"{platform.processor() or platform.machine()}, load "
                  f"{os.getloadavg()[0]:.2f}")
    table = Table(title=f"per follower per step, clutter {args.clutter:g} per scan")
    for col in ("K", "tracker", "steps", "wall mean ms", "wall p99 ms", "CPU mean ms",
                "CPU p99 ms", "x Stone Soup GNN (CPU mean)"):
        table.add_column(col, justify="right")
    for k in args.k:
        world = mtworld.generate(scene(k, args.clutter), args.runs, args.seed)
        ours(world, "gnn")  # warm up: imports, caches
        ss = figures(stonesoup_gnn(world, min(args.stonesoup_runs, args.runs)))
        for name in ASSOCIATORS:
            t = ours(world, name)
            f = figures(t)
            table.add_row(str(k), f"fleettrack {name}", str(len(t)),
                          *(f"{v:.3f}" for v in f), f"{ss[2] / f[2]:.0f}")
        steps = min(args.stonesoup_runs, args.runs) * world.steps
        table.add_row(str(k), "Stone Soup GNN + Kalman", str(steps),
                      *(f"{v:.3f}" for v in ss), "1")
    console.print(table)


if __name__ == "__main__":
    main()
