"""The web view against a hostile page and bad numbers.

The origin policy is driven with Host and Origin headers as browsers send them; the
view with states and truth beyond physical range; the server over raw sockets (a
`Host: evil.example` request, a WebSocket upgrade from another origin or without the
run's token). Headless Chromium then loads a page from another origin
(``http://127.0.0.2:PORT``) that tries to read the view's page, open its WebSocket,
inject a fault and read positions, and a page under a rebound name
(``evil.example``, mapped to 127.0.0.1 by the browser's resolver rules), against a
live view fed by a real mosquitto: no socket, 0 faults injected, 0 positions read;
the view's own page in the same browser connects and its command goes out. A state
with x = 1e300 is dropped, counted, and a new page still draws its first frame.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest

from fleettrack.telemetry.topics import Topics, encode, state_payload, truth_payload
from fleettrack.web.checks import POSITION_LIMIT_M
from fleettrack.web.origin import OriginPolicy, split_host
from fleettrack.web.view import FleetView, nees2
from tests.web_helpers import need_browser_and_broker

T = Topics("default")
HANG_S = 40.0
"""Bound on each wait: a guard against hanging on a loaded machine, not a speed goal."""


def _state_obj(uav: int, t_s: float, x: list[float]) -> dict[str, Any]:
    return state_payload(uav=uav, seq=int(t_s * 10), t_s=t_s, x=x,
                         P=[[1.0, 0, 0, 0], [0, 4.0, 0, 0], [0, 0, 0.1, 0], [0, 0, 0, 0.1]],
                         link={uav % 8 + 1: {"age_s": 0.1, "loss": 0.0}},
                         pos_m=[x[0] + 30.0, x[1]], slot_m=[x[0] + 30.0, x[1]],
                         sent_unix_s=1000.0 + t_s)


def _truth(t_s: float, e: float, n: float) -> bytes:
    return encode(truth_payload(t_s=t_s, x_m=[e, n], v_mps=[0.0, 0.0]))


# --------------------------------------------------------------------------- the policy


def test_host_names_the_bound_address_and_nothing_else() -> None:
    loop = OriginPolicy("127.0.0.1", 8080, "t")
    for ok in ("127.0.0.1:8080", "localhost:8080", "LocalHost:8080", "[::1]:8080"):
        assert loop.host_ok(ok), ok
    for bad in ("evil.example:8080", "evil.example", "127.0.0.1", "127.0.0.1:8081",
                "127.0.0.2:8080", "localhost.evil.example:8080", "127.0.0.1:8080@evil.example",
                "127.0.0.1:8080/x", "", "[::1", "[zz::1]:8080", "127.0.0.1:99999", ":8080"):
        assert not loop.host_ok(bad), bad
    lan = OriginPolicy("192.168.1.5", 80, "t")
    assert lan.host_ok("192.168.1.5") and lan.host_ok("192.168.1.5:80")
    assert not lan.host_ok("localhost:80") and not lan.host_ok("evil.example")
    # a wildcard bind: any IP literal (it cannot be rebound), never a name but localhost
    anywhere = OriginPolicy("0.0.0.0", 8080, "t")
    for ok in ("10.0.0.7:8080", "[2001:db8::1]:8080", "localhost:8080"):
        assert anywhere.host_ok(ok), ok
    for bad in ("evil.example:8080", "10.0.0.7.nip.io:8080", "10.0.0.7:80"):
        assert not anywhere.host_ok(bad), bad
    # what the operator allows beside it: an SSH tunnel's local end, a proxy's name
    tunnel = OriginPolicy("127.0.0.1", 8080, "t", allowed=("localhost:9000", "view.lan"))
    assert tunnel.host_ok("localhost:9000") and tunnel.host_ok("view.lan:80")
    assert tunnel.host_ok("127.0.0.1:8080") and not tunnel.host_ok("localhost:9001")
    assert tunnel.check("localhost:9000", "http://localhost:9000", "t", socket=True) is None
    with pytest.raises(ValueError, match="--allow-host"):
        OriginPolicy("127.0.0.1", 8080, allowed=("http://x/",))
    v6 = OriginPolicy("::1", 8080, "t")
    assert v6.loopback and v6.host_ok("[::1]:8080") and v6.host_ok("127.0.0.1:8080")
    assert split_host("[::1]") == ("[::1]", 80) and split_host("a:b") is None


def test_a_bad_allow_host_is_an_error_before_serving() -> None:
    import argparse

    from tools.web import add_arguments, config_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    config = config_from_args(parser.parse_args(["--allow-host", "localhost:9000"]))
    assert config.allowed_hosts == ("localhost:9000",)
    with pytest.raises(ValueError, match="--allow-host must be host"):
        config_from_args(parser.parse_args(["--allow-host", "evil.example/x"]))


def test_the_socket_wants_the_pages_own_origin_and_the_token() -> None:
    p = OriginPolicy("127.0.0.1", 8080, "s3cret")
    host = "127.0.0.1:8080"
    assert p.check(host, "http://127.0.0.1:8080", "s3cret", socket=True) is None
    assert p.check(host, None, "s3cret", socket=True) is None  # not a browser: the token holds
    for origin in ("http://127.0.0.2:8080", "http://evil.example", "null", "https://127.0.0.1:8080",
                   "http://localhost:8080", "http://127.0.0.1:8081", "http://127.0.0.1:8080/x"):
        assert p.check(host, origin, "s3cret", socket=True) == "origin", origin
    for token in (None, "", "s3cre", "s3cret2", "S3CRET"):
        assert p.check(host, "http://127.0.0.1:8080", token, socket=True) == "token", token
    assert p.check("evil.example:8080", "http://evil.example:8080", "s3cret",
                   socket=True) == "host"
    assert p.check(host) is None and p.check(None) == "host"  # the page itself: Host only
    assert OriginPolicy("127.0.0.1", 1).token != OriginPolicy("127.0.0.1", 1).token


# --------------------------------------------------------------------------- the view


@pytest.mark.parametrize(("message", "change"), [
    ("state", lambda o: o["x"].__setitem__(0, 1e300)),
    ("state", lambda o: o["x"].__setitem__(3, -1e30)),
    ("state", lambda o: o["P"][1].__setitem__(1, -4.0)),
    ("state", lambda o: o["P"][0].__setitem__(1, 1e300)),
    ("state", lambda o: o["pos_m"].__setitem__(1, 1e300)),
    ("state", lambda o: o.__setitem__("t_s", 1e300)),
    ("state", lambda o: o["counters"].__setitem__("obs_rx", 10 ** 400)),
    ("truth", lambda o: o["x_m"].__setitem__(0, 1e300)),
    ("truth", lambda o: o["v_mps"].__setitem__(1, 1e300)),
], ids=["x", "velocity", "negative-variance", "P", "pos", "t", "counter", "truth-x",
        "truth-v"])
def test_numbers_out_of_physical_range_are_refused_and_counted(
        message: str, change: Callable[[dict[str, Any]], None]) -> None:
    v = FleetView(T)
    assert v.apply(T.sim_truth, _truth(1.0, 100.0, 200.0), 0.0)
    assert v.apply(T.uav_state(1), encode(_state_obj(1, 1.0, [103.0, 204.0, 0, 0])), 0.0)
    before = v.followers[1].rmse_m
    assert before == pytest.approx(5.0)
    obj = _state_obj(1, 1.1, [100.0, 200.0, 0, 0]) if message == "state" else \
        json.loads(_truth(1.1, 100.0, 200.0))
    change(obj)
    topic = T.uav_state(1) if message == "state" else T.sim_truth
    assert not v.apply(topic, json.dumps(obj), 1.0)
    assert (v.bad_messages, v.out_of_range) == (1, 1)
    assert "limit" in v.last_bad or "negative" in v.last_bad
    # nothing of it was taken: the score, the truth, the followers are as before
    assert v.followers[1].rmse_m == before and v.followers[1].states == 1
    assert len(v.truth) == 1 and v.truth_v == (0.0, 0.0)
    json.dumps(v.snapshot(1.0), allow_nan=False)  # a new page's first frame encodes
    # a far but physical state is taken (the limits are not the problem's scale)
    far = _state_obj(1, 1.2, [0.5 * POSITION_LIMIT_M, 200.0, 300.0, 0])
    assert v.apply(T.uav_state(1), encode(far), 1.1)


def test_no_nees_from_a_nearly_singular_covariance() -> None:
    # in range (the error within the position limit, P positive) but e' P^-1 e overflows
    assert nees2((2e7, 2e7), [[1e-300, 0.0], [0.0, 1e-10]]) is None
    assert nees2((1.0, 0.0), [[1.0, 0.0], [0.0, 1.0]]) == pytest.approx(0.5)


# --------------------------------------------------------------------------- the server


async def _raw(port: int, path: str, headers: dict[str, str]) -> tuple[int, bytes]:
    """One HTTP/1.1 request on a raw socket: (status, body); a 101 has no body read."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        head = "".join(f"{k}: {v}\r\n" for k, v in headers.items())
        writer.write(f"GET {path} HTTP/1.1\r\n{head}\r\n".encode())
        await writer.drain()
        async with asyncio.timeout(10):
            raw = await reader.readuntil(b"\r\n\r\n")
            status = int(raw.split(b" ", 2)[1])
            length = next((int(line.split(b":", 1)[1]) for line in raw.split(b"\r\n")
                           if line.lower().startswith(b"content-length:")), 0)
            body = await reader.readexactly(length) if status != 101 else b""
        return status, body
    finally:
        writer.close()
        with contextlib.suppress(ConnectionError):
            await writer.wait_closed()


UPGRADE = {"Upgrade": "websocket", "Connection": "Upgrade", "Sec-WebSocket-Version": "13",
           "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ=="}


@contextlib.asynccontextmanager
async def _served(mqtt_url: str | None = None) -> AsyncIterator[Any]:
    from fleettrack.web.server import WebConfig, WebServer

    server = WebServer(WebConfig(port=0, mqtt_url=mqtt_url))
    ready = asyncio.Event()
    task = asyncio.create_task(server.run(lambda _port: ready.set()), name="web-under-test")
    try:
        async with asyncio.timeout(HANG_S):
            await ready.wait()
        yield server
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


@pytest.mark.io
def test_a_foreign_host_gets_no_page_and_a_foreign_socket_no_upgrade() -> None:
    from tests.web_helpers import page_token

    async def main() -> None:
        async with _served() as server:
            port = server.port
            own = f"127.0.0.1:{port}"
            # DNS rebinding: the attacker's name, with or without our port
            for host in ("evil.example", f"evil.example:{port}"):
                for path in ("/", "/app.js"):
                    status, body = await _raw(port, path, {"Host": host})
                    assert status == 421 and b"<html" not in body and b"WebSocket" not in body, \
                        (host, path, status)
            status, body = await _raw(port, "/", {"Host": own, "Connection": "close"})
            assert status == 200
            token = page_token(body.decode())
            status, body = await _raw(port, "/", {"Host": f"localhost:{port}"})
            assert status == 200 and page_token(body.decode()) == token
            ws = f"/ws?token={token}"
            status, _ = await _raw(port, ws, {"Host": f"evil.example:{port}", **UPGRADE})
            assert status == 421
            status, _ = await _raw(port, ws, {"Host": own, "Origin": "http://127.0.0.2:9",
                                              **UPGRADE})
            assert status == 403
            status, _ = await _raw(port, "/ws?token=guess", {"Host": own, **UPGRADE})
            assert status == 403
            assert server.refusals == {"host": 5, "origin": 1, "token": 1}
            assert server.pages == {}
            # the page's own socket: Origin its own, the token it carries
            status, _ = await _raw(port, ws, {"Host": own, "Origin": f"http://{own}", **UPGRADE})
            assert status == 101

    asyncio.run(main())


@pytest.mark.io
def test_a_frame_that_is_not_strict_json_is_dropped_and_counted() -> None:
    """The second line: were a non-finite number to get into the view, the frame holding
    it is not sent (and a new page still gets its hello), and the server serves on."""
    import aiohttp

    from tests.web_helpers import page_token

    async def main() -> None:
        async with _served() as server, aiohttp.ClientSession() as http:
            base = f"http://127.0.0.1:{server.port}"
            async with http.get(base + "/") as r:
                token = page_token(await r.text())
            server.view.apply(T.uav_state(1), encode(_state_obj(1, 1.0, [0, 0, 0, 0])), 0.0)
            server.view.followers[1].sum_err2, server.view.followers[1].n_scored = math.inf, 1
            async with http.ws_connect(f"{base}/ws?token={token}") as ws:
                assert (await ws.receive_json(timeout=10))["type"] == "hello"
                async with asyncio.timeout(10):
                    while server.frames_dropped < 1:
                        await asyncio.sleep(0.01)
                assert server.frames_dropped == 1
                server.view.followers[1].sum_err2 = 4.0  # the bug gone: frames flow again
                server.view.apply(T.uav_state(2), encode(_state_obj(2, 1.0, [0, 0, 0, 0])), 0.0)
                await ws.send_json({"type": "ready"})
                server.wake.set()
                frame = await ws.receive_json(timeout=10)
                assert frame["type"] == "frame" and frame["uavs"][0]["rmse"] == 2.0

    asyncio.run(main())


# --------------------------------------------------------------------------- a real browser

HOSTILE = """<!doctype html><html><head><meta charset="utf-8"><title>cat pictures</title></head>
<body><script>
"use strict";
const target = "127.0.0.1:WEBPORT";
const r = window.result = {opened: 0, messages: 0, positions: 0, closed: 0, page_read: false,
                           token: null, done: false};
async function attack() {
  try {  // our page, to read its token: the same-origin policy says no
    const page = await (await fetch(`http://${target}/`)).text();
    r.page_read = true;
    const m = page.match(/ft-token" content="([^"]+)"/);
    r.token = m ? m[1] : null;
  } catch (e) { r.page_read = false; }
  const urls = [`ws://${target}/ws`, `ws://${target}/ws?token=${r.token || "guess"}`];
  for (const url of urls) {
    await new Promise((resolve) => {
      const ws = new WebSocket(url);
      ws.onopen = () => {
        r.opened += 1;
        ws.send(JSON.stringify({type: "inject", action: "inject", kind: "cn", uav: 6, peer: 7,
                                cid: "hostile"}));
        ws.send(JSON.stringify({type: "ready"}));
        setTimeout(() => ws.close(), 1500);  // long enough to read frames and inject
      };
      ws.onmessage = (ev) => {
        r.messages += 1;
        const m = JSON.parse(ev.data);
        for (const u of m.uavs || []) if (u.x && u.x.length) r.positions += 1;
      };
      ws.onclose = () => { r.closed += 1; resolve(); };
    });
  }
  r.done = true;
}
attack();
</script></body></html>"""




async def _until(pred: Callable[[], Any], what: str, timeout_s: float = HANG_S) -> Any:
    """Await `pred()` true (it may block: it runs in a thread), bounded."""
    try:
        async with asyncio.timeout(timeout_s):
            while True:
                value = await asyncio.to_thread(pred)
                if value:
                    return value
                await asyncio.sleep(0.1)
    except TimeoutError:
        raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}") from None


@contextlib.asynccontextmanager
async def _live(broker_url: str) -> AsyncIterator[tuple[Any, Any, list[Any]]]:
    """The view served live from `broker_url`, a publisher, and what a spy sees on the
    command topic."""
    from fleettrack.telemetry.mqtt import TelemetryClient

    commands: list[Any] = []
    pub = TelemetryClient(broker_url, "test-pub", timeout_s=3.0)
    spy = TelemetryClient(broker_url, "test-spy", timeout_s=3.0, on_message=commands.append)
    spy.subscribe(T.cmd_fault, qos=1)
    async with _served(broker_url) as server, asyncio.TaskGroup() as tg:
        tasks = [tg.create_task(c.run(), name=c.client_id) for c in (pub, spy)]
        await _until(lambda: pub.connected and spy.connected and server.view.broker,
                     "the MQTT clients")
        try:
            yield server, pub, commands
        finally:
            for task in tasks:
                task.cancel()


def _publish_fleet(pub: Any, uavs: range) -> None:
    pub.publish(T.sim_truth, _truth(1.0, 100.0, 200.0), qos=1)
    for uav in uavs:
        pub.publish(T.uav_state(uav), encode(_state_obj(uav, 1.0, [100.0 + uav, 200.0, 0, 0])),
                    qos=1)


@pytest.mark.io
@pytest.mark.timeout(180)
def test_a_page_of_another_origin_gets_no_socket_in_chromium() -> None:
    """A page from http://127.0.0.2 and one under a rebound name: no WebSocket, 0 faults
    injected, 0 positions read; the view's own page connects and its command goes out."""
    need_browser_and_broker()
    from aiohttp import web

    from fleettrack.telemetry.broker import MosquittoProcess
    from tests.web_helpers import chromium

    async def main(broker_url: str) -> None:
        async with _live(broker_url) as (server, pub, commands):
            _publish_fleet(pub, range(1, 4))
            await _until(lambda: len(server.view.followers) == 3, "three followers in the view")
            port = server.port
            page = HOSTILE.replace("WEBPORT", str(port))

            async def serve_hostile(_request: web.Request) -> web.Response:
                return web.Response(text=page, content_type="text/html")

            hostile = web.Application()
            hostile.router.add_get("/", serve_hostile)
            runner = web.AppRunner(hostile, access_log=None)
            await runner.setup()
            site = web.TCPSite(runner, "127.0.0.2", 0)
            await site.start()
            hostile_port = runner.addresses[0][1]
            try:
                flags = ["--host-resolver-rules=MAP evil.example 127.0.0.1",
                         "--disable-features=HttpsUpgrades"]  # plain http, as the attacker
                with chromium(flags) as driver:
                    await asyncio.to_thread(driver.get, f"http://127.0.0.2:{hostile_port}/")
                    result = await _until(lambda: driver.execute_script(
                        "return window.result && window.result.done && window.result"),
                        "the hostile page's attempts")
                    assert result["opened"] == 0, result
                    assert result["messages"] == 0 and result["positions"] == 0, result
                    assert result["closed"] == 2 and not result["page_read"], result
                    # DNS rebinding: our server under the attacker's name gives no page
                    await asyncio.to_thread(driver.get, f"http://evil.example:{port}/")
                    rebound = await asyncio.to_thread(lambda: driver.page_source)
                    assert "ft-token" not in rebound and server.policy.token not in rebound
                    assert await asyncio.to_thread(
                        driver.execute_script, "return typeof window.ftState") == "undefined"
                    # the view's own page, in the same browser: it connects, reads, commands
                    await asyncio.to_thread(driver.get, f"http://127.0.0.1:{port}/")
                    await _until(lambda: driver.execute_script(
                        "return ftStats.frames > 0 && ftState.uavs.size === 3"),
                        "the own page's first frame")
                    await asyncio.to_thread(driver.execute_script, (
                        "send({type: 'inject', action: 'inject', kind: 'cn', uav: 2, peer: 3, "
                        "cid: 'own'})"))
                    await _until(lambda: commands, "the own page's command on MQTT")
            finally:
                await runner.cleanup()
            assert server.refusals["origin"] == 2, server.refusals
            assert server.refusals["host"] >= 1, server.refusals  # the rebound page
            # 0 faults injected: the one command on the topic is the own page's (the
            # hostile's, sent first over the same connection, would have come first)
            sent = [json.loads(m.payload) for m in commands]
            assert [(c["id"], c["kind"], c["uav"]) for c in sent] == [("own", "cn", 2)]
            assert list(server.view.commands) == ["own"]

    with MosquittoProcess() as broker:
        asyncio.run(main(broker.url))


@pytest.mark.io
@pytest.mark.timeout(180)
def test_a_state_of_1e300_is_dropped_and_a_new_page_draws_its_first_frame() -> None:
    need_browser_and_broker()
    from fleettrack.telemetry.broker import MosquittoProcess
    from tests.web_helpers import chromium

    async def main(broker_url: str) -> None:
        async with _live(broker_url) as (server, pub, _commands):
            _publish_fleet(pub, range(1, 3))
            bad = _state_obj(1, 1.1, [100.0, 200.0, 0, 0])
            bad["x"][0] = 1e300
            pub.publish(T.uav_state(1), encode(bad), qos=1)
            after = _state_obj(2, 1.1, [100.0, 200.0, 0, 0])  # published after the bad one
            pub.publish(T.uav_state(2), encode(after), qos=1)
            await _until(lambda: 2 in server.view.followers and
                         server.view.followers[2].states == 2, "the state after the bad one")
            assert [server.view.followers[i].rmse_m for i in (1, 2)] == \
                [pytest.approx(1.0), pytest.approx(math.sqrt(2.0))]
            assert server.view.out_of_range == 1
            with chromium() as driver:
                await asyncio.to_thread(driver.get, f"http://127.0.0.1:{server.port}/")
                await _until(lambda: driver.execute_script(
                    "return ftStats.frames > 0 && ftState.uavs.size === 2 && "
                    "[...ftState.uavs.values()].every(u => Number.isFinite(u.rmse))"),
                    "the new page's first frame with both followers scored")
                assert await asyncio.to_thread(
                    driver.execute_script, "return ftStats.errors") == []
            assert server.frames_dropped == 0

    with MosquittoProcess() as broker:
        asyncio.run(main(broker.url))


# --------------------------------------------------------------------------- presence


def test_a_spoofed_retained_offline_status_does_not_stick() -> None:
    """Anyone may publish a retained "offline" on the broker; the view believes the data:
    the next truth (a state, for a follower) says the process is online, for a page that
    connects later too, while a process really gone (no data after) stays offline."""
    from fleettrack.telemetry.topics import status_payload

    v = FleetView(T)
    v.apply(T.sim_status, encode(status_payload(True, "sim")), 0.0)
    v.apply(T.uav_status(1), encode(status_payload(True, "uav-1")), 0.0)
    v.apply(T.uav_status(2), encode(status_payload(True, "uav-2")), 0.0)
    v.apply(T.sim_truth, _truth(1.0, 100.0, 200.0), 0.1)
    spoof = encode(status_payload(False, "sim", "will"))
    assert v.apply(T.sim_status, spoof, 0.2) and v.sim_online is False
    assert v.apply(T.uav_status(1), encode(status_payload(False, "uav-1", "will")), 0.2)
    assert v.apply(T.uav_status(2), encode(status_payload(False, "uav-2", "will")), 0.2)
    v.apply(T.sim_truth, _truth(1.1, 100.0, 200.0), 0.3)
    v.apply(T.uav_state(1), encode(_state_obj(1, 1.1, [100.0, 200.0, 0, 0])), 0.3)
    assert v.sim_online is True and v.followers[1].online is True
    assert v.followers[2].online is False  # really gone: nothing of it came after
    snap = v.snapshot(0.4)
    assert snap["sim"] is True
    assert {u["uav"]: u["online"] for u in snap["uavs"]} == {1: True, 2: False}
    texts = [t for _, t in v.notices]
    assert texts[-2:] == ["simulator online (its truth arrives)",
                          "UAV 1 back online (its states arrive)"]


def test_the_terminal_dashboard_believes_the_data_too() -> None:
    """`fleettrack watch` folds presence as the web view does."""
    from fleettrack.telemetry.topics import status_payload
    from tools.watch import DashboardModel

    m = DashboardModel(T)
    m.apply(T.sim_status, encode(status_payload(False, "sim", "will")), 0.0)  # the spoof
    m.apply(T.uav_status(1), encode(status_payload(False, "uav-1", "will")), 0.0)
    m.apply(T.uav_status(2), encode(status_payload(False, "uav-2", "will")), 0.0)
    assert m.sim_online is False and m.uavs[1].online is False
    m.apply(T.sim_truth, _truth(1.0, 100.0, 200.0), 0.1)
    m.apply(T.uav_state(1), encode(_state_obj(1, 1.0, [100.0, 200.0, 0, 0])), 0.1)
    assert m.sim_online is True and m.uavs[1].online is True
    assert m.uavs[2].online is False
