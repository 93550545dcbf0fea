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

import numpy as np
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
    modules = [f"fleettrack.rules.{n}.{part}" for n in RULES for part in ("core", "batch", "wire")
               if (FOLDERS / n / f"{part}.py").exists()]
    script = ("import importlib, sys\n"
              "m = importlib.import_module(sys.argv[1])\n"
              "from fleettrack.core.rules import FUSION_RULES\n"
              "from fleettrack.evaluation.batch_rules import BATCH_RULES\n"
              "from fleettrack.mavlink import round_wire\n"
              "assert list(FUSION_RULES) == list(BATCH_RULES)\n"
              "assert round_wire.forms()\n")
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


# -- what a rule states in its folder: its wire form, what it does not go with ----------


def test_each_wire_module_registers_its_form_and_the_consumers_find_it() -> None:
    """A rule with a `wire.py` declares its form there (`WIRE`) and the registry has it,
    under the dialect's message; a rule without one flies as FLEET_ESTIMATEs."""
    from importlib import import_module

    from fleettrack.core.types import Estimate
    from fleettrack.mavlink import framing, round_wire

    wired = [n for n in RULES if (FOLDERS / n / "wire.py").exists()]
    assert wired == ["relay", "lagsum"]
    assert [w.rule for w in round_wire.forms()] == wired
    for name in RULES:
        wire = round_wire.of_rule(name)
        if name not in wired:
            assert wire is None
            continue
        assert wire is import_module(f"fleettrack.rules.{name}.wire").WIRE
        assert round_wire.by_id()[wire.msgid] is wire
        assert wire.layout is framing.LAYOUTS[wire.msgid]
        assert wire.name == framing.dialect.mavlink_map[wire.msgid].msgname
    assert {w.name for w in round_wire.forms()} == {"FLEET_RELAY", "FLEET_LAGSUM"}
    est = Estimate(1, 0.1, 0, np.zeros(4), np.eye(4))
    assert round_wire.of_message(est) is None


def _paper(**changes: str) -> str:
    text = (ROOT / "scenarios" / "paper.toml").read_text()
    for old, new in changes.items():
        assert old in text
        text = text.replace(old, new)
    return text


REFUSALS = {
    "relay": ("fdi.sensor_test: \"neighbours\" reads the first-round messages as consensus "
              "contributions, and fusion.rule \"relay\" sends observations; use sensor_test "
              "= \"prediction\""),
    "lagsum": ("fdi.sensor_test: \"neighbours\" reads the first-round messages as consensus "
               "contributions, and fusion.rule \"lagsum\" sends observations; use sensor_test "
               "= \"prediction\""),
    "local": ("fdi.sensor_test: \"neighbours\" compares each follower with what its "
              "neighbours observed, which fusion.rule \"local\" never sends; use sensor_test "
              "= \"prediction\" or fusion icf / ci"),
}


@pytest.mark.parametrize("name", RULES)
def test_the_rule_says_which_sensor_test_it_takes_and_the_default_follows(name: str) -> None:
    """The neighbour test reads the first round's messages: a rule that cannot give it
    refuses it in its own `check` (the scenario's one line), and the scenario's default
    sensor test is then the prediction test."""
    default = tomllib.loads(_paper(**{'rule = "icf"': f'rule = "{name}"',
                                      'sensor_test = "prediction"': ""}))
    neighbours = tomllib.loads(_paper(**{'rule = "icf"': f'rule = "{name}"',
                                         '"prediction"': '"neighbours"'}))
    if name in REFUSALS:
        assert parse_scenario(default).fdi.sensor_test == "prediction"
        with pytest.raises(ScenarioError) as err:
            parse_scenario(neighbours)
        assert str(err.value) == REFUSALS[name]
    else:
        assert parse_scenario(default).fdi.sensor_test == "neighbours"
        assert parse_scenario(neighbours).fdi.sensor_test == "neighbours"


def test_the_rule_refuses_a_topology_and_the_gate_in_its_own_words() -> None:
    lagsum_range = _paper(**{'rule = "icf"': 'rule = "lagsum"',
                             "radius_m = 30.0": 'radius_m = 30.0\ntopology = "range"\n'
                                                "range_m = 50.0"})
    with pytest.raises(ScenarioError) as err:
        parse_scenario(tomllib.loads(lagsum_range))
    assert str(err.value) == (
        "fusion.rule \"lagsum\" sums runs of followers round a ring: fleet.topology must be "
        "ring, ring-k or complete, got 'range' (use fusion.rule \"relay\")")
    gated = 'sensor_test = "prediction"\nneighbour_gate_alpha = 0.001'
    with pytest.raises(ScenarioError) as err:
        parse_scenario(tomllib.loads(_paper(**{'rule = "icf"': 'rule = "relay"',
                                               'sensor_test = "prediction"': gated})))
    assert str(err.value) == (
        "fdi.neighbour_gate_alpha: fusion.rule \"relay\" sends observations, not estimates, "
        "and the gate tests estimates; use icf, ci or local, or leave the gate off")
    for name in ("icf", "ci", "local", "lagsum"):
        sc = parse_scenario(tomllib.loads(_paper(**{'rule = "icf"': f'rule = "{name}"',
                                                    'sensor_test = "prediction"': gated})))
        assert sc.fdi.neighbour_gate_alpha == 0.001


def test_a_new_rule_states_its_constraints_in_its_own_object(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A rule registered with its own `check` and `check_pairing` (no scenario code names
    it): the scenario's default, its refusals and `fusion.lags` all follow the rule."""
    from fleettrack.core.rules import Pairing

    class RingOnly:
        name, flies_live = "ring-only", False
        takes_lags = True

        def rounds(self, iterations: int) -> int:
            return 1

        def check(self, iterations: int, sensor_test_needs_rounds: bool) -> None:
            if sensor_test_needs_rounds:
                raise ValueError("reads rounds it has not; use sensor_test = \"prediction\"")

        def check_pairing(self, pairing: Pairing) -> None:
            if pairing.topology != "ring":
                raise ValueError(f"fleet.topology: ring-only, not {pairing.topology!r}")

    monkeypatch.setitem(FUSION_RULES, "ring-only", RingOnly())
    own = {'rule = "icf"': 'rule = "ring-only"\nlags = 2'}
    sc = parse_scenario(tomllib.loads(_paper(**own, **{'sensor_test = "prediction"': ""})))
    assert sc.fdi.sensor_test == "prediction" and sc.fusion.lags == 2
    with pytest.raises(ScenarioError, match=r'^fdi.sensor_test: "neighbours" reads rounds it'):
        parse_scenario(tomllib.loads(_paper(**own, **{'"prediction"': '"neighbours"'})))
    with pytest.raises(ScenarioError, match=r"^fleet.topology: ring-only, not 'complete'$"):
        parse_scenario(tomllib.loads(_paper(**own, **{
            "radius_m = 30.0": 'radius_m = 30.0\ntopology = "complete"'})))
    with pytest.raises(ScenarioError, match='only fusion.rule "lagsum" or "ring-only" takes'):
        parse_scenario(tomllib.loads(_paper(**{'rule = "icf"': 'rule = "ci"\nlags = 2'})))
