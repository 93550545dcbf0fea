"""The fleet on the telemetry bus: real processes, a real mosquitto, a real subscriber.

A ground subscriber watches a short paper run: state from every follower,
FDI events, truth, retained statuses; a live ``fleettrack inject loc 2`` lands
in the tlog and is scored like a scheduled fault; a companion killed with
SIGKILL shows offline through its last will. Then the same run flown without
MQTT, with MQTT, and with the broker stopped and restarted mid-run must give
the same tracking figures: MQTT is the ground's view, never the flight path.

Needs the mosquitto binary: skipped without it unless CI is set (then it fails).
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from fleettrack import cli
from fleettrack.core.follower import Follower
from fleettrack.core.types import FINAL_STAGE, Estimate, FaultKind, Verdict, VerdictState
from fleettrack.evaluation.montecarlo import evaluate
from fleettrack.evaluation.runlog import load_run, score_run
from fleettrack.launcher import Fleet, FleetSpec
from fleettrack.mavlink.codec import CodecCounters
from fleettrack.scenario import Scenario, load_scenario
from fleettrack.telemetry.bridge import CompanionTelemetry
from fleettrack.telemetry.broker import MosquittoProcess, find_mosquitto
from fleettrack.telemetry.mqtt import Received, TelemetryClient
from fleettrack.telemetry.topics import (
    PayloadError,
    Topics,
    encode,
    parse_topic,
    state_payload,
    validate,
    verdict_entry,
)
from fleettrack.tlog.reader import iter_tlog
from tests.fleet_helpers import PAPER, fleet_spec

pytestmark = pytest.mark.timeout(150)

T = Topics("default")
FAST = {"backoff_initial_s": 0.05, "backoff_max_s": 0.3, "timeout_s": 3.0}
UAVS = range(1, 9)
KILLED = 7


def _need_mosquitto() -> None:
    if find_mosquitto() is None:
        if os.environ.get("CI"):
            pytest.fail("mosquitto binary missing but CI is set (apt-get install mosquitto)")
        pytest.skip("mosquitto binary not installed")


class Bus:
    """A ground subscriber to everything of the fleet; every payload is schema-checked."""

    def __init__(self, url: str) -> None:
        self.client = TelemetryClient(url, "test-ground", on_message=self._on, **FAST)
        self.client.subscribe(T.everything, qos=1)
        self.got: dict[tuple[str, int | None], list[dict[str, Any]]] = collections.defaultdict(
            list)
        self.bad: list[str] = []

    def _on(self, m: Received) -> None:
        # json only here (the fleet shares these CPUs); the schema check is in `check()`
        ref = parse_topic(T, m.topic)
        if ref is None:
            self.bad.append(m.topic)
            return
        self.got[(ref.message, ref.uav)].append(json.loads(m.payload))

    def check(self) -> None:
        """Every payload received fits the v1 schema."""
        for (message, _uav), objs in self.got.items():
            for obj in objs:
                try:
                    validate(message, obj)
                except PayloadError as exc:
                    self.bad.append(f"{message}: {exc}")
        assert not self.bad, self.bad[:5]

    def truth_t(self) -> float:
        truths = self.got.get(("truth", None))
        return truths[-1]["t_s"] if truths else -1.0

    def events(self, uav: int, kind: str, event: str = "detected") -> list[dict[str, Any]]:
        return [e for e in self.got.get(("event", uav), []) if (e["kind"], e["event"]) ==
                (kind, event)]

    def status(self, uav: int | None) -> dict[str, Any] | None:
        s = self.got.get(("status", uav))
        return s[-1] if s else None

    async def until(self, pred: Callable[[], bool], timeout_s: float, what: str) -> None:
        try:
            async with asyncio.timeout(timeout_s):
                while not pred():
                    await asyncio.sleep(0.01)
        except TimeoutError:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}") from None


async def _fly_watched(spec: FleetSpec, url: str,
                       during: Callable[[Bus, Fleet], Any] | None = None,
                       ) -> tuple[Bus, dict[str, int | None]]:
    """Fly `spec` with a ground subscriber on `url`; `during(bus, fleet)` runs mid-flight."""
    bus = Bus(url)
    fleet = Fleet(spec)
    codes: dict[str, int | None] = {}
    try:
        async with asyncio.TaskGroup() as tg:
            sub = tg.create_task(bus.client.run(), name="ground")
            async with asyncio.timeout(10):
                await bus.client.wait_connected()
            fleet.start()
            flying = tg.create_task(asyncio.to_thread(fleet.wait, None, 100.0), name="fleet")
            if during is not None:
                await during(bus, fleet)
            assert await flying == 0, "the simulator failed; see sim.log"
            codes = await asyncio.to_thread(fleet.stop)
            # everyone still alive said goodbye: retained offline, reason shutdown (a wait
            # that ends when they are in: nine processes' exits and, after a broker restart,
            # this client's reconnect, on a machine that may be loaded)
            await bus.until(lambda: all((bus.status(u) or {}).get("status") == "offline"
                                        for u in [*UAVS, None]), 30, "offline statuses")
            sub.cancel()
    finally:
        fleet.stop()
    bus.check()
    return bus, codes


def test_companion_state_and_events_match_the_builders() -> None:
    """The bridge's hot-path dict is exactly what `state_payload` builds (and validates)."""
    sc = load_scenario(PAPER)
    x0, P0 = sc.prior()
    node = SimpleNamespace(follower=Follower(sc.follower_config(3), x0, P0, 0.0),
                           counters=collections.Counter(observations=4, pilot_overrides=1),
                           internal_errors=0,
                           codec=SimpleNamespace(counters=CodecCounters()))
    node.follower.cn[4].active = True
    tele = CompanionTelemetry("mqtt://127.0.0.1:1", "default", 3, rate_hz=5.0)
    tele.event(node, Verdict(0.1, 3, FaultKind.CN, VerdictState.DETECTED, 3, peer=4))
    for k in (1, 2, 3):  # 5 Hz of simulation time: steps 1 and 3 are published
        tele.state(node, Estimate(3, 0.1 * k, FINAL_STAGE, x0 + k, P0))
    sent = [(o.topic, json.loads(o.payload)) for o in tele.client._out]
    assert [t for t, _ in sent] == [T.uav_event(3)] * 2 + [T.uav_state(3)] * 2
    assert [e["event"] for _, e in sent[:2]] == ["detected", "isolated"]
    for name, obj in [("event", sent[0][1]), ("event", sent[1][1])]:
        validate(name, obj)
    got = sent[3][1]
    want = state_payload(
        uav=3, seq=1, t_s=0.1 * 3, x=x0 + 3, P=P0, fdi=[verdict_entry("cn", 3, 4, 0.1)],
        heard=[2], link={j: got["link"][str(j)] for j in (2, 4)},
        counters=got["counters"], sent_unix_s=got["sent_unix_s"])
    assert json.loads(encode(want)) == got
    assert got["counters"]["obs_rx"] == 4
    assert got["counters"]["pilot_overrides"] == 1  # a pilot's mode change, on the bus too
    assert got["link"]["2"] == pytest.approx({"age_s": 0.3, "loss": 1 - 0.9**3})  # none heard


def _spec(out: Path, url: str | None) -> FleetSpec:
    return dataclasses.replace(fleet_spec(out), mqtt_url=url)


def _inject(url: str, *words: str) -> int:
    return cli.main(["inject", *words, "--mqtt", url, "--timeout", "5"])


@pytest.mark.fleet
def test_fleet_on_the_bus_live_fault_and_last_will(tmp_path: Path) -> None:
    _need_mosquitto()
    out = tmp_path / "live"

    async def during(bus: Bus, fleet: Fleet) -> None:
        await bus.until(lambda: bus.truth_t() >= 5.0, 60, "the run to reach t = 5 s")
        assert await asyncio.to_thread(_inject, url, "loc", "2") == 0
        assert await asyncio.to_thread(_inject, url, "drift", "3", "--x", "0.5") == 1
        assert await asyncio.to_thread(_inject, url, "cn", "2", "6") == 1  # not neighbours
        await bus.until(lambda: bool(bus.events(2, "loc")), 10, "UAV-2 to flag LOC")
        await bus.until(lambda: (bus.status(KILLED) or {}).get("status") == "online", 5,
                        "UAV-7 online")
        # SIGKILL, no goodbye: at about 6 s of the run's 25, so that its neighbours flag it
        # well before their last states (2 s of wall time at 10x, not the last 0.4 s)
        await asyncio.to_thread(fleet.kill_companion, KILLED)
        await bus.until(lambda: (bus.status(KILLED) or {}).get("status") == "offline", 5,
                        "UAV-7's last will")
        await bus.until(lambda: bool(bus.events(5, "loc")) and bool(bus.events(3, "cn"))
                        and bool(bus.events(4, "cn")), 30, "the paper's LOC/CN verdicts")

    with MosquittoProcess() as broker:
        url = broker.url
        bus, codes = asyncio.run(_fly_watched(_spec(out, url), url, during))
    assert codes["sim"] == 0 and codes[f"uav{KILLED}"] == -9

    # the ground's view: state from all 8, truth, verdict events, acks, faults, statuses
    assert {u for (m, u) in bus.got if m == "state"} == set(UAVS)
    will = [s for s in bus.got[("status", KILLED)] if s["status"] == "offline"]
    assert will[0]["reason"] == "will" and will[0]["client"] == f"uav-{KILLED}"
    assert bus.status(None) is not None and bus.status(None)["reason"] == "shutdown"
    acks = bus.got[("ack", None)]
    assert [a["ok"] for a in acks] == [True, False, False]
    assert acks[1]["error"].startswith("kind:") and "drift" in acks[1]["error"]
    assert "not linked in the ring topology" in acks[2]["error"]
    faults = bus.got[("faults", None)][-1]["active"]
    assert {"kind": "loc", "uav": 2} in faults and {"kind": "loc", "uav": 5} in faults
    assert {"kind": "cn", "uav": 3, "peer": 4} in faults
    loc2 = bus.events(2, "loc")[0]
    assert [e["peer"] for e in bus.events(3, "cn")] == [4]
    assert [e["peer"] for e in bus.events(4, "cn")] == [3]
    assert bus.events(3, "cn", "isolated") and not bus.events(1, "cn")
    states2 = bus.got[("state", 2)]
    assert any(f["kind"] == "loc" for f in states2[-1]["fdi"])
    assert not any(f["kind"] == "loc" for f in states2[0]["fdi"])
    last3, last6 = bus.got[("state", 3)][-1], bus.got[("state", 6)][-1]
    assert last3["heard"] == [2] and last3["link"]["4"]["loss"] > 0.9  # CN 3-4 from 20 s
    assert last3["link"]["2"]["loss"] < 0.2 and last3["link"]["2"]["age_s"] <= 0.1 + 1e-9
    assert KILLED not in last6["heard"] and last6["link"][str(KILLED)]["age_s"] > 0.35
    assert KILLED in [e["peer"] for e in bus.events(6, "cn")]  # the dead one, flagged
    assert KILLED in [e["peer"] for e in bus.events(8, "cn")]
    for u in UAVS:
        seqs = [s["seq"] for s in bus.got[("state", u)]]
        assert seqs == list(range(len(seqs))), f"UAV-{u}: states lost or out of order"

    # the record: the live fault is labelled, commanded and scored like a scheduled one
    run = load_run(out / "run.tlog")
    score = score_run(run)
    live = [lb for lb in run.labels if lb.index >= 1000]
    assert [(lb.type, lb.uavs, lb.end_s) for lb in live] == [("loc", (2,), math.inf)]
    onset = live[0].onset_s
    assert 5.0 < onset < loc2["t_s"] <= onset + 0.5
    assert not run.delivered[run.t_s >= onset - 1e-9, 1].any()
    assert run.delivered[run.t_s < onset - 1e-9, 1].all()
    scored = [f for f in score["fdi"]["faults"] if f["type"] == "loc" and f["uav"] == 2]
    assert len(scored) == 1 and scored[0]["detected_fraction"] == 1.0
    assert scored[0]["median_delay_s"] <= 0.5
    commands = [r.msg for r in iter_tlog(out / "run.tlog", dialect="fleettrack.mavlink."
                                         "generated.fleettrack") if r.msgid == 42106]
    assert [(c.action, c.kind, c.uav) for c in commands] == [(1, 1, 2)]
    assert onset - 0.1 - 1e-6 <= commands[0].time_usec / 1e6 < onset

    # the ground's view agrees with the record: estimates and truth as published
    k = int(round(loc2["t_s"] / run.scenario.dt_s)) - 1
    view = next(s for s in states2 if abs(s["t_s"] - loc2["t_s"]) < 1e-6)
    np.testing.assert_allclose(view["x"], run.est_x[k, 1], atol=1e-3)
    truth = next(s for s in bus.got[("truth", None)] if abs(s["t_s"] - run.t_s[k]) < 1e-6)
    np.testing.assert_allclose(truth["x_m"], run.truth[k, :2], atol=1e-3)


SCORE_FROM_S = 5.0
"""Tracking figures over 5-25 s (the paper scores from 20 s: 50 steps, too few to compare)."""


def _scored() -> Scenario:
    return dataclasses.replace(load_scenario(PAPER), duration_s=25.0,
                               score_from_s=SCORE_FROM_S)


def _rmse(out: Path) -> np.ndarray:
    score = score_run(load_run(out / "run.tlog", scenario=_scored()))
    return np.array([u["rmse_estimate_m"] for u in score["uavs"]])


def _rmse_without_mqtt() -> np.ndarray:
    """The same run with no broker, as its Monte Carlo run 0: a lockstep flight equals it
    to the wire's rounding (tests/test_relay_live.py, test_lagsum_live.py, ...)."""
    sc = _scored()
    return np.array([u["rmse_estimate_m"] for u in evaluate(sc, 1, sc.seed)["uavs"]])


def _rounds_timed_out(out: Path) -> list[int]:
    """Fusion rounds each companion closed on its wall-clock grace timer (the only thing
    that makes a lockstep run differ from another: a loaded machine delays messages)."""
    return [json.loads((out / f"uav{u}-stats.json").read_text())["counters"]
            .get("rounds_timed_out", 0) for u in UAVS]


@pytest.mark.fleet
def test_broker_restart_changes_no_tracking_figure(tmp_path: Path) -> None:
    _need_mosquitto()
    figures = {"none": _rmse_without_mqtt()}
    outage: dict[str, float] = {}

    async def restart(bus: Bus, fleet: Fleet) -> None:
        await bus.until(lambda: bus.truth_t() >= 8.0, 60, "the run to reach t = 8 s")
        await asyncio.to_thread(broker.stop)
        outage["down_s"] = bus.truth_t()
        # a bound, not a speed claim: a loaded machine (CI: load 6) took over 5 s once
        await bus.until(lambda: not bus.client.connected, 20, "the subscriber to notice")
        await bus.until(lambda: fleet.sim_time_s >= outage["down_s"] + 4.0, 30,
                        "the fleet to fly on without a broker")
        outage["up_s"] = fleet.sim_time_s
        await asyncio.to_thread(broker.start)  # same port
        up = outage["up_s"]
        # every companion reconnected (retained online again) and streams new states
        await bus.until(lambda: all(bus.got[("state", u)][-1]["t_s"] > up for u in UAVS),
                        30, "new states from all 8 after the restart")

    with MosquittoProcess() as broker:
        for name, during in (("mqtt", None), ("restart", restart)):
            out = tmp_path / name
            bus, codes = asyncio.run(_fly_watched(_spec(out, broker.url),
                                                 broker.url, during))
            assert set(codes.values()) == {0}, codes
            assert {u for (m, u) in bus.got if m == "state"} == set(UAVS)
            if name == "restart":
                for u in UAVS:
                    online = [s for s in bus.got[("status", u)] if s["status"] == "online"]
                    assert len(online) >= 2, f"UAV-{u} did not come back online"
            figures[name] = _rmse(out)
    assert outage["up_s"] - outage["down_s"] >= 4.0
    timed_out = {name: _rounds_timed_out(tmp_path / name) for name in ("mqtt", "restart")}
    for name in ("mqtt", "restart"):
        change = np.abs(figures[name] / figures["none"] - 1.0)
        assert change.max() <= 0.02, (name, figures[name], figures["none"], timed_out)
