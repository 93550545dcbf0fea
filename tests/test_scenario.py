"""Scenario files: every shipped one loads; bad ones name the field and what is allowed."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from fleettrack.core import models
from fleettrack.core.types import FaultKind
from fleettrack.scenario import FAULT_TYPES, Scenario, ScenarioError, load_scenario
from tests.conftest import SHIPPED_SCENARIOS


def test_there_are_shipped_scenarios() -> None:
    names = {p.stem for p in SHIPPED_SCENARIOS}
    assert {"nominal", "paper", "paper-lti", "bias", "intermittent"} <= names


@pytest.mark.parametrize("path", SHIPPED_SCENARIOS, ids=lambda p: p.stem)
def test_every_shipped_scenario_loads(path: Path) -> None:
    sc = load_scenario(path)
    assert isinstance(sc, Scenario)
    assert sc.name == path.stem
    assert sc.path == str(path)
    assert sc.steps == round(sc.duration_s / sc.dt_s) > 0
    assert 0 <= sc.score_from_s <= sc.duration_s
    for uav in range(1, sc.n_uavs + 1):
        cfg = sc.follower_config(uav)
        assert cfg.n == sc.n_uavs
    x0, P0 = sc.prior()
    assert x0.shape == (2 * sc.model().order,) and P0.shape == (x0.size, x0.size)
    for f in sc.faults:
        assert f.type in FAULT_TYPES
        assert all(1 <= u <= sc.n_uavs for u in f.uavs)


def test_paper_scenarios_hold_the_headline_case() -> None:
    for stem, model_type in (("paper", models.ConstantVelocity), ("paper-lti", models.PaperLTI)):
        sc = load_scenario(Path(SHIPPED_SCENARIOS[0]).parent / f"{stem}.toml")
        assert isinstance(sc.model(), model_type)
        kinds = sorted((f.type, f.uavs, f.start_s) for f in sc.faults)
        assert kinds == [("cn", (3, 4), 20.0), ("loc", (5,), 20.0)]
        assert all(math.isinf(f.end_s) for f in sc.faults)
    lti = load_scenario(Path(SHIPPED_SCENARIOS[0]).parent / "paper-lti.toml").model()
    assert (lti.gamma, lti.b_mps, lti.q_m2, lti.dt0_s) == (0.001, (8.0, 6.0), 0.01, 0.1)


def test_defaults_are_the_reference_setting(tmp_path: Path) -> None:
    p = tmp_path / "empty.toml"
    p.write_text("")
    sc = load_scenario(p)
    assert (sc.dt_s, sc.duration_s, sc.n_uavs, sc.sensor.sigma_m) == (0.1, 120.0, 8, 3.0)
    assert sc.fusion.rule == "icf" and sc.fusion.iterations == 3
    # a scenario that names no model runs the adaptive one (q_a: the truth drawn from it)
    assert sc.model() == models.AdaptiveCV(q_a=0.01)
    assert sc.faults == ()


def test_relay_refuses_the_adaptive_model_in_one_line(tmp_path: Path) -> None:
    p = tmp_path / "relay.toml"
    p.write_text('[fusion]\nrule = "relay"\n[fdi]\nsensor_test = "prediction"\n')
    assert load_scenario(p).model() == models.ConstantVelocity(0.01)  # named none: CV
    p.write_text('[fusion]\nrule = "relay"\n[fdi]\nsensor_test = "prediction"\n'
                 '[target]\nmodel = "adaptive"\n')
    with pytest.raises(ScenarioError) as exc:
        load_scenario(p)
    msg = str(exc.value)
    assert "target.model: fusion rule 'relay'" in msg and "\n" not in msg
    assert 'target.model = "cv"' in msg
    p.write_text('[fusion]\nrule = "relay"\n[fdi]\nsensor_test = "prediction"\n'
                 '[target]\nmodel = "cv"\n')
    assert load_scenario(p).model() == models.ConstantVelocity(0.01)


def test_fault_fields_are_parsed(tmp_path: Path) -> None:
    p = tmp_path / "f.toml"
    p.write_text(
        "[[faults]]\ntype = 'cn'\nuavs = [8, 1]\nstart_s = 5.0\nend_s = 9.5\n"
        "direction = 'forward'\n"
        "[[faults]]\ntype = 'intermittent'\nuavs = 'all'\nburst = true\np_enter = 0.1\n"
        "[[faults]]\ntype = 'link_loss'\np = 0.2\n"
    )
    cn, inter, loss = load_scenario(p).faults
    assert (cn.kind, cn.uavs, cn.start_s, cn.end_s, cn.direction) == (
        FaultKind.CN, (8, 1), 5.0, 9.5, "forward")
    assert cn.active(5.0) and cn.active(9.4) and not cn.active(9.5) and not cn.active(4.9)
    assert inter.uavs == tuple(range(1, 9)) and inter.burst and inter.p_enter == 0.1
    assert loss.uavs == tuple(range(1, 9)) and loss.p == 0.2


def test_topology_is_chosen_in_the_fleet_table(tmp_path: Path) -> None:
    p = tmp_path / "t.toml"
    p.write_text("[fleet]\nuavs = 10\ntopology = 'ring-k'\nk = 2\n"
                 "[[faults]]\ntype = 'cn'\nuavs = [1, 9]\n")
    sc = load_scenario(p)
    assert sc.graph.neighbours(1) == (10, 2, 9, 3)
    assert sc.follower_config(1).neighbours == (10, 2, 9, 3)
    assert sc.faults[0].uavs == (1, 9)  # two hops round the ring: an edge of ring-k
    assert load_scenario(tmp_path / "t.toml").graph is sc.graph  # built once
    p.write_text("[fleet]\nuavs = 5\ntopology = 'complete'\n")
    assert load_scenario(p).graph.neighbours(3) == (2, 4, 1, 5)


FAULT = "[[faults]]\n"

BAD = {
    "unknown fault type": (
        FAULT + "type = 'gremlin'\nuav = 1\n",
        ["faults[0].type", "'gremlin'", "loc", "cn", "bias", "drift", "stuck"],
    ),
    "uav out of range": (
        FAULT + "type = 'loc'\nuav = 9\n",
        ["faults[0].uav", "9", "1..8"],
    ),
    "uav zero in a list": (
        "[fleet]\nuavs = 5\n" + FAULT + "type = 'loc'\nuavs = [0, 2]\n",
        ["faults[0].uav", "1..5"],
    ),
    "cn between non-neighbours": (
        FAULT + "type = 'cn'\nuavs = [3, 5]\n",
        ["faults[0].uavs", "cn", "3 and 5", "not linked in the ring topology"],
    ),
    "cn on a non-edge of ring-k": (
        "[fleet]\ntopology = 'ring-k'\nk = 2\n" + FAULT + "type = 'cn'\nuavs = [1, 4]\n",
        ["faults[0].uavs", "cn", "1 and 4", "not linked in the ring-k (k = 2) topology",
         "neighbours of 1: 8, 2, 7, 3"],
    ),
    "unknown topology": (
        "[fleet]\ntopology = 'star'\n",
        ["fleet.topology", "'star'", "ring", "ring-k", "complete"],
    ),
    "ring-k too dense": (
        "[fleet]\nuavs = 4\ntopology = 'ring-k'\nk = 2\n",
        ["fleet.topology", "k = 2", "more than 2k = 4", "complete"],
    ),
    "k without ring-k": (
        "[fleet]\nk = 2\n",
        ["fleet.k", "ring-k"],
    ),
    "cn with one follower": (
        FAULT + "type = 'cn'\nuav = 3\n",
        ["faults[0].uavs", "two followers"],
    ),
    "negative sigma": (
        "[sensor]\nsigma_m = -3.0\n",
        ["sensor.sigma_m", "> 0", "-3.0"],
    ),
    "unknown key in a table": (
        "[run]\ndt_s = 0.1\nduraton_s = 10.0\n",
        ["run.duraton_s", "unknown field", "duration_s"],
    ),
    "unknown top-level key": (
        "nmae = 'x'\n",
        ["nmae", "unknown field", "name", "faults"],
    ),
    "unknown fault key": (
        FAULT + "type = 'loc'\nuav = 1\nstart = 3.0\n",
        ["faults[0].start", "unknown field", "start_s"],
    ),
    "end before start": (
        FAULT + "type = 'loc'\nuav = 1\nstart_s = 20.0\nend_s = 10.0\n",
        ["faults[0].end_s", "after start_s", "20.0", "10.0"],
    ),
    "unknown fusion rule": (
        "[fusion]\nrule = 'average'\n",
        ["fusion.rule", "'average'", "icf", "ci", "local"],
    ),
    "unknown model": (
        "[target]\nmodel = 'ca'\n",
        ["target.model", "cv", "lti"],
    ),
    "wrong type": (
        "[fleet]\nuavs = 'eight'\n",
        ["fleet.uavs", "integer"],
    ),
    "too few uavs": (
        "[fleet]\nuavs = 2\n",
        ["fleet.uavs", "3..99"],
    ),
    "probability above one": (
        "[links]\nloss_p = 1.5\n",
        ["links.loss_p", "<= 1.0"],
    ),
    "bias without offset": (
        FAULT + "type = 'bias'\nuav = 2\n",
        ["faults[0]", "x_m", "y_m"],
    ),
    "missing uav": (
        FAULT + "type = 'loc'\n",
        ["faults[0].uav", "missing", "1..8"],
    ),
    "min samples above window": (
        "[fdi]\nwindow = 4\nmin_samples = 6\n",
        ["fdi.min_samples", "fdi.window", "4"],
    ),
    "bad position pair": (
        "[target]\nposition_m = [1.0]\n",
        ["target.position_m", "[east, north]"],
    ),
    "faults not an array": (
        "faults = 3\n",
        ["faults", "[[faults]]"],
    ),
    "non-TOML": (
        "[run\ndt_s = = 0.1\n",
        ["not valid TOML"],
    ),
}


@pytest.mark.parametrize(
    "case",
    list(BAD),
    ids=list(BAD),
)
def test_bad_files_name_the_field(case: str, tmp_path: Path) -> None:
    text, expected = BAD[case]
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    message = str(info.value)
    assert message.startswith(str(p))
    for piece in expected:
        assert piece in message, f"{piece!r} missing from {message!r}"


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(tmp_path / "nope.toml")


def test_scenario_error_is_a_value_error() -> None:
    assert issubclass(ScenarioError, ValueError)


def test_follow_names_the_follow_feeds_model_and_refuses_others_in_one_line(
        tmp_path: Path) -> None:
    p = tmp_path / "follow.toml"
    p.write_text("")
    assert load_scenario(p).follow.model == "adaptive-ca"  # the default: the follow feed
    assert load_scenario(p).follow.shaping is None  # the autopilot's own limits
    p.write_text('[follow]\nmodel = "fleet"\naccel_ne_mps2 = 5.0\njerk_ne_mps3 = 20\n')
    assert load_scenario(p).follow.model == "fleet"
    assert load_scenario(p).follow.shaping == (5.0, 20.0)
    for text, match in (('[follow]\nmodel = "ca"\n', "follow.model"),
                        ('[follow]\nrate_hz = 10\n', "rate_hz"),
                        ('[follow]\njerk_ne_mps3 = 20\n', "name both"),
                        ('[follow]\naccel_ne_mps2 = 6\njerk_ne_mps3 = 20\n', "accel_ne")):
        p.write_text(text)
        with pytest.raises(ScenarioError, match=match) as exc:
            load_scenario(p)
        assert "\n" not in str(exc.value)
