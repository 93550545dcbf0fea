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


def test_the_sweep_cost_and_the_radio_budget_read_the_rules_hooks() -> None:
    """A rule says its filter stages (`filter_stages`) and, with a wire form of its own,
    its largest round message (`wire.largest_round_bytes`); the others are an update
    and a fusion, and one FLEET_ESTIMATE."""
    from dataclasses import replace

    from fleettrack.core.follower import FusionConfig
    from fleettrack.mavlink.wiresize import estimate_frame_bytes, relay_frames_bytes
    from fleettrack.rules.lagsum.core import window
    from fleettrack.rules.lagsum.wire import entries_bytes, graph_layout
    from fleettrack.rules.relay.core import max_delay
    from fleettrack.scenario import load_scenario
    from fleettrack.scenario.budget import round_bytes
    from fleettrack.sweep.plan import fusion_stages

    paper = load_scenario(ROOT / "scenarios" / "paper.toml")
    hops, n = paper.graph.hops(), paper.n_uavs
    stages, sizes = {}, {}
    for name in RULES:
        sc = replace(paper, fusion=FusionConfig(name, 3))
        stages[name], sizes[name] = fusion_stages(sc), round_bytes(sc, 3)
    assert stages == {"icf": 4, "ci": 2, "local": 2, "relay": max_delay(hops, 3) + 2,
                      "lagsum": window(hops, 3) + 2}
    assert sizes == {"icf": estimate_frame_bytes(), "ci": estimate_frame_bytes(flagged=False),
                     "local": estimate_frame_bytes(flagged=False),
                     "relay": int(relay_frames_bytes(n, n * (max_delay(hops, 3) + 1))),
                     "lagsum": entries_bytes(window(hops, 3) + 1, layout=graph_layout(hops))}
