"""The scenario's sampled world, re-exported: it lives in `fleettrack.scenario.world`,
where the simulator reads it without depending on the scoring package."""

from fleettrack.scenario.world import BoolArray, FaultLabel, World, fault_labels, generate

__all__ = ["BoolArray", "FaultLabel", "World", "fault_labels", "generate"]
