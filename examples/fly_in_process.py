"""Fly the paper's fleet in process, on seeded runs, and print its score.

The Monte Carlo engine runs the core the companions fly (a test holds the two equal
within 1e-9), vectorized over runs: eight followers on a ring track a moving target,
with a cut link (CN) between UAV-3 and UAV-4 and lost observations (LOC) on UAV-5
from 20 s. No process, no socket: a scenario in, a score out.

    .venv/bin/python examples/fly_in_process.py [--duration S] [--runs N]
"""

import argparse
from pathlib import Path

from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.scenario import load_scenario
from fleettrack.scenario.checks import with_duration

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"


def figure(value: float | None, unit: str = "") -> str:
    """A score's figure; None where it has none (a follower that never estimated)."""
    return "none" if value is None else f"{value:.2f}{unit}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds flown (default 30)")
    ap.add_argument("--runs", type=int, default=20, help="seeded runs (default 20)")
    args = ap.parse_args()
    scenario = with_duration(load_scenario(PAPER), args.duration, args.runs)
    score = evaluate(scenario, runs=args.runs, seed=scenario.seed)
    print(f"{scenario.name}: {scenario.n_uavs} followers, fusion {scenario.fusion.rule!r}, "
          f"{args.runs} runs of {scenario.duration_s:g} s, scored from {scenario.score_from_s:g} s")
    for uav in score["uavs"]:
        print(f"UAV-{uav['id']}: RMSE {figure(uav['rmse_estimate_m'], ' m')}, "
              f"NEES {figure(uav['nees'])}")
    mean = score["mean"]
    print(f"fleet: RMSE {figure(mean['rmse_estimate_m'], ' m')}, NEES {figure(mean['nees'])}, "
          f"centralized filter {figure(score['centralized']['rmse_m'], ' m')}")
    for fault in score["fdi"]["faults"]:  # a CN fault names its link's two ends
        uavs = "-".join(map(str, fault["uav"])) if isinstance(fault["uav"], list) else fault["uav"]
        print(f"fault {fault['type']} on UAV {uavs} from {fault['onset_s']:g} s: "
              f"detected in {fault['detected_fraction']:.0%} of runs, "
              f"median delay {figure(fault['median_delay_s'], ' s')}")
    print(f"false alarms: {score['fdi']['false_alarms_per_10k_steps']:.2f} per 10k steps")


if __name__ == "__main__":
    main()
