"""A fusion rule is one folder (`fleettrack/rules/NAME/`) plus its line in `RULES`.

The registry every consumer reads is `fleettrack.rules.RULES`: the core's rule objects
(`core.rules.FUSION_RULES`), the batch engine's twins (`evaluation.batch_rules.BATCH_RULES`)
and the scenario's choices come from it, so a folder that is not registered, or a
registered name without its folder's parts, fails here.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from fleettrack.core.rules import FUSION_RULES
from fleettrack.evaluation.batch_rules import BATCH_RULES, BatchRule
from fleettrack.rules import RULES
from fleettrack.scenario import ScenarioError, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ROOT / "fleettrack" / "rules"


def test_every_folder_is_registered_and_every_name_has_a_folder() -> None:
    folders = {p.parent.name for p in FOLDERS.glob("*/core.py")}
    assert folders == set(RULES)
    assert len(RULES) == len(set(RULES))


@pytest.mark.parametrize("name", RULES)
def test_each_consumer_reads_the_folders_parts(name: str) -> None:
    from importlib import import_module

    core = import_module(f"fleettrack.rules.{name}.core")
    batch = import_module(f"fleettrack.rules.{name}.batch")
    assert FUSION_RULES[name] is core.RULE and core.RULE.name == name
    assert BATCH_RULES[name] is batch.BATCH and issubclass(batch.BATCH, BatchRule)


def test_the_scenario_offers_the_registered_rules_and_names_them_when_wrong() -> None:
    text = (ROOT / "scenarios" / "paper.toml").read_text()
    assert 'rule = "icf"' in text
    with pytest.raises(ScenarioError) as err:
        parse_scenario(tomllib.loads(text.replace('rule = "icf"', 'rule = "nope"')))
    message = str(err.value)
    assert "\n" not in message
    for name in RULES:
        assert repr(name) in message or name in message


@pytest.mark.io
def test_each_part_of_each_rule_imports_first_in_a_fresh_process() -> None:
    """A rule's module imported before anything else (a test, a tool) still finds the
    registry it belongs to: the registries are made on first use, not at import."""
    modules = [f"fleettrack.rules.{n}.{part}" for n in RULES for part in ("core", "batch")]
    script = ("import importlib, sys\n"
              "m = importlib.import_module(sys.argv[1])\n"
              "from fleettrack.core.rules import FUSION_RULES\n"
              "from fleettrack.evaluation.batch_rules import BATCH_RULES\n"
              "assert list(FUSION_RULES) == list(BATCH_RULES)\n")
    for module in modules:
        done = subprocess.run([sys.executable, "-c", script, module], capture_output=True,
                              text=True, timeout=60, cwd=ROOT)
        assert done.returncode == 0, f"{module}: {done.stderr[-1500:]}"
