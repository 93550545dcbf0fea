"""Scenarios: TOML files that say what world a run flies in and how the core is tuned."""

from fleettrack.scenario.spec import (
    FAULT_TYPES,
    FaultSpec,
    LinkSpec,
    Scenario,
    ScenarioError,
    SensorSpec,
    TargetSpec,
    load_scenario,
    parse_scenario,
    scenario_digest,
)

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
