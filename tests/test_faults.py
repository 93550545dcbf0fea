"""The one fault registry: every reader agrees with it."""

from __future__ import annotations

import json
from importlib import resources

import pytest

from fleettrack import faults
from fleettrack.core.types import FaultKind
from fleettrack.scenario import FAULT_TYPES
from fleettrack.telemetry import topics


def test_scenario_types_are_the_registry_scheduled_ones():
    assert {f.name: f.kind for f in faults.REGISTRY if f.scheduled} == FAULT_TYPES


def test_command_kinds_are_the_registry_command_ones():
    assert tuple(f.name for f in faults.REGISTRY if f.command) == topics.FAULT_KINDS
    assert tuple(k.name.lower() for k in FaultKind) == topics.VERDICT_KINDS


def test_the_json_schema_lists_exactly_the_registry_kinds():
    schema = json.loads(resources.files("fleettrack").joinpath(
        "schemas/telemetry-v1.json").read_text(encoding="utf-8"))
    text = json.dumps(schema)
    assert json.dumps(list(faults.COMMAND_KINDS)) in text
    assert json.dumps([*faults.COMMAND_KINDS, "all"]) in text
    assert json.dumps(list(faults.VERDICT_KINDS)) in text


def test_command_checks_follow_the_registry_columns():
    for f in faults.REGISTRY:
        if not f.command:
            with pytest.raises(topics.FaultCommandError, match="kind"):
                topics.FaultCommand("inject", f.name, uav=1)
            continue
        kw: dict = {"uav": 1, "x": 1.0, "p": 0.5, "factor": 2.0}
        if f.needs_peer:
            kw["peer"] = 2
        topics.FaultCommand("inject", f.name, **kw)
        if f.vector:
            with pytest.raises(topics.FaultCommandError, match="x"):
                topics.FaultCommand("inject", f.name, **{**kw, "x": 0.0})


def test_unknown_type_says_what_is_known():
    with pytest.raises(KeyError, match="known: loc, cn"):
        faults.fault_type("nope")
