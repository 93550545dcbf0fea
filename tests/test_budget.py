"""Rounds per step fitted to a radio's budget (`core.budget`, `fusion.budget`): the rule's
arithmetic, held to the radio model it predicts, the scenario field, and what the Monte
Carlo engine and the sweep table report of it."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from fleettrack.core.budget import fit_rounds
from fleettrack.core.radio import OK, RadioQueues, RadioSpec
from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.mavlink.wiresize import estimate_frame_bytes, relay_frames_bytes
from fleettrack.scenario import ScenarioError, parse_scenario
from fleettrack.sweep.table import flatten

ICF = estimate_frame_bytes()  # 136: a round in information form, or a flagged final
RING8 = np.full(8, 2)

BASE = """
name = "budget"
[run]
duration_s = {duration}
score_from_s = 0.0
[fleet]
uavs = {n}
[fusion]
rule = "{rule}"
iterations = {iterations}
{budget}
{radio}
"""


def scenario(radio: str = "[radio]", rule: str = "icf", n: int = 8, iterations: int = 3,
             budget: str = 'budget = "radio"', duration: float = 2.0):
    return parse_scenario(tomllib.loads(BASE.format(radio=radio, n=n, rule=rule,
                                                    iterations=iterations, budget=budget,
                                                    duration=duration)))


def icf_fit(spec: RadioSpec, degrees: np.ndarray = RING8, most: int = 3, dt_s: float = 0.1):
    return fit_rounds(spec, degrees, dt_s, most, lambda r: ICF, ICF)


def test_the_most_rounds_whose_messages_fit_their_slots():
    # the whole fleet of 8 on one 250 kbit/s channel: 31.25 kbit/s each, 136 bytes take
    # 34.8 ms; slots of 25 ms (3 rounds) and 33.3 ms (2) are too short, 50 ms (1) is not
    fleet = icf_fit(RadioSpec(capacity_bps=250_000, share="fleet"))
    assert (fleet.rounds, fleet.fits) == (1, True)
    assert fleet.air_s == pytest.approx(136 * 8 / 31_250)
    assert fleet.slot_s == pytest.approx(0.05) and fleet.rate_bps == pytest.approx(31_250)
    # shared by neighbourhoods of 3: 13 ms, three rounds fit; the asked-for cap holds
    hood = icf_fit(RadioSpec(capacity_bps=250_000, share="neighbours"))
    assert (hood.rounds, hood.fits) == (3, True)
    assert icf_fit(RadioSpec(capacity_bps=250_000, share="neighbours"), most=2).rounds == 2
    # latency counts against the slot: 13 ms + 15 ms no longer fits 25 ms
    assert icf_fit(RadioSpec(share="neighbours", latency_ms=15.0)).rounds == 2
    # the slowest follower decides (a degree-4 follower shares with 5)
    assert icf_fit(RadioSpec(share="neighbours", capacity_bps=180_000),
                   degrees=np.array([2, 2, 4, 2])).rounds == 2


def test_when_nothing_fits_one_round_is_kept_and_said():
    tiny = icf_fit(RadioSpec(capacity_bps=20_000))
    assert (tiny.rounds, tiny.fits) == (1, False)
    text = tiny.describe()
    assert "no count of rounds fits" in text and "\n" not in text
    assert "fits:" not in icf_fit(RadioSpec(share="neighbours")).describe()
    # messages that shrink with more rounds (a shorter window): the least overrun is taken
    shrinking = fit_rounds(RadioSpec(capacity_bps=60_000, share="neighbours"), RING8, 0.1, 3,
                           lambda r: {1: 900, 2: 450, 3: 360}[r], ICF)
    assert (shrinking.rounds, shrinking.fits) == (2, False)
    with pytest.raises(ValueError, match="not a range"):
        fit_rounds(RadioSpec(), RING8, 0.1, 0, lambda r: ICF, ICF)


@pytest.mark.parametrize("capacity, share", [(250_000, "fleet"), (250_000, "neighbours"),
                                             (120_000, "neighbours"), (90_000, "neighbours")])
def test_the_choice_is_what_the_radio_delivers_in_time(capacity, share):
    """The rule predicts the radio model: at the rounds it picks no message of 50 steps
    is late or dropped; one round more and some are (unless it is at its cap)."""
    spec = RadioSpec(capacity_bps=capacity, share=share)
    choice = icf_fit(spec, most=6)

    def late(rounds: int) -> int:
        q = RadioQueues(spec, RING8, 0.1, rounds)
        bad = 0
        for k in range(50):
            for stage in range(rounds + 1):
                decided, _ = q.offer(k, stage, ICF)
                bad += int((decided != OK).sum())
        return bad

    assert choice.fits and late(choice.rounds) == 0
    if choice.rounds < 6:
        assert late(choice.rounds + 1) > 0


def test_relay_is_sized_by_the_full_window_it_may_carry():
    sc = scenario(rule="relay", radio='[radio]\nshare = "neighbours"',
                  budget='budget = "radio"\n[fdi]\nsensor_test = "prediction"')
    from fleettrack.scenario.budget import round_bytes

    # ring of 8, diameter 4: 3 rounds -> D = 1, so 8 followers x 2 steps of observations
    assert round_bytes(sc, 3) == int(relay_frames_bytes(8, 16))
    assert sc.budget is not None and sc.budget.rounds == sc.fusion.iterations


def test_the_scenario_field():
    sc = scenario("[radio]\ncapacity_bps = 250000")
    assert sc.fusion.iterations == 1 and sc.budget is not None and sc.budget.asked == 3
    kept = scenario("[radio]\ncapacity_bps = 250000", budget="")
    assert kept.fusion.iterations == 3 and kept.budget is None
    # ci's one round is fixed: kept, and the choice says whether it fits
    ci = scenario("[radio]\ncapacity_bps = 250000", rule="ci")
    assert ci.fusion.iterations == 3 and ci.budget is not None and ci.budget.rounds == 1
    with pytest.raises(ScenarioError, match=r"fusion.budget: .*\[radio\]") as e:
        scenario("")
    assert "\n" not in str(e.value)
    with pytest.raises(ScenarioError, match="fusion.budget: 'fit' is not one of none, radio"):
        scenario(budget='budget = "fit"')


def test_a_fitted_fleet_on_one_channel_loses_no_message_and_the_summary_says_why():
    """The issue's case, short: eight followers on one 250 kbit/s channel. Three rounds:
    every message late or dropped; fitted (one round): none, and the table shows it."""
    radio = "[radio]\ncapacity_bps = 250000"
    asked = evaluate(scenario(radio, budget=""), 2, 1)
    fitted = evaluate(scenario(radio), 2, 1)
    assert asked["radio"]["dropped_or_late_fraction"] == 1.0
    r = fitted["radio"]
    assert r["queue_drops"] == r["late"] == 0 and r["messages"] == 2 * 8 * 20 * 2
    assert fitted["fusion"]["budget"]["rounds"] == 1 and fitted["fusion"]["iterations"] == 1
    assert fitted["mean"]["ratio_to_centralized"] < asked["mean"]["ratio_to_centralized"]
    row = flatten(fitted)
    assert row["rounds"] == 1 and row["dropped_or_late_fraction"] == 0.0
    assert row["bytes_per_follower_per_step"] == pytest.approx(2 * 136, abs=1)
    assert row["bytes_per_s_per_follower"] == pytest.approx(10 * 2 * 136, rel=0.01)


@pytest.mark.heavy
def test_report_draws_a_budget_sweeps_table(tmp_path):
    from fleettrack.report.budget import (
        FIGURE,
        TABLE,
        BudgetStudyError,
        budget_report,
        is_budget_table,
    )
    from fleettrack.sweep.table import write

    rows = [{"cell": i, "fleet.uavs": n, "fusion.rule": rule, "fusion.iterations": it,
             "runs": 2, "seed": 1, "bytes_per_s_per_follower": b, "ratio_to_centralized": q,
             "nees": 1.0, "rounds": r, "dropped_or_late_fraction": lost}
            for i, (n, rule, it, r, b, q, lost) in enumerate([
                (8, "icf", 1, 1, 2710.0, 1.14, 0.0), (8, "icf", 2, 2, 4070.0, 1.06, 0.0),
                (8, "ci", 1, 1, 2700.0, 1.33, 0.0), (8, "ci", 2, 1, 2700.0, 1.33, 0.0),
                (16, "relay", 1, 1, 6230.0, 1.94, 0.17)])]
    _, csv_path = write(rows, tmp_path)
    assert is_budget_table(csv_path)
    out = budget_report(csv_path, tmp_path / "rep")
    assert out[FIGURE].stat().st_size > 10_000
    text = out[TABLE].read_text()
    assert text.count("| 8 | ci | float64 | 1 |") == 1  # ci asked for 2 flew 1: one point
    assert "| 16 | relay | float64 | 1 | 6,230 | 1.940 | 1.00 | 17.0% |" in text
    bad = tmp_path / "bad.csv"
    bad.write_text("cell,bytes_per_s_per_follower\n0,1\n")
    with pytest.raises(BudgetStudyError, match="needs the columns fleet.uavs"):
        budget_report(bad)
    scale = tmp_path / "scale.csv"
    scale.write_text("topology,n,rule,rounds,bound\nring,8,icf,3,1.0\n")
    assert not is_budget_table(scale)


@pytest.mark.parametrize("rule, capacity", [("icf", 110_000), ("relay", 300_000),
                                            ("lagsum", 110_000)])
def test_every_round_rule_fitted_to_a_tight_radio_is_in_time(rule, capacity):
    """A channel shared by neighbourhoods of 3 on which three rounds' slots are too short
    for the largest message (icf, lagsum: a 136-byte final; relay: a 352-byte round of
    two steps of every follower's observations) and two rounds' are not: the fitted
    fleet's messages all arrive in time, the asked-for three's do not (sizes from each
    rule's wire layout)."""
    radio = f'[radio]\ncapacity_bps = {capacity}\nshare = "neighbours"'
    fdi = '' if rule == "icf" else '\n[fdi]\nsensor_test = "prediction"'
    fitted = scenario(radio, rule=rule, budget='budget = "radio"' + fdi)
    asked = scenario(radio, rule=rule, budget=fdi)
    assert fitted.budget is not None and fitted.budget.fits
    assert fitted.fusion.rounds == 2 and asked.fusion.rounds == 3
    good, bad = evaluate(fitted, 2, 1)["radio"], evaluate(asked, 2, 1)["radio"]
    assert good["late"] == good["queue_drops"] == 0 and good["messages"] == 2 * 8 * 20 * 3
    if rule != "relay":  # relay is sized by its full window, which its messages rarely
        assert bad["late"] + bad["queue_drops"] > 0  # fill: its three rounds may fit
