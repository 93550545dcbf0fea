"""The browser view: its pure parts (view state, replay, requests), the server, a real browser.

The pure parts are driven with schema-valid messages; the server is started in
replay mode on a recorded run and read over a real WebSocket; the browser test
flies a real fleet with a real mosquitto and drives headless Chromium: eight
followers on the page, a CN injected from the page drawn as a cut link and
flagged, no request leaving loopback, and a screenshot for the README.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fleettrack.telemetry.topics import (
    VERDICT_KINDS,
    Topics,
    ack_payload,
    encode,
    load_schema,
    state_dict,
    state_payload,
    status_payload,
    truth_payload,
    validate,
    verdict_entry,
)
from fleettrack.web.commands import RequestError, describe, fault_command, replay_request
from fleettrack.web.replay import ReplayClock, Timeline
from fleettrack.web.view import CHI2_2D_95, FleetView, ellipse95, nees2
from tests.web_helpers import need_browser_and_broker
from tools.inject import command_from_words

T = Topics("default")
ROOT = Path(__file__).resolve().parents[1]


def _state(uav: int, t_s: float, x: list[float], P: Any = None, **kw: Any) -> bytes:
    P = np.diag([1.0, 4.0, 0.1, 0.1]) if P is None else P
    link = kw.pop("link", {uav % 8 + 1: {"age_s": 0.1, "loss": 0.0}})
    return encode(state_payload(uav=uav, seq=int(t_s * 10), t_s=t_s, x=x, P=P, link=link,
                                sent_unix_s=1000.0 + t_s, **kw))


def _truth(t_s: float, e: float, n: float, v: tuple[float, float] = (8.0, 6.0)) -> bytes:
    return encode(truth_payload(t_s=t_s, x_m=[e, n], v_mps=list(v)))


# --------------------------------------------------------------------------- the math


def test_ellipse95_matches_the_eigen_decomposition() -> None:
    rng = np.random.default_rng(7)
    for _ in range(50):
        A = rng.normal(size=(2, 2))
        P = A @ A.T + 0.01 * np.eye(2)
        a, b, angle = ellipse95(P.tolist())
        w, V = np.linalg.eigh(P)
        assert a == pytest.approx(math.sqrt(CHI2_2D_95 * w[1]), rel=1e-9)
        assert b == pytest.approx(math.sqrt(CHI2_2D_95 * w[0]), rel=1e-9)
        major = np.array([math.cos(angle), math.sin(angle)])
        assert abs(major @ V[:, 1]) == pytest.approx(1.0, abs=1e-9)  # along the big axis


def test_nees_is_the_mahalanobis_distance_per_dimension() -> None:
    P = [[4.0, 1.0], [1.0, 2.0]]
    e = (1.5, -0.5)
    want = float(np.array(e) @ np.linalg.inv(np.array(P)) @ np.array(e)) / 2
    assert nees2(e, P) == pytest.approx(want, rel=1e-12)
    assert nees2(e, [[1.0, 1.0], [1.0, 1.0]]) is None  # singular: no NEES


# --------------------------------------------------------------------------- the view


def _mutations(obj: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """A copy of a state with one random field replaced by a random, often wrong, value."""
    import copy

    out = copy.deepcopy(obj)
    junk = [None, True, -1, 0, 1, 256, 1.5, float("nan"), "x", "3", [], [1.0], [1, 2, 3],
            {}, {"a": 1}, [[1.0]], list(range(17)), -0.5, 2.0, *VERDICT_KINDS, "bias"]
    paths = [("v",), ("uav",), ("seq",), ("t_s",), ("sent_unix_s",), ("x",), ("P",),
             ("P", 0), ("P", 0, 1), ("x", 2), ("fdi",), ("fdi", 0), ("fdi", 0, "kind"),
             ("fdi", 0, "subject"), ("fdi", 0, "peer"), ("fdi", 0, "since_t_s"),
             ("fdi", 0, "extra"), ("heard",), ("heard", 0), ("link",), ("link", "2"),
             ("link", "2", "age_s"), ("link", "2", "loss"), ("link", "2", "snr"),
             ("link", "x"), ("link", "1234"), ("counters",), ("counters", "obs_rx"),
             ("pos_m",), ("slot_m",), ("slot_m", 1), ("extra",)]
    path = paths[rng.integers(len(paths))]
    value = junk[rng.integers(len(junk))]
    target = out
    for key in path[:-1]:
        target = target[key]
    if rng.random() < 0.1 and path[-1] in target and isinstance(target, dict):
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return out


def test_the_quick_state_check_is_the_schema() -> None:
    """Oracle: `state_ok` accepts exactly what `validate("state", ...)` accepts."""
    from fleettrack.telemetry.topics import PayloadError
    from fleettrack.web.checks import state_ok

    base = json.loads(_state(3, 1.0, [1, 2, 3, 4], fdi=[verdict_entry("cn", 3, 2, 0.5)],
                             heard=[4], pos_m=[1.0, 2.0], slot_m=[3.0, 4.0],
                             link={2: {"age_s": 0.1, "loss": 0.5}, 4: {"age_s": 0.0}},
                             counters={"obs_rx": 3}))
    assert state_ok(base)
    rng = np.random.default_rng(19)
    accepted = rejected = 0
    for _ in range(3000):
        obj = _mutations(base, rng)
        try:
            validate("state", obj)
            want = True
        except PayloadError:
            want = False
        assert state_ok(obj) is want, obj
        accepted, rejected = accepted + want, rejected + (not want)
    assert accepted > 300 and rejected > 1000  # both sides were exercised
    for kind in VERDICT_KINDS:  # every verdict kind a follower can publish, "track" included
        obj = {**base, "fdi": [verdict_entry(kind, 3, 0, 0.5)]}
        validate("state", obj)
        assert state_ok(obj), kind


def test_the_state_builder_names_the_schemas_fields() -> None:
    """`state_dict` (what `state_payload` and the bridge send) has the schema's fields, and
    leaves out only the ones the schema does not require."""
    import inspect

    state = load_schema()["$defs"]["state"]
    params = inspect.signature(state_dict).parameters
    optional = {n for n, p in params.items() if p.default is None}
    assert {"v", *params} == set(state["properties"])
    assert {"v", *params} - optional == set(state["required"])
    fields = {n: [1.0] if n.endswith("_m") else 1 for n in optional}
    assert set(state_dict(**{n: None for n in params if n not in optional}, **fields)) == \
        set(state["properties"])


def test_view_scores_estimates_against_the_truth_and_marks_faults() -> None:
    v = FleetView(T)
    v.apply(T.sim_status, encode(status_payload(True, "sim")), 0.0)
    v.apply(T.sim_truth, _truth(1.0, 10.0, 20.0), 0.0)
    # the estimate is 0.1 s after the truth sample: the truth is moved on by its velocity
    v.apply(T.uav_state(3), _state(3, 1.1, [10.8 + 3.0, 20.6 + 4.0, 8, 6],
                                   pos_m=[40.0, 20.0], slot_m=[41.0, 21.0]), 5.0)
    f = v.followers[3]
    assert f.err_m == pytest.approx(5.0)
    assert f.nees == pytest.approx((9 / 1 + 16 / 4) / 2)
    v.apply(T.uav_state(3), _state(3, 1.2, [11.6, 21.2, 8, 6]), 5.1)
    assert f.rmse_m == pytest.approx(math.sqrt(25 / 2))
    assert (f.pos_m, f.slot_m) == (None, None)  # the newest state had none
    # faults: the simulator cuts 3-4, FDI flags it, 5 loses its sensor and isolates it
    v.apply(T.sim_faults, encode({"v": 1, "t_s": 2.0, "active": [
        {"kind": "cn", "uav": 4, "peer": 3}, {"kind": "bias", "uav": 5, "x": 10.0, "y": 0.0}]}),
        6.0)
    v.apply(T.uav_state(4), _state(4, 2.0, [0, 0, 0, 0], link={3: {}, 5: {}},
                                   fdi=[verdict_entry("cn", 4, 3, 1.9)]), 6.0)
    v.apply(T.uav_state(5), _state(5, 2.0, [0, 0, 0, 0], link={4: {}, 6: {}},
                                   fdi=[verdict_entry("sensor", 5, 0, 1.9)]), 6.0)
    links = {(lk["a"], lk["b"]): lk for lk in v.links()}
    assert links[(3, 4)]["cut"] and links[(3, 4)]["flagged"]
    assert not links[(4, 5)]["cut"] and not links[(4, 5)]["flagged"]
    assert v.fault_marks() == {4: ["CN 4-3"], 5: ["SENSOR isolated"]}


def test_frames_carry_what_changed_and_a_snapshot_everything() -> None:
    v = FleetView(T)
    for uav in (1, 2):
        v.apply(T.uav_state(uav), _state(uav, 0.1, [0, 0, 0, 0]), 1.0)
    first = v.frame(1.0)
    assert [u["uav"] for u in first["uavs"]] == [1, 2] and "faults" in first
    v.apply(T.uav_state(2), _state(2, 0.2, [0, 0, 0, 0]), 1.1)
    second = v.frame(1.1)
    assert [u["uav"] for u in second["uavs"]] == [2]
    assert "faults" not in second  # nothing of the slow part changed
    assert not v.dirty and v.frame(1.2)["uavs"] == []
    snap = v.snapshot(1.3)
    assert snap["full"] and snap["reset"] and [u["uav"] for u in snap["uavs"]] == [1, 2]
    json.dumps(snap, allow_nan=False)
    # bad input is counted, never raised
    assert not v.apply(T.uav_state(1), b"{not json", 2.0)
    assert not v.apply(T.uav_state(1), b'{"v": 1}', 2.0)
    assert not v.apply("elsewhere/uav/1/state", _state(1, 1.0, [0, 0, 0, 0]), 2.0)
    assert v.bad_messages == 2


def test_frames_a_page_has_not_taken_merge_into_one() -> None:
    from fleettrack.web.view import merge_frames

    v = FleetView(T)
    v.apply(T.sim_truth, _truth(1.0, 0, 0), 0.0)
    v.apply(T.uav_state(1), _state(1, 1.0, [1, 0, 0, 0]), 0.0)
    a = v.frame(0.0)
    v.apply(T.sim_truth, _truth(1.1, 0.8, 0.6), 0.1)
    v.apply(T.uav_state(1), _state(1, 1.1, [0.8, 1.6, 0, 0]), 0.1)
    v.apply(T.uav_state(2), _state(2, 1.1, [0.8, 0.6, 0, 0]), 0.1)
    b = v.frame(0.1)
    m = merge_frames(a, b)
    assert [u["uav"] for u in m["uavs"]] == [1, 2]
    assert m["uavs"][0]["x"] == [0.8, 1.6]  # the newer state
    assert [p[0] for p in m["uavs"][0]["series"]] == [1.0, 1.1]  # both errors
    assert [p[0] for p in m["truth"]] == [1.0, 1.1]
    assert "faults" in m  # the older frame's slow part stays when the newer has none
    assert merge_frames(None, b) is b
    v.mark_reset()
    c = v.frame(0.2)
    assert merge_frames(m, c) is c  # a reset replaces what the page had not taken


def test_a_new_run_restarts_the_scores_and_says_so() -> None:
    v = FleetView(T)
    v.apply(T.sim_truth, _truth(50.0, 0, 0, (0, 0)), 0.0)
    v.apply(T.uav_state(1), _state(1, 50.0, [1, 0, 0, 0]), 0.0)
    assert v.followers[1].n_scored == 1
    v.apply(T.sim_status, encode(status_payload(False, "sim")), 1.0)
    v.apply(T.sim_status, encode(status_payload(True, "sim")), 2.0)
    v.apply(T.sim_truth, _truth(0.1, 0, 0, (0, 0)), 2.1)
    assert v.followers[1].n_scored == 0 and len(v.truth) == 1
    texts = [text for _, text in v.notices]
    assert "simulator offline" in texts and "simulator online" in texts
    assert any("restarted" in text for text in texts)
    assert v.frame(2.2)["reset"]


def test_broker_changes_are_told() -> None:
    v = FleetView(T)
    v.set_broker(False, 0.0, "refused")
    v.set_broker(True, 1.0)
    v.set_broker(True, 1.5)  # no change: nothing new
    v.set_broker(False, 2.0)
    v.set_broker(True, 3.0)
    assert [t for _, t in v.notices] == ["connecting to the broker (refused)", "broker connected",
                                         "broker connection lost, reconnecting",
                                         "broker connection back"]


def test_a_command_is_acknowledged_then_flagged_or_expires() -> None:
    v = FleetView(T)
    cmd = fault_command({"action": "inject", "kind": "loc", "uav": 2}, command_id="abc")
    v.command_sent(cmd, describe(cmd), 10.0)
    v.apply(T.sim_ack, encode(ack_payload("other", True)), 10.1)  # not ours
    assert v.commands["abc"].ack_unix_s is None
    v.apply(T.sim_ack, encode(ack_payload("abc", True)), 10.2)
    v.apply(T.uav_state(2), _state(2, 5.0, [0, 0, 0, 0], fdi=[verdict_entry("cn", 2, 3)]), 10.5)
    assert v.commands["abc"].flagged_unix_s is None  # a CN is not the LOC we injected
    v.apply(T.uav_state(2), _state(2, 5.1, [0, 0, 0, 0], fdi=[verdict_entry("loc", 2)]), 10.9)
    c = v.commands["abc"].as_dict()
    assert (c["ok"], c["ack"], c["flagged"]) == (True, 10.2, 10.9)
    lost = fault_command({"action": "inject", "kind": "cn", "uav": 2, "peer": 3}, "def")
    v.command_sent(lost, describe(lost), 20.0)
    assert not v.expire_commands(24.0, 5.0)
    assert v.expire_commands(25.5, 5.0)
    assert v.commands["def"].ok is False and "no acknowledgement" in v.commands["def"].error


# --------------------------------------------------------------------------- requests


@pytest.mark.parametrize(("request_", "words", "options"), [
    ({"kind": "loc", "uav": 5}, ["loc", "5"], {}),
    ({"kind": "cn", "uav": "3", "peer": 4}, ["cn", "3", "4"], {}),
    ({"kind": "bias", "uav": 2, "x": "10"}, ["bias", "2"], {"x": 10.0}),
    ({"action": "clear", "kind": "all"}, ["clear", "all"], {}),
    ({"action": "clear", "kind": "cn", "uav": 3, "peer": 4}, ["clear", "cn", "3", "4"], {}),
])
def test_page_requests_are_the_clis_commands(request_: dict, words: list[str],
                                             options: dict) -> None:
    page = fault_command(request_, command_id="same")
    cli = command_from_words(words, command_id="same", **options)
    assert page.to_payload() == cli.to_payload()


@pytest.mark.parametrize(("request_", "field"), [
    ({"kind": "cn", "uav": 3}, "peer"),
    ({"kind": "loc", "uav": "five"}, "uav"),
    ({"kind": "bias", "uav": 2}, "x"),
    ({"kind": "meteor", "uav": 2}, "kind"),
    ({"kind": "loc", "uav": 2.5}, "uav"),
])
def test_bad_page_requests_say_what_to_fix(request_: dict, field: str) -> None:
    with pytest.raises(RequestError, match=field):
        fault_command(request_)


def test_replay_requests() -> None:
    assert replay_request({"action": "seek", "value": "12.5"}).value == 12.5
    for bad in ({"action": "rewind"}, {"action": "speed"}, {"action": "speed", "value": 0},
                {"action": "seek", "value": "nan"}):
        with pytest.raises(RequestError):
            replay_request(bad)


# --------------------------------------------------------------------------- replay


def test_replay_clock_plays_pauses_speeds_and_seeks() -> None:
    c = ReplayClock(t_end_s=10.0)
    assert c.advance(100.0) == (0.0, 0.0, False)  # paused
    c.play(100.0)
    assert c.advance(101.0) == (0.0, 1.0, False)
    c.set_speed(4.0)
    assert c.advance(101.5) == (1.0, 3.0, False)
    c.pause()
    assert c.advance(110.0) == (3.0, 3.0, False)
    c.seek(8.0)  # forwards: the skipped part is played
    assert c.advance(110.0) == (3.0, 8.0, False)
    c.seek(2.0)  # backwards: start over
    assert c.advance(110.0) == (-1.0, 2.0, True)
    c.play(110.0)
    assert c.advance(120.0)[1] == 10.0 and not c.playing  # stops at the end
    c.play(121.0)  # from the end: again from the start
    assert c.advance(121.0) == (-1.0, 0.0, True)


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.fleet_helpers import fly_short_run

    return fly_short_run(tmp_path_factory)


@pytest.mark.fleet
def test_timeline_replays_the_recorded_run_into_the_view(short_run: Path) -> None:
    from fleettrack.evaluation.runlog import load_run

    run = load_run(short_run)
    timeline = Timeline(run)
    messages = timeline.between(-1.0, timeline.t_end_s)
    assert [m[0] for m in messages] == sorted(m[0] for m in messages)
    for _t, name, _uav, obj in messages:
        validate(name, obj)
    # pieces played one after another give the same messages as the whole
    cuts = [-1.0, 3.05, 3.05, 10.0, 17.3, timeline.t_end_s]
    pieces = [m for a, b in zip(cuts, cuts[1:], strict=False) for m in timeline.between(a, b)]
    assert len(pieces) == len(messages)
    view = FleetView(T)
    for _t, name, uav, obj in messages:
        view.apply_message(name, uav, obj, 0.0)
    assert sorted(view.followers) == list(range(1, 9))
    # the paper run's CN 3-4 and LOC 5 (from 20 s) are cut, flagged and marked
    links = {(lk["a"], lk["b"]): lk for lk in view.links()}
    assert links[(3, 4)]["cut"] and links[(3, 4)]["flagged"]
    assert "LOC" in view.fault_marks()[5]
    # the view's RMSE so far is the recorded error's, on the view's 10 Hz samples
    for i in range(8):
        err = np.hypot(*(run.est_x[:, i, :2] - run.truth[:, :2]).T)
        want = math.sqrt(np.nanmean(err[timeline.stride - 1::timeline.stride] ** 2))
        assert view.followers[i + 1].rmse_m == pytest.approx(want, rel=1e-6)


@pytest.mark.fleet
def test_server_replays_over_a_websocket(short_run: Path) -> None:
    import aiohttp

    from fleettrack.evaluation.runlog import load_run
    from fleettrack.web.server import WebConfig, WebServer

    server = WebServer(WebConfig(port=0, mqtt_url=None, timeline=Timeline(load_run(short_run)),
                                 replay_speed=20.0))

    async def main() -> dict[str, Any]:
        ready = asyncio.Event()
        seen: dict[str, Any] = {"uavs": set(), "frames": 0}
        async with asyncio.TaskGroup() as tg:
            task = tg.create_task(server.run(lambda _port: ready.set()))
            async with asyncio.timeout(10):
                await ready.wait()
            base = f"http://127.0.0.1:{server.port}"
            async with aiohttp.ClientSession() as http:
                for path, kind in (("/", "text/html"), ("/app.js", "text/javascript"),
                                   ("/style.css", "text/css")):
                    async with http.get(base + path) as r:
                        assert r.status == 200 and r.content_type == kind
                token = await _page_token(http, base)
                async with http.ws_connect(f"{base}/ws?token={token}") as ws:
                    hello = await ws.receive_json()
                    assert hello["mode"] == "replay"
                    await ws.send_json({"type": "inject", "kind": "loc", "uav": 1})
                    async with asyncio.timeout(20):
                        async for msg in ws:
                            obj = json.loads(msg.data)
                            if obj["type"] == "error":
                                seen["error"] = obj["text"]
                                continue
                            await ws.send_json({"type": "ready"})  # as the page, once drawn
                            seen["frames"] += 1
                            seen["uavs"] |= {u["uav"] for u in obj["uavs"]}
                            seen["replay"] = obj.get("replay", seen.get("replay"))
                            if seen["replay"]["t"] > 5.0 and len(seen["uavs"]) == 8:
                                break
                    await ws.send_json({"type": "replay", "action": "seek", "value": 1.0})
                    async with asyncio.timeout(10):
                        async for msg in ws:
                            obj = json.loads(msg.data)
                            await ws.send_json({"type": "ready"})
                            if obj.get("reset"):
                                seen["reset_t"] = obj["replay"]["t"]
                                break
            task.cancel()
        return seen

    seen = asyncio.run(main())
    assert seen["uavs"] == set(range(1, 9))
    assert "replay" in seen["error"]  # fault buttons refused in a replay, with the reason
    assert 1.0 <= seen["reset_t"] < 5.0  # back to 1 s (then playing on at 20x)


async def _page_token(http: Any, base: str) -> str:
    from tests.web_helpers import page_token

    async with http.get(base + "/") as r:
        return page_token(await r.text())


# --------------------------------------------------------------------------- a real browser



HANG_S = 40.0
"""Bound on each wait of the browser test: a guard against hanging, not a speed goal
(the speeds are bench_web's; on a loaded machine an ack has taken 8 s)."""


def _until(pred: Any, timeout_s: float, what: str, driver: Any = None) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.1)
    page = ""
    if driver is not None:  # what the page said, for the failure message
        page = driver.execute_script("return document.body.innerText.slice(0, 3000)")
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}\n{page}")


@pytest.mark.fleet
@pytest.mark.timeout(240)
def test_the_page_in_a_real_browser_against_a_live_fleet(tmp_path: Path) -> None:
    """8 followers on the page; CN 6-7 injected from the page: acknowledged, drawn as a cut
    link, flagged in the verdicts; nothing requested off loopback; a screenshot."""
    need_browser_and_broker()
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    from fleettrack.launcher import Fleet
    from fleettrack.telemetry.broker import MosquittoProcess
    from tests.fleet_helpers import fleet_spec
    from tests.web_helpers import WebProcess, chromium, off_loopback, requested_urls

    out = tmp_path / "run"
    with MosquittoProcess() as broker, \
            WebProcess(["--mqtt", broker.url], tmp_path / "web.log") as web:
        url = web.wait_ready()
        spec = dataclasses.replace(
            fleet_spec(out, ROOT / "scenarios" / "nominal.toml", duration_s=150.0, speed=2.0),
            mqtt_url=broker.url)
        fleet = Fleet(spec)
        fleet.start()
        try:
            with chromium() as driver:
                driver.get(url)
                rows = "#followers tbody tr"
                _until(lambda: len(driver.find_elements(By.CSS_SELECTOR, rows)) == 8, 60,
                       "8 followers on the page")
                _until(lambda: driver.execute_script(
                    "return [...ftState.uavs.values()].every(u => u.pos && u.slot && u.rmse)"),
                    30, "positions, slots and scores of every follower")
                _until(lambda: len(driver.find_elements(By.CSS_SELECTOR, "ellipse.ell")) == 8, 5,
                       "8 ellipses")
                assert len(driver.find_elements(By.CSS_SELECTOR, "g.follower")) == 8
                assert len(driver.find_elements(By.CSS_SELECTOR, "rect.slot")) == 8
                assert not driver.find_elements(By.CSS_SELECTOR, ".link.cut")
                Select(driver.find_element(By.ID, "f-uav")).select_by_visible_text("6")
                Select(driver.find_element(By.ID, "f-peer")).select_by_visible_text("7")
                driver.find_element(By.ID, "btn-cn").click()
                # the page redraws many times a second: read it in one script, not by handles
                ack = _until(lambda: driver.execute_script(
                    "return [...document.querySelectorAll('#cmdlog li.acked')]"
                    ".map(li => li.textContent)"), HANG_S, "the acknowledgement", driver)
                assert "inject CN 6-7: acknowledged in" in ack[0]
                _until(lambda: driver.execute_script(
                    "return document.querySelectorAll(\".link.cut[data-a='6'][data-b='7']\")"
                    ".length"), HANG_S, "the cut link 6-7 drawn")
                assert len(driver.find_elements(By.CSS_SELECTOR, ".link.cut")) == 1
                verdicts = _until(lambda: driver.execute_script(
                    "return [...document.querySelectorAll('#followers td.verdicts')]"
                    ".map(td => td.textContent).filter(t => t.includes('CN'))"), HANG_S,
                    "the CN verdict in the table")
                assert set(verdicts) <= {"CN 6-7", "CN 7-6"}, verdicts
                _until(lambda: "flagged in" in driver.execute_script(
                    "return document.getElementById('cmdlog').textContent"), HANG_S,
                    "the command flagged")
                time.sleep(1.0)  # a little more of the error series for the picture
                driver.save_screenshot(str(tmp_path / "web.png"))
                if os.environ.get("FLEETTRACK_SCREENSHOT"):  # refresh the README's picture
                    driver.save_screenshot(str(ROOT / "docs" / "web.png"))
                assert (tmp_path / "web.png").stat().st_size > 10_000
                urls = requested_urls(driver)
                assert any(u.startswith("ws://127.0.0.1") for u in urls), urls
                assert off_loopback(urls) == []
                errors = driver.execute_script("return ftStats.errors")
                assert errors == []
        finally:
            fleet.stop()


@pytest.mark.io
def test_the_server_tells_the_page_when_the_broker_goes_and_comes_back() -> None:
    """A real mosquitto stopped and started on the same port: the view says so, and a
    state published after the restart reaches it (the MQTT client reconnected by itself)."""
    from fleettrack.telemetry.broker import MosquittoProcess, find_mosquitto
    from fleettrack.telemetry.mqtt import TelemetryClient
    from fleettrack.web.server import WebConfig, WebServer

    if find_mosquitto() is None:
        if os.environ.get("CI"):
            pytest.fail("mosquitto missing but CI is set")
        pytest.skip("mosquitto not installed")

    async def until(pred: Any, what: str, timeout_s: float = 15.0) -> None:
        try:
            async with asyncio.timeout(timeout_s):
                while not pred():
                    await asyncio.sleep(0.02)
        except TimeoutError:
            raise AssertionError(f"timed out waiting for {what}") from None

    with MosquittoProcess() as broker:
        server = WebServer(WebConfig(port=0, mqtt_url=broker.url))
        texts = lambda: [t for _, t in server.view.notices]  # noqa: E731

        async def main() -> None:
            async with asyncio.TaskGroup() as tg:
                task = tg.create_task(server.run())
                await until(lambda: server.view.broker, "the first connection")
                await asyncio.to_thread(broker.stop)
                await until(lambda: any(t.startswith("broker connection lost, reconnecting")
                                        for t in texts()), "the lost notice")
                await asyncio.to_thread(broker.start)
                await until(lambda: "broker connection back" in texts(), "the back notice")
                pub = TelemetryClient(broker.url, "test-pub", timeout_s=3.0)
                runner = tg.create_task(pub.run())
                await until(lambda: pub.connected, "the publisher")
                pub.publish(T.uav_state(4), _state(4, 1.0, [0, 0, 0, 0]))
                await until(lambda: 4 in server.view.followers, "a state after the restart")
                runner.cancel()
                task.cancel()

        asyncio.run(main())


def _need_browser() -> None:
    from tests.web_helpers import browser_paths

    if browser_paths() is None:
        if os.environ.get("CI"):
            pytest.fail("chromium and chromium-driver missing but CI is set (.ci/run installs "
                        "them)")
        pytest.skip("chromium and chromium-driver not installed")


@pytest.mark.fleet
@pytest.mark.timeout(240)
def test_the_replay_view_in_a_real_browser(short_run: Path, tmp_path: Path) -> None:
    """`fleettrack web --tlog RUN.tlog --paused` on a recorded 25 s fleet run: the page
    shows it as a replay with the eight followers and their estimates; the time shown
    stands while paused, moves on play (faster at a higher speed), and jumps to where
    the slider is put, forwards and back, with the followers' estimates of that time."""
    _need_browser()
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    from fleettrack.evaluation.runlog import load_run
    from tests.web_helpers import WebProcess, chromium, off_loopback, requested_urls

    t_end = float(load_run(short_run).t_s[-1])
    with WebProcess(["--tlog", str(short_run), "--paused"], tmp_path / "web.log") as web, \
            chromium() as driver:
        driver.get(web.wait_ready())

        def shown() -> tuple[float, float, bool]:
            """(time, end, paused) as the replay bar shows them."""
            text = driver.find_element(By.ID, "rp-time").text
            now, _, rest = text.partition(" / ")
            return float(now), float(rest.split()[0]), "(paused)" in rest

        def estimates() -> list[tuple[int, float]]:
            return driver.execute_script(
                "return [...ftState.uavs.values()].filter(u => u.x && u.t !== null)"
                ".map(u => [u.uav, u.t])")

        def last_truth_t() -> float | None:
            return driver.execute_script(
                "return ftState.truth.length ? ftState.truth[ftState.truth.length - 1][0] "
                ": null")

        def seek(t_s: float) -> None:  # the slider moved and let go, as a user does
            driver.execute_script(
                "const s = document.getElementById('rp-slider'); s.value = arguments[0];"
                "s.dispatchEvent(new Event('change'));", f"{t_s:.1f}")

        _until(lambda: driver.find_element(By.ID, "replaybar").is_displayed(), HANG_S,
               "the replay bar", driver)
        assert driver.find_element(By.ID, "mode").text == "replay"
        assert not driver.find_element(By.ID, "btn-cn").is_enabled()  # no faults in a replay
        _until(lambda: shown()[1] > 0, HANG_S, "the run's length", driver)
        assert shown() == (0.0, pytest.approx(t_end, abs=0.05), True)
        time.sleep(1.0)  # paused: a second later, still at 0
        assert shown()[0] == 0.0 and estimates() == []

        # play at 1x: the time moves with the wall clock; the followers and estimates come
        driver.find_element(By.ID, "rp-play").click()
        _until(lambda: len(driver.find_elements(By.CSS_SELECTOR, "#followers tbody tr")) == 8,
               HANG_S, "8 followers on the page", driver)
        _until(lambda: len(estimates()) == 8, HANG_S, "8 estimates", driver)
        _until(lambda: len(driver.find_elements(By.CSS_SELECTOR, "ellipse.ell")) == 8, HANG_S,
               "8 covariance ellipses", driver)
        assert len(driver.find_elements(By.CSS_SELECTOR, "path.est")) == 8
        t0, w0 = shown()[0], time.monotonic()
        # (spans of seconds: a page on a loaded machine may show the time a frame late)
        _until(lambda: shown()[0] >= t0 + 2.0, HANG_S, "the time moving on play", driver)
        t1, w1 = shown()[0], time.monotonic()
        rate1 = (t1 - t0) / (w1 - w0)
        assert not shown()[2] and 0.4 < rate1 < 1.6, (t0, t1, w1 - w0)

        # speed 5x: the time shown moves about five times as fast
        Select(driver.find_element(By.ID, "rp-speed")).select_by_visible_text("5")
        _until(lambda: driver.execute_script("return ftState.replay.speed") == 5.0, HANG_S,
               "the speed taken", driver)
        t2, w2 = shown()[0], time.monotonic()
        _until(lambda: shown()[0] >= t2 + 5.0, HANG_S, "the time moving at 5x", driver)
        t3, w3 = shown()[0], time.monotonic()
        rate5 = (t3 - t2) / (w3 - w2)
        assert rate5 > 2.5 * rate1, (rate1, rate5)
        print(f"replay rate shown: {rate1:.2f} s/s at 1x, {rate5:.2f} s/s at 5x")
        assert t3 < t_end - 1.0, (t2, t3)  # measured before the end stopped it

        # back to 1x (a click can take a second to land on a loaded machine), then pause:
        # the time stands
        Select(driver.find_element(By.ID, "rp-speed")).select_by_visible_text("1")
        _until(lambda: driver.execute_script("return ftState.replay.speed") == 1.0, HANG_S,
               "the speed back at 1x", driver)
        driver.find_element(By.ID, "rp-pause").click()
        _until(lambda: shown()[2], HANG_S, "paused", driver)
        t_paused = shown()[0]
        assert t_paused < t_end - 0.5  # stopped by the pause, not by the end of the run
        time.sleep(1.0)
        assert shown() == (t_paused, pytest.approx(t_end, abs=0.05), True)

        # the slider: forwards to 20 s, then back to 5 s; the view is of that time
        for target in (20.0, 5.0):
            seek(target)
            _until(lambda target=target: abs(shown()[0] - target) < 0.05, HANG_S,
                   f"the time at {target:g} s", driver)
            _until(lambda target=target: len(estimates()) == 8 and all(
                target - 0.5 <= t <= target + 1e-6 for _, t in estimates()), HANG_S,
                f"the estimates of {target:g} s", driver)
            assert last_truth_t() == pytest.approx(target, abs=0.1)
            assert shown()[2]  # still paused
        # and played on from there
        driver.find_element(By.ID, "rp-play").click()
        _until(lambda: shown()[0] > 5.5, HANG_S, "playing on from 5 s", driver)
        assert driver.execute_script("return ftStats.errors") == []
        assert off_loopback(requested_urls(driver)) == []
