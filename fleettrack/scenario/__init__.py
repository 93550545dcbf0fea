"""Scenarios: TOML files that say what world a run flies in and how the core is tuned."""

from fleettrack.scenario.files import load_scenario, scenario_digest
from fleettrack.scenario.spec import (
    FAULT_TYPES,
    FaultSpec,
    LinkSpec,
    Scenario,
    SensorSpec,
    TargetSpec,
    parse_scenario,
)
from fleettrack.scenario.table import ScenarioError

__all__ = [
    "FAULT_TYPES",
    "FaultSpec",
    "LinkSpec",
    "Scenario",
    "ScenarioError",
    "SensorSpec",
    "TargetSpec",
    "load_scenario",
    "parse_scenario",
    "scenario_digest",
]
