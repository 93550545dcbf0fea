"""The multi-target world, re-exported where the Monte Carlo has always found it: it lives
in `fleettrack.scenario.mtworld`, beside the single-target world, so that the simulator
flies the same draws."""

from fleettrack.scenario.mtworld import (
    TRUTH_STREAM,
    TargetWorld,
    Truth,
    followers_m,
    generate,
    region_area_m2,
    truth,
)

__all__ = ["TRUTH_STREAM", "TargetWorld", "Truth", "followers_m", "generate",
           "region_area_m2", "truth"]
