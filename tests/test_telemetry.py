"""The MQTT telemetry bus, against real brokers (amqtt and mosquitto) on loopback.

No broker is mocked: every network test starts a broker process on a free
127.0.0.1 port and waits for it by connecting. mosquitto tests skip only when
the binary is missing outside CI (with CI set they fail instead).
"""

from __future__ import annotations

import argparse
import asyncio
import copy
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from fleettrack.telemetry.broker import (
    MosquittoProcess,
    child_env,
    find_mosquitto,
    free_port,
    mqtt_ping,
    start_embedded_broker,
)
from fleettrack.telemetry.mqtt import (
    Received,
    TelemetryClient,
    backoff_delay_s,
    parse_broker_url,
    topic_matches,
)
from fleettrack.telemetry.topics import (
    FaultCommand,
    FaultCommandError,
    PayloadError,
    Topics,
    ack_payload,
    decode,
    encode,
    event_payload,
    faults_payload,
    load_schema,
    parse_fault_command,
    parse_topic,
    state_payload,
    status_payload,
    truth_payload,
    validate,
    verdict_entry,
)
from tools import inject, watch

pytestmark = pytest.mark.timeout(45)

T = Topics("default")
FAST = {"backoff_initial_s": 0.05, "backoff_max_s": 0.3, "timeout_s": 3.0}


# --------------------------------------------------------------------------- fixtures


def _need_mosquitto() -> None:
    if find_mosquitto() is None:
        if os.environ.get("CI"):
            pytest.fail("mosquitto binary missing but CI is set (apt-get install mosquitto)")
        pytest.skip("mosquitto binary not installed")


@pytest.fixture(scope="module")
def amqtt_url() -> Iterator[str]:
    broker = start_embedded_broker("127.0.0.1", 0)
    try:
        yield broker.url
    finally:
        broker.stop()


@pytest.fixture
def mosquitto() -> Iterator[MosquittoProcess]:
    _need_mosquitto()
    with MosquittoProcess() as m:
        yield m


@pytest.fixture(params=["amqtt", "mosquitto"])
def broker_url(request: pytest.FixtureRequest) -> str:
    if request.param == "amqtt":
        url: str = request.getfixturevalue("amqtt_url")
        return url
    m: MosquittoProcess = request.getfixturevalue("mosquitto")
    return m.url


async def wait_until(pred: Callable[[], bool], timeout_s: float = 5.0, what: str = "") -> None:
    try:
        async with asyncio.timeout(timeout_s):
            while not pred():
                await asyncio.sleep(0.01)
    except TimeoutError:
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what or pred}") from None


async def connected(client: TelemetryClient, timeout_s: float = 5.0) -> None:
    async with asyncio.timeout(timeout_s):
        await client.wait_connected()


def state(uav: int, seq: int, t_s: float | None = None, **kw: Any) -> dict[str, Any]:
    args: dict[str, Any] = {
        "uav": uav, "seq": seq, "t_s": seq * 0.1 if t_s is None else t_s,
        "x": [10.0 * uav, 5.0, 8.0, 6.0],
        "P": [[0.25, 0, 0, 0], [0, 0.25, 0, 0], [0, 0, 0.1, 0], [0, 0, 0, 0.1]],
        "heard": [u for u in (uav - 1, uav + 1) if 1 <= u <= 8],
        "link": {uav + 1: {"age_s": 0.1, "loss": 0.0}} if uav < 8 else {},
        "counters": {"obs_rx": seq, "nbr_rx": 2 * seq},
        "sent_unix_s": time.time(),
    }
    args.update(kw)
    return state_payload(**args)


# --------------------------------------------------------------------------- pure parts


def test_topic_tree_and_parse() -> None:
    t = Topics("alpha")
    assert t.uav_state(3) == "fleettrack/alpha/uav/3/state"
    assert t.uav_status(3) == "fleettrack/alpha/uav/3/status"
    assert t.cmd_fault == "fleettrack/alpha/cmd/fault"
    assert t.sim_ack == "fleettrack/alpha/sim/ack"
    assert parse_topic(t, t.uav_event(7)).message == "event"  # type: ignore[union-attr]
    assert parse_topic(t, t.uav_event(7)).uav == 7  # type: ignore[union-attr]
    assert parse_topic(t, t.sim_faults).message == "faults"  # type: ignore[union-attr]
    assert parse_topic(t, "fleettrack/other/uav/1/state") is None
    assert parse_topic(t, "fleettrack/alpha/uav/01/state") is None
    assert parse_topic(t, "fleettrack/alpha/uav/x/state") is None
    for bad in ("", "a/b", "+", "#"):
        with pytest.raises(ValueError):
            Topics(bad)
    with pytest.raises(ValueError):
        t.uav_state(0)


def _examples() -> dict[str, dict[str, Any]]:
    cmd = FaultCommand("inject", "bias", uav=2, x=10.0, id="abc")
    return {
        "state": state(3, 12, fdi=[verdict_entry("cn", 3, 4, 10.2)]),
        "event": event_payload(uav=2, seq=1, t_s=30.3, event="detected", kind="sensor",
                               subject=2, statistic=31.5, sent_unix_s=1.0),
        "status": status_payload(True, "uav-1"),
        "truth": truth_payload(t_s=1.0, x_m=[1.0, 2.0], v_mps=[8.0, 6.0]),
        "faults": faults_payload(t_s=20.0, active=[cmd, FaultCommand("inject", "cn", 3, 4)]),
        "cmd_fault": cmd.to_payload(),
        "ack": ack_payload("abc", False, "uav: is required"),
    }


def test_payloads_validate_against_schema() -> None:
    schema = load_schema()
    examples = _examples()
    messages = {k for k, v in schema["$defs"].items() if "description" in v}
    assert messages == set(examples), "every message in the schema has an example here"
    for name, payload in examples.items():
        obj = decode(encode(payload))  # survives the wire
        validate(name, obj)
        assert obj["v"] == 1
        required = schema["$defs"][name]["required"]
        assert set(required) <= set(obj), name
        for field in required:  # each required field is really required
            broken = {k: v for k, v in obj.items() if k != field}
            with pytest.raises(PayloadError, match=field):
                validate(name, broken)
        with pytest.raises(PayloadError, match="unknown field"):
            validate(name, {**obj, "surprise": 1})
        with pytest.raises(PayloadError):
            validate(name, {**obj, "v": 2})


def test_schema_checks_types_and_ranges() -> None:
    good = _examples()["state"]
    cases: list[tuple[Callable[[dict[str, Any]], None], str]] = [
        (lambda o: o.update(uav=0), "state.uav"),
        (lambda o: o.update(uav=True), "state.uav"),
        (lambda o: o.update(t_s="1"), "state.t_s"),
        (lambda o: o["x"].append("a"), r"state.x\[4\]"),
        (lambda o: o["fdi"].append({"kind": "weird", "subject": 1}), "kind"),
        (lambda o: o["link"].update({"a": {}}), "key 'a'"),
        (lambda o: o["counters"].update(obs_rx=-1), "counters.obs_rx"),
    ]
    for mutate, where in cases:
        obj = copy.deepcopy(good)
        mutate(obj)
        with pytest.raises(PayloadError, match=where):
            validate("state", obj)
    with pytest.raises(PayloadError, match="finite"):
        state(1, 1, t_s=math.nan)
    with pytest.raises(PayloadError, match="P must be"):
        state(1, 1, P=[[1.0]])
    with pytest.raises(PayloadError):
        decode(b"\xff")
    with pytest.raises(PayloadError, match="object"):
        decode(b"[1]")


def test_parse_fault_command_accepts_the_cli_forms() -> None:
    for words, opts, expect in [
        (["loc", "5"], {}, {"action": "inject", "kind": "loc", "uav": 5}),
        (["cn", "3", "4"], {}, {"kind": "cn", "uav": 3, "peer": 4}),
        (["bias", "2"], {"x": 10.0}, {"kind": "bias", "uav": 2, "x": 10.0, "y": 0.0}),
        (["clear", "loc", "5"], {}, {"action": "clear", "kind": "loc", "uav": 5}),
        (["clear", "all"], {}, {"action": "clear", "kind": "all", "uav": None}),
        (["loss", "7"], {"p": 0.3}, {"kind": "loss", "p": 0.3}),
    ]:
        cmd = inject.command_from_words(words, **opts)
        back = parse_fault_command(encode(cmd.to_payload()))
        assert back == cmd
        for key, value in expect.items():
            assert getattr(back, key) == value, (words, key)


@pytest.mark.parametrize(
    ("payload", "field"),
    [
        ({"v": 1, "action": "inject", "kind": "loc"}, "uav"),
        ({"v": 1, "action": "inject", "kind": "loc", "uav": 0}, "uav"),
        ({"v": 1, "action": "inject", "kind": "loc", "uav": "5"}, "uav"),
        ({"v": 1, "action": "inject", "kind": "cn", "uav": 3}, "peer"),
        ({"v": 1, "action": "inject", "kind": "cn", "uav": 3, "peer": 3}, "peer"),
        ({"v": 1, "action": "inject", "kind": "loc", "uav": 5, "peer": 4}, "peer"),
        ({"v": 1, "action": "inject", "kind": "bias", "uav": 2}, "x"),
        ({"v": 1, "action": "inject", "kind": "bias", "uav": 2, "x": "big"}, "x"),
        ({"v": 1, "action": "inject", "kind": "noise", "uav": 2, "factor": 0.5}, "factor"),
        ({"v": 1, "action": "inject", "kind": "loss", "uav": 2, "p": 1.5}, "p"),
        ({"v": 1, "action": "inject", "kind": "all"}, "kind"),
        ({"v": 1, "action": "inject", "kind": "meteor", "uav": 1}, "kind"),
        ({"v": 1, "action": "break", "kind": "loc", "uav": 1}, "action"),
        ({"v": 1, "kind": "loc", "uav": 1}, "action"),
        ({"v": 2, "action": "inject", "kind": "loc", "uav": 1}, "v"),
        ({"v": 1, "action": "inject", "kind": "loc", "uav": 1, "colour": "red"}, "colour"),
        ({"v": 1, "action": "clear", "kind": "all", "uav": 3}, "uav"),
    ],
)
def test_parse_fault_command_names_the_bad_field(payload: dict[str, Any], field: str) -> None:
    with pytest.raises(FaultCommandError) as info:
        parse_fault_command(json.dumps(payload).encode())
    assert info.value.field == field
    assert str(info.value).startswith(f"{field}:")


def test_cli_words_errors() -> None:
    with pytest.raises(FaultCommandError, match="peer"):
        inject.command_from_words(["cn", "3"])
    with pytest.raises(FaultCommandError, match="uav"):
        inject.command_from_words(["loc", "five"])
    with pytest.raises(FaultCommandError, match="kind"):
        inject.command_from_words(["clear"])


def test_broker_url_and_backoff() -> None:
    u = parse_broker_url("mqtt://bob@10.0.0.2:1999")
    assert (u.host, u.port, u.username, u.tls) == ("10.0.0.2", 1999, "bob", False)
    with pytest.raises(ValueError, match="--mqtt-credentials") as refused:  # ps would show it
        parse_broker_url("mqtt://bob:s%40cret@10.0.0.2:1999")
    assert "cret" not in str(refused.value)
    assert parse_broker_url("mqtts://example.org").port == 8883
    assert parse_broker_url("mqtt://127.0.0.1").port == 1883
    for bad in ("http://x", "mqtt://", "mqtt://h:99999", "mqtt://h/path"):
        with pytest.raises(ValueError):
            parse_broker_url(bad)
    import random

    rng = random.Random(1)
    delays = [backoff_delay_s(a, rng, 0.1, 5.0) for a in range(12)]
    assert 0.05 <= delays[0] <= 0.1
    assert all(2.5 <= d <= 5.0 for d in delays[7:])
    assert len({round(d, 6) for d in delays[7:]}) > 1  # jittered


# --------------------------------------------------------------------------- brokers


@pytest.mark.io
def test_brokers_answer_connect(amqtt_url: str) -> None:
    u = parse_broker_url(amqtt_url)
    assert mqtt_ping(u.host, u.port)
    assert not mqtt_ping("127.0.0.1", free_port(), timeout_s=0.2)


@pytest.mark.io
def test_in_process_embedded_broker() -> None:
    broker = start_embedded_broker(in_process=True)
    try:
        u = parse_broker_url(broker.url)
        assert mqtt_ping(u.host, u.port)
    finally:
        broker.stop()
    assert not mqtt_ping(u.host, u.port, timeout_s=0.2)


@pytest.mark.io
def test_eight_publishers_qos1_no_loss(broker_url: str) -> None:
    n_msgs = 60

    async def main() -> None:
        got: list[Received] = []
        sub = TelemetryClient(broker_url, "ground", on_message=got.append, **FAST)
        sub.subscribe(f"{T.base}/uav/+/state", qos=1)
        pubs = [TelemetryClient(broker_url, f"uav-{i}", status_topic=T.uav_status(i), **FAST)
                for i in range(1, 9)]
        async with asyncio.TaskGroup() as tg:
            tasks = [tg.create_task(c.run(), name=c.client_id) for c in [sub, *pubs]]
            for c in [sub, *pubs]:
                await connected(c)
            for seq in range(n_msgs):
                for i, p in enumerate(pubs, start=1):
                    p.publish(T.uav_state(i), state(i, seq), qos=1)
                await asyncio.sleep(0.002)
            await wait_until(lambda: len(got) >= 8 * n_msgs, 10, "all states")
            await asyncio.sleep(0.1)  # would any duplicate or stray arrive?
            for t in tasks:
                t.cancel()
        seen = set()
        for m in got:
            obj = json.loads(m.payload)
            validate("state", obj)
            ref = parse_topic(T, m.topic)
            assert ref is not None and ref.uav == obj["uav"]
            seen.add((obj["uav"], obj["seq"]))
        assert seen == {(i, s) for i in range(1, 9) for s in range(n_msgs)}
        assert all(p.stats.dropped == 0 and p.stats.sent >= n_msgs for p in pubs)

    asyncio.run(main())


PUBLISHER = """
import asyncio, sys
from fleettrack.telemetry.mqtt import TelemetryClient
async def main():
    c = TelemetryClient(sys.argv[1], sys.argv[2], status_topic=sys.argv[3], keepalive_s=60)
    async with asyncio.TaskGroup() as tg:
        tg.create_task(c.run())
        async with asyncio.timeout(10):
            await c.wait_connected()
        print("up", flush=True)
        await asyncio.sleep(30)
asyncio.run(main())
"""


@pytest.mark.io
def test_retained_status_and_last_will(broker_url: str) -> None:
    async def main() -> None:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-c", PUBLISHER, broker_url, "uav-5", T.uav_status(5),
            stdout=asyncio.subprocess.PIPE, env=child_env(),
        )
        try:
            async with asyncio.timeout(10):
                assert (await proc.stdout.readline()).strip() == b"up"  # type: ignore[union-attr]
            # A subscriber arriving later still learns the status: it is retained.
            got: list[dict[str, Any]] = []
            late = TelemetryClient(broker_url, "late-ground",
                                   on_message=lambda m: got.append(decode(m.payload)), **FAST)
            late.subscribe(T.uav_status(5), qos=1)
            async with asyncio.TaskGroup() as tg:
                task = tg.create_task(late.run())
                await wait_until(lambda: bool(got), 5, "retained online")
                assert got[-1]["status"] == "online" and got[-1]["client"] == "uav-5"
                proc.kill()  # no goodbye: the broker must publish the will
                await proc.wait()
                await wait_until(lambda: got[-1]["status"] == "offline", 5, "last will")
                validate("status", got[-1])
                assert got[-1]["reason"] == "will"
                task.cancel()
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()

    asyncio.run(main())


@pytest.mark.io
def test_clean_stop_publishes_offline(amqtt_url: str) -> None:
    async def main() -> None:
        got: list[dict[str, Any]] = []
        sub = TelemetryClient(amqtt_url, "ground-2",
                              on_message=lambda m: got.append(decode(m.payload)), **FAST)
        sub.subscribe(T.uav_status(6), qos=1)
        pub = TelemetryClient(amqtt_url, "uav-6", status_topic=T.uav_status(6), **FAST)
        async with asyncio.TaskGroup() as tg:
            ts = tg.create_task(sub.run())
            await connected(sub)
            tp = tg.create_task(pub.run())
            await wait_until(lambda: bool(got) and got[-1]["status"] == "online", 5, "online")
            t0 = time.monotonic()
            tp.cancel()
            await asyncio.wait([tp], timeout=3)
            assert tp.cancelled() and time.monotonic() - t0 < 2.0  # clean, quick cancel
            await wait_until(lambda: got[-1]["status"] == "offline", 5, "offline")
            assert got[-1]["reason"] == "shutdown"
            ts.cancel()

    asyncio.run(main())


@pytest.mark.io
def test_a_cancel_lost_inside_a_publish_still_ends_the_client(
        amqtt_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Python 3.11's wait_for loses a cancel that lands as the PUBACK arrives: the
    publish returns as if nothing happened. Here every publish loses it that way (the
    real client's publish, awaited to the end). The client must still end at once;
    before the fix its sender waited for the next message for ever, and a loaded
    fleet's processes outlived SIGTERM."""
    lost = []
    make = TelemetryClient._make_client

    def losing_cancels(self: TelemetryClient) -> Any:
        client = make(self)
        publish = client.publish

        async def publish_losing_the_cancel(*args: Any, **kwargs: Any) -> None:
            inner = asyncio.ensure_future(publish(*args, **kwargs))
            try:
                await asyncio.shield(inner)
            except asyncio.CancelledError:
                await inner  # the confirmation came with the cancel: wait_for returns it
                lost.append(True)

        client.publish = publish_losing_the_cancel  # type: ignore[method-assign]
        return client

    monkeypatch.setattr(TelemetryClient, "_make_client", losing_cancels)

    async def main() -> None:
        pub = TelemetryClient(amqtt_url, "uav-7", **FAST)
        task = asyncio.create_task(pub.run())
        await connected(pub)
        for seq in range(200):  # the sender is inside a qos-1 publish when the cancel comes
            pub.publish(T.uav_state(7), state(7, seq), qos=1)
        await wait_until(lambda: pub.stats.sent >= 5, 5, "publishing")
        task.cancel()
        done, _ = await asyncio.wait([task], timeout=3)
        assert lost, "the cancel never landed inside a publish: nothing was tested"
        assert task in done and task.cancelled(), "the client outlived its cancel"

    asyncio.run(main())


@pytest.mark.io
def test_publish_never_blocks_with_broker_down_and_drains_newest() -> None:
    _need_mosquitto()
    port = free_port()
    broker = MosquittoProcess(port=port)  # configured, not started: nothing listens yet
    topic = T.uav_state(1)

    async def main() -> None:
        got: list[int] = []
        client = TelemetryClient(broker.url, "uav-1", queue_size=100,
                                 on_message=lambda m: got.append(decode(m.payload)["i"]),
                                 **FAST)
        client.subscribe(topic, qos=1)  # its own messages come back: proof of delivery
        async with asyncio.TaskGroup() as tg:
            task = tg.create_task(client.run())
            await wait_until(lambda: client.stats.connect_failures >= 1, 5, "a failed connect")
            worst = 0.0
            t0 = time.perf_counter()
            for i in range(2000):
                t = time.perf_counter()
                client.publish(topic, {"i": i}, qos=1)
                worst = max(worst, time.perf_counter() - t)
            total = time.perf_counter() - t0
            s = client.stats
            assert not s.connected and s.connect_failures >= 1
            assert total < 0.5 and worst < 0.05, (total, worst)
            assert (s.queued, s.dropped, s.published) == (100, 1900, 2000)
            await asyncio.to_thread(broker.start)
            await wait_until(lambda: len(got) >= 100, 10, "queued messages after broker start")
            # A marker sent after them comes back after them (one topic, one QoS: in order),
            # so once it is here nothing else queued is still on its way.
            client.publish(topic, {"i": -1}, qos=1)
            await wait_until(lambda: got[-1] == -1, 10, "the marker")
            assert got == [*range(1900, 2000), -1]  # the newest survived, in order
            assert client.stats.queued == 0
            task.cancel()

    try:
        asyncio.run(main())
    finally:
        broker.close()


@pytest.mark.io
def test_broker_restart_same_port_reconnects(mosquitto: MosquittoProcess) -> None:
    async def main() -> None:
        got: set[int] = set()
        sub = TelemetryClient(mosquitto.url, "ground-3",
                              on_message=lambda m: got.add(decode(m.payload)["seq"]), **FAST)
        sub.subscribe(T.uav_state(2), qos=1)
        pub = TelemetryClient(mosquitto.url, "uav-2", status_topic=T.uav_status(2), **FAST)
        seq = 0

        async def publish_forever() -> None:
            nonlocal seq
            while True:
                pub.publish(T.uav_state(2), state(2, seq), qos=1)
                seq += 1
                await asyncio.sleep(0.01)

        async with asyncio.TaskGroup() as tg:
            tasks = [tg.create_task(sub.run()), tg.create_task(pub.run())]
            await connected(sub)
            await connected(pub)
            tasks.append(tg.create_task(publish_forever()))
            await wait_until(lambda: len(got) >= 10, 5, "first messages")
            await asyncio.to_thread(mosquitto.stop)
            await wait_until(lambda: not sub.connected and not pub.connected, 5, "disconnect")
            await asyncio.sleep(0.3)
            await asyncio.to_thread(mosquitto.start)  # same port
            await wait_until(lambda: sub.connected and pub.connected, 10, "reconnect")
            assert sub.stats.connects >= 2 and pub.stats.connects >= 2
            mark = seq
            await wait_until(lambda: any(s > mark + 20 for s in got), 5, "new messages")
            last = max(got)
            missing = set(range(mark, last)) - got
            assert not missing, f"lost after reconnect: {sorted(missing)[:10]}"
            for t in tasks:
                t.cancel()

    asyncio.run(main())


class FakeSimulator:
    """What the simulator does with fault commands: parse, apply, ack, list as retained."""

    def __init__(self, url: str, topics: Topics) -> None:
        self.topics = topics
        self.active: list[FaultCommand] = []
        self.client = TelemetryClient(url, "sim", status_topic=topics.sim_status,
                                      on_message=self.on_message, **FAST)
        self.client.subscribe(topics.cmd_fault, qos=1)

    def on_message(self, message: Received) -> None:
        try:
            cmd = parse_fault_command(message.payload)
        except FaultCommandError as exc:
            try:
                cid = str(decode(message.payload).get("id", ""))[:64]
            except PayloadError:
                cid = ""
            self.client.publish(self.topics.sim_ack, ack_payload(cid, False, str(exc)), qos=1)
            return
        if cmd.action == "inject":
            self.active.append(cmd)
        elif cmd.kind == "all":
            self.active.clear()
        else:
            self.active = [c for c in self.active if not c.matches(cmd)]
        self.client.publish(self.topics.sim_faults,
                            faults_payload(t_s=1.0, active=self.active), qos=1, retain=True)
        self.client.publish(self.topics.sim_ack, ack_payload(cmd.id, True), qos=1)


def _inject_args(url: str, *words: str, **kw: Any) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    inject.add_arguments(parser)
    extra = [f"--{k}={v}" for k, v in kw.items()]
    return parser.parse_args([*words, "--mqtt", url, "--timeout", "3", *extra])


@pytest.mark.io
def test_inject_round_trip(broker_url: str, capsys: pytest.CaptureFixture[str]) -> None:
    # Its own fleet name: the module-scoped broker still holds other tests' retained messages.
    topics = Topics("inject-round-trip")

    def cli(*words: str, **kw: Any) -> int:
        return inject.run(_inject_args(broker_url, *words, fleet=topics.fleet, **kw))

    async def main() -> None:
        sim = FakeSimulator(broker_url, topics)
        async with asyncio.TaskGroup() as tg:
            task = tg.create_task(sim.client.run())
            await connected(sim.client)
            cmd = inject.command_from_words(["cn", "3", "4"])
            ack = await inject.send_fault_command(broker_url, topics.fleet, cmd, 3.0)
            assert ack == {"v": 1, "id": cmd.id, "ok": True, "error": None}
            # The real CLI entry (sync, runs its own loop): in a thread.
            assert await asyncio.to_thread(cli, "bias", "2", x=10) == 0
            assert [(c.kind, c.uav, c.peer, c.x) for c in sim.active] == [
                ("cn", 3, 4, 0.0), ("bias", 2, None, 10.0)]
            assert await asyncio.to_thread(cli, "clear", "cn", "3", "4") == 0
            assert [c.kind for c in sim.active] == ["bias"]
            assert await asyncio.to_thread(cli, "clear", "all") == 0
            assert sim.active == []
            # A malformed command is answered with the field at fault.
            acks: list[dict[str, Any]] = []
            raw = TelemetryClient(broker_url, "raw-commander",
                                  on_message=lambda m: acks.append(decode(m.payload)), **FAST)
            raw.subscribe(topics.sim_ack, qos=1)
            raw_task = tg.create_task(raw.run())
            await connected(raw)
            raw.publish(topics.cmd_fault, {"v": 1, "id": "bad1", "action": "inject",
                                           "kind": "loc", "uav": 300}, qos=1)
            await wait_until(lambda: any(a["id"] == "bad1" for a in acks), 5, "nack")
            nack = next(a for a in acks if a["id"] == "bad1")
            validate("ack", nack)
            assert nack["ok"] is False and nack["error"].startswith("uav:")
            task.cancel()
            raw_task.cancel()

    asyncio.run(main())
    out = capsys.readouterr().out
    assert "acknowledged: inject bias uav=2 x=10.0 y=0.0" in out


def test_topic_matches_follows_mqtt_wildcards() -> None:
    assert topic_matches("a/b/c", "a/+/c") and topic_matches("a/b/c", "a/#")
    assert topic_matches("a", "a/#") and topic_matches("a/b", "#")
    assert topic_matches("a/b", "$share/g/a/b")
    assert not topic_matches("a/b/c", "a/+") and not topic_matches("a/b", "a/b/c")
    assert not topic_matches("a/bc", "a/b") and not topic_matches("$SYS/x", "#")
    assert not topic_matches("$SYS/x", "+/x") and topic_matches("$SYS/x", "$SYS/#")


@pytest.mark.io
def test_client_drops_and_counts_messages_outside_its_filters(amqtt_url: str) -> None:
    """amqtt pushes a retained message to a new session when ANY session's filter
    matches it (until its session sweep): the client drops and counts it instead
    of handing it to its callback (the cause of a flaky inject test)."""
    topics = Topics("unmatched")

    async def main() -> None:
        seen: list[str] = []
        ground = TelemetryClient(amqtt_url, "ground-u", on_message=lambda m: seen.append(m.topic),
                                 **FAST)
        ground.subscribe(topics.uav_status(6), qos=1)
        uav = TelemetryClient(amqtt_url, "uav-u6", status_topic=topics.uav_status(6), **FAST)
        got: list[str] = []
        narrow = TelemetryClient(amqtt_url, "narrow", on_message=lambda m: got.append(m.topic),
                                 **FAST)
        narrow.subscribe(topics.sim_ack, qos=1)
        async with asyncio.TaskGroup() as tg:
            tasks = [tg.create_task(ground.run())]
            await connected(ground)
            tasks.append(tg.create_task(uav.run()))
            await wait_until(lambda: bool(seen), 5, "the retained status")
            tasks.append(tg.create_task(narrow.run()))
            await connected(narrow)
            narrow.publish(topics.sim_ack, {"id": "x"}, qos=1)
            await wait_until(lambda: bool(got), 5, "the ack")
            assert got == [topics.sim_ack]
            s = narrow.stats
            assert s.received == s.unmatched + 1  # whatever else came was dropped, counted
            for t in tasks:
                t.cancel()

    asyncio.run(main())


@pytest.mark.io
def test_inject_without_broker_or_simulator_fails_clearly(
        amqtt_url: str, capsys: pytest.CaptureFixture[str]) -> None:
    dead = f"mqtt://127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    assert inject.run(_inject_args(dead, "loc", "5", timeout=1)) == 1
    assert time.monotonic() - t0 < 4
    assert "no MQTT broker reachable" in capsys.readouterr().err
    assert inject.run(_inject_args(amqtt_url, "loc", "5", timeout=1, fleet="nosim")) == 1
    assert "no acknowledgement from the simulator" in capsys.readouterr().err
    assert inject.run(_inject_args(amqtt_url, "cn", "3")) == 2
    assert "peer" in capsys.readouterr().err


# --------------------------------------------------------------------------- watch


def _model_with_fleet(now: float) -> watch.DashboardModel:
    model = watch.DashboardModel(T)
    put = model.apply
    assert put(T.sim_status, encode(status_payload(True, "sim")), now)
    assert put(T.sim_truth, encode(truth_payload(t_s=12.0, x_m=[30.0, 4.0])), now)
    assert put(T.uav_state(3), encode(state(3, 120, t_s=12.0, heard=[2],
                                             fdi=[verdict_entry("cn", 3, 4, 10.0)])), now - 0.5)
    assert put(T.uav_status(3), encode(status_payload(True, "uav-3")), now)
    assert put(T.uav_state(4), encode(state(4, 120, t_s=12.0, heard=[5])), now - 3.0)
    assert put(T.uav_status(4), encode(status_payload(False, "uav-4", "will")), now)
    assert put(T.uav_event(3), encode(event_payload(uav=3, seq=1, t_s=10.0, event="isolated",
                                                    kind="cn", subject=3, peer=4)), now - 0.5)
    cmd = FaultCommand("inject", "cn", 3, 4)
    assert put(T.sim_faults, encode(faults_payload(t_s=12.0, active=[cmd])), now)
    assert not put(T.uav_state(5), b'{"v":1,"uav":5}', now)  # malformed: counted, not raised
    assert not put("elsewhere/topic", b"{}", now)
    return model


def test_watch_model_and_render_show_the_values() -> None:
    from rich.console import Console

    now = 1_000.0
    model = _model_with_fleet(now)
    assert model.bad_messages == 1 and "uav/5/state" in model.last_bad
    assert model.error_m(3) == pytest.approx(math.hypot(30.0 - 30.0, 5.0 - 4.0))
    assert model.error_m(4) == pytest.approx(math.hypot(40.0 - 30.0, 1.0))
    assert model.uavs[3].sigma_m == pytest.approx(math.sqrt(0.5))
    console = Console(record=True, width=160, color_system=None)
    console.print(watch.render(model, now))
    text = console.export_text()
    rows = {r[0]: r for r in _table_rows(text.split("links (row hears column)")[0])}
    for value in ("12.0", "30.00", "5.00", "1.00", "0.71", "CN 3-4", "online", "0.5s ago",
                  "isolated cn 3-4"):
        assert value in rows["3"], (value, rows["3"])
    for value in ("40.00", "10.05", "ok", "offline", "3.0s ago"):
        assert value in rows["4"], (value, rows["4"])
    assert "links (row hears column)" in text
    assert "faults active: CN uav=3 peer=4" in text
    assert "malformed 1" in text


def _table_rows(text: str) -> list[list[str]]:
    """Cells of each body row of the rich tables in `text` (split on the box edges)."""
    rows = []
    for line in text.splitlines():
        if line.lstrip().startswith(("│", "┃")):
            cells = [c.strip() for c in line.replace("┃", "│").split("│")[1:-1]]
            if cells and cells[0].isdigit():
                rows.append(cells)
    return rows


def test_watch_link_matrix_marks_who_hears_whom() -> None:
    from rich.console import Console

    model = watch.DashboardModel(T)
    for uav, heard in ((1, [2]), (2, [1, 3]), (3, [])):
        model.apply(T.uav_state(uav), encode(state(uav, 1, heard=heard)), 0.0)
    console = Console(record=True, width=120, color_system=None)
    console.print(watch.render(model, 0.0))
    text = console.export_text()
    matrix = text[text.index("links (row hears column)"):]
    cells = {r[0]: r[1:] for r in _table_rows(matrix)}
    assert cells == {"1": ["-", "●", "·"], "2": ["●", "-", "●"], "3": ["·", "·", "-"]}


@pytest.mark.io
def test_watch_once_prints_a_snapshot(mosquitto: MosquittoProcess) -> None:
    driver = ("import sys, argparse; from tools import watch; p = argparse.ArgumentParser(); "
              "watch.add_arguments(p); sys.exit(watch.run(p.parse_args(sys.argv[1:])))")

    async def main() -> None:
        pub = TelemetryClient(mosquitto.url, "fake-fleet", **FAST)
        async with asyncio.TaskGroup() as tg:
            task = tg.create_task(pub.run())
            await connected(pub)
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-c", driver, "--once", "--mqtt", mosquitto.url,
                "--timeout", "8", "--settle", "0.5",
                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
                env={**child_env(), "COLUMNS": "150"},
            )
            comm = asyncio.ensure_future(proc.communicate())
            k = 0
            while not comm.done():
                for uav in (1, 2, 3):
                    pub.publish(T.uav_state(uav), state(uav, k, t_s=k * 0.1), qos=0)
                pub.publish(T.sim_truth, truth_payload(t_s=k * 0.1, x_m=[10.0, 5.0]))
                k += 1
                await asyncio.sleep(0.05)
            out, err = comm.result()
            assert proc.returncode == 0, err.decode()
            text = out.decode()
            assert "fleet default" in text and "links (row hears column)" in text
            rows = {r[0]: r for r in _table_rows(text.split("links")[0])}
            for uav, east, err in (("1", "10.00", "0.00"), ("2", "20.00", "10.00"),
                                   ("3", "30.00", "20.00")):
                assert rows[uav][2] == east and rows[uav][4] == err, (uav, text)
            task.cancel()

    asyncio.run(main())


@pytest.mark.io
def test_watch_once_without_broker_exits_nonzero(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    watch.add_arguments(parser)
    args = parser.parse_args(["--once", "--mqtt", f"mqtt://127.0.0.1:{free_port()}",
                              "--timeout", "0.5"])
    assert watch.run(args) == 1
    assert "no MQTT broker reachable" in capsys.readouterr().err


# paho-mqtt 2.2 does not close its socket when the TLS handshake fails (`_ssl_wrap_socket`);
# CPython closes it on collection, with a ResourceWarning that pytest reports as unraisable.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.slow  # makes a CA and starts a TLS broker (~1.4 s)
@pytest.mark.io
def test_mqtts_with_ca_file(tmp_path: Any) -> None:
    import gc
    import shutil
    import subprocess

    from fleettrack.telemetry.mqtt import TlsOptions

    _need_mosquitto()
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed (needed to make a test certificate)")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout",
                    str(key), "-out", str(cert), "-subj", "/CN=127.0.0.1", "-addext",
                    "subjectAltName=IP:127.0.0.1", "-days", "1"],
                   check=True, capture_output=True, timeout=20)

    async def main(url: str) -> None:
        got: list[Received] = []
        c = TelemetryClient(url, "tls-uav", tls=TlsOptions(ca_file=str(cert)),
                            on_message=got.append, **FAST)
        c.subscribe(T.uav_state(1), qos=1)
        async with asyncio.TaskGroup() as tg:
            task = tg.create_task(c.run())
            await connected(c)
            c.publish(T.uav_state(1), state(1, 0), qos=1)
            await wait_until(lambda: bool(got), 5, "message over TLS")
            task.cancel()
        # Without the CA the server is not trusted: never connects, says why.
        untrusted = TelemetryClient(url, "tls-untrusted", **FAST)
        async with asyncio.TaskGroup() as tg:
            task = tg.create_task(untrusted.run())
            await wait_until(lambda: bool(untrusted.stats.last_error), 5, "TLS failure")
            assert not untrusted.connected
            assert "CERTIFICATE_VERIFY_FAILED" in untrusted.stats.last_error
            task.cancel()
        gc.collect()  # the leaked socket's warning lands here, under this test's filter

    with MosquittoProcess(tls_cert=str(cert), tls_key=str(key)) as m:
        assert m.url.startswith("mqtts://")
        asyncio.run(main(m.url))
    with pytest.raises(ValueError, match="mqtts"):
        TelemetryClient("mqtt://127.0.0.1:1", "x", tls=TlsOptions(insecure=True))


@pytest.mark.io
def test_lazy_payloads_are_built_once_as_they_go_out_and_never_when_dropped(
        amqtt_url: str) -> None:
    """A callable payload is built by the sender (once), never for a message the full queue
    dropped; one that cannot be encoded is counted in `stats.bad` and the rest still go."""
    topic = T.uav_state(5)
    built: list[int] = []

    def lazy(i: int, value: float = 1.0) -> Callable[[], dict[str, Any]]:
        def build() -> dict[str, Any]:
            built.append(i)
            return {"i": i, "v": value}
        return build

    async def main() -> None:
        got: list[dict[str, Any]] = []
        client = TelemetryClient(amqtt_url, "lazy-5", queue_size=10,
                                 on_message=lambda m: got.append(decode(m.payload)), **FAST)
        client.subscribe(topic, qos=1)
        for i in range(30):  # not connected yet: the queue keeps the newest 10, unbuilt
            client.publish(topic, lazy(i), qos=1)
        assert built == [] and (client.stats.queued, client.dropped) == (10, 20)
        client.publish(topic, lazy(-1, math.nan), qos=1)  # not JSON: counted, not sent
        client.publish(topic, lazy(99), qos=1)
        async with asyncio.TaskGroup() as tg:
            task = tg.create_task(client.run())
            await wait_until(lambda: bool(got) and got[-1]["i"] == 99, 10, "the last message")
            task.cancel()
        assert [m["i"] for m in got] == [*range(22, 30), 99]
        assert built == [*range(22, 30), -1, 99]  # each once, in order, the dropped never
        assert client.stats.bad == 1 and client.stats.sent == 9

    asyncio.run(main())
