"""The web server of the live view: a thin asyncio shell around `FleetView`.

Why aiohttp: it serves plain HTTP (the page and its assets) and WebSockets
(the live frames, the page's commands) from one small server on the same
asyncio loop as the project's MQTT client (aiomqtt), with no second thread,
no ASGI layer and no framework to configure; its test client and its
`web.AppRunner` start and stop it cleanly inside a TaskGroup.

One `asyncio.TaskGroup` runs, as named tasks: the HTTP site, the MQTT
connection (`TelemetryClient`, which reconnects by itself with capped
backoff), the pusher (one JSON frame to every open page as soon as the view
changed, at most `frame_hz` a second), and the broker watch (tells the page
when the broker goes away and comes back). In replay mode a replay task takes
the MQTT client's place and feeds the recorded run's messages into the same
view. Pages are served on loopback by default; every asset comes from
`fleettrack/web/static/` (no CDN, no map tiles).

Only the fleet's own page talks to it (`fleettrack.web.origin`): a request whose
`Host` is not this server's gets 421 (DNS rebinding), a WebSocket from another
`Origin` or without the run's token (carried by the served page) gets 403, and
each refusal is counted (`refusals`). A frame that cannot be encoded as strict
JSON is dropped and counted (`frames_dropped`), never sent.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import time
from collections.abc import AsyncIterator, Callable, Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from fleettrack.ratelog import RateLimitedLog
from fleettrack.telemetry.topics import Topics
from fleettrack.web.commands import RequestError, describe, fault_command, replay_request
from fleettrack.web.origin import REFUSALS, OriginPolicy
from fleettrack.web.replay import ReplayClock, Timeline
from fleettrack.web.view import FleetView, merge_frames

log = logging.getLogger(__name__)

STATIC = Path(__file__).resolve().parent / "static"
ASSETS = {"/": "index.html", "/app.js": "app.js", "/style.css": "style.css"}
_TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css"}
ACK_TIMEOUT_S = 5.0
TOKEN_MARK = b"{{token}}"
"""Where index.html carries the run's token (see `fleettrack.web.origin`)."""
HEADERS = {"Cache-Control": "no-cache", "X-Frame-Options": "DENY",
           "Content-Security-Policy": "frame-ancestors 'none'"}
"""On every asset: no page of another origin frames ours (and clicks its buttons)."""
FAVICON = (b'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 16 16">'
           b'<circle cx="8" cy="8" r="6" fill="none" stroke="#1d2430" stroke-width="2"/>'
           b'<circle cx="8" cy="8" r="2" fill="#e02020"/></svg>')


@dataclass(frozen=True, slots=True)
class WebConfig:
    """The server's whole configuration, built once at the entry point."""

    host: str = "127.0.0.1"
    port: int = 8080
    mqtt_url: str | None = "mqtt://127.0.0.1:1883"
    mqtt_credentials: Any = None
    """`MqttCredentials` for the broker, or None (anonymous)."""
    mqtt_tls: Any = None
    """`TlsOptions` for an mqtts:// broker, or None (the system's certificates)."""
    fleet: str = "default"
    timeline: Timeline | None = None  # replay mode when set
    replay_speed: float = 1.0
    replay_autoplay: bool = True
    frame_hz: float = 30.0
    send_timeout_s: float = 2.0
    allowed_hosts: tuple[str, ...] = ()
    """Host values accepted beside the bound address's (`OriginPolicy.allowed`)."""


@dataclass(slots=True)
class _Page:
    """One open page: it takes its next frame once it says it drew the last (``ready``);
    what changed meanwhile waits, merged, in `pending`. A slow browser so never has a
    queue of stale frames: it gets the newest state, late but whole."""

    ready: bool = False
    pending: dict[str, Any] | None = None


class WebServer:
    def __init__(self, config: WebConfig, clock: Callable[[], float] = time.time) -> None:
        self.config = config
        self.topics = Topics(config.fleet)
        self.clock = clock
        self.view = FleetView(self.topics)
        self.pages: dict[web.WebSocketResponse, _Page] = {}
        self.wake = asyncio.Event()
        self.client: Any = None
        self.replay: ReplayClock | None = None
        if config.timeline is not None:
            self.replay = ReplayClock(config.timeline.t_end_s, speed=config.replay_speed)
        elif config.mqtt_url:
            from fleettrack.telemetry.mqtt import TelemetryClient

            self.client = TelemetryClient(
                config.mqtt_url, f"web-{time.monotonic_ns() % 10**9}", on_message=self._on_mqtt,
                credentials=config.mqtt_credentials, tls=config.mqtt_tls,
                rx_queue_size=10000, timeout_s=3.0, backoff_initial_s=0.1, backoff_max_s=2.0)
            self.client.subscribe(self.topics.everything, qos=0)
        self.frames_sent = 0
        self.frames_dropped = 0
        """Frames not sent: they could not be encoded as strict JSON (a bug, or bad input)."""
        self.port: int | None = None
        self.policy = OriginPolicy(config.host, config.port,  # the port is set once bound
                                   allowed=config.allowed_hosts)
        self.refusals = dict.fromkeys(REFUSALS, 0)
        self._refusal_log = RateLimitedLog(log)
        self._frame_log = RateLimitedLog(log)

    # -- the app ------------------------------------------------------------------------

    def app(self) -> web.Application:
        app = web.Application(middlewares=[self._guard])
        for route in ASSETS:
            app.router.add_get(route, self._asset)
        app.router.add_get("/ws", self._socket)
        app.router.add_get("/favicon.ico", self._favicon)
        return app

    @web.middleware
    async def _guard(self, request: web.Request, handler: Any) -> web.StreamResponse:
        """Every request: Host checked; on /ws, Origin and token too (see the module doc)."""
        socket = request.path == "/ws"
        refusal = self.policy.check(request.headers.get("Host"), request.headers.get("Origin"),
                                    request.query.get("token"), socket=socket)
        if refusal is None:
            return await handler(request)
        self.refusals[refusal] += 1
        self._refusal_log.warning(
            "refused %s %s: %s (Host %r, Origin %r; %d refused so far)", request.method,
            request.path, refusal, request.headers.get("Host"), request.headers.get("Origin"),
            sum(self.refusals.values()))
        if refusal == "host":
            return web.Response(status=421, text="421: this server does not serve that Host\n")
        return web.Response(status=403, text=f"403: {refusal} refused\n")

    async def _asset(self, request: web.Request) -> web.Response:
        name = ASSETS[request.path]
        body = (STATIC / name).read_bytes()
        headers = HEADERS
        if name == "index.html":  # the run's token; a page of another origin cannot read it
            body = body.replace(TOKEN_MARK, self.policy.token.encode())
            headers = {**HEADERS, "Cache-Control": "no-store"}
        return web.Response(body=body, content_type=_TYPES[Path(name).suffix], headers=headers)

    async def _favicon(self, request: web.Request) -> web.Response:
        return web.Response(body=FAVICON, content_type="image/svg+xml")

    def _hello(self) -> dict[str, Any]:
        return {"type": "hello", "mode": "replay" if self.replay else "live",
                "fleet": self.topics.fleet, "server_unix_s": self.clock()}

    async def _socket(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=10.0)
        await ws.prepare(request)
        await ws.send_str(json.dumps(self._hello()))
        first = self._encode_or_drop(self._frame(full=True, peek=True))
        if first is not None:
            await ws.send_str(first)
        self.pages[ws] = _Page()
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    await self._request(ws, msg.data)
        finally:
            self.pages.pop(ws, None)
        return ws

    async def _request(self, ws: web.WebSocketResponse, text: str) -> None:
        try:
            req = json.loads(text)
            if not isinstance(req, dict):
                raise RequestError("a request must be a JSON object")
            kind = req.get("type")
            if kind == "ready":
                page = self.pages.get(ws)
                if page is not None:
                    page.ready = True
                    if page.pending is None:
                        return
            elif kind == "inject":
                self._inject(req)
            elif kind == "replay":
                self._control(req)
            else:
                raise RequestError(f"unknown request type {kind!r}")
        except (RequestError, json.JSONDecodeError) as exc:
            await ws.send_str(json.dumps({"type": "error", "text": str(exc)}))
        self.wake.set()

    def _inject(self, req: dict[str, Any]) -> None:
        if self.client is None:
            raise RequestError("fault buttons need a live fleet (this is a replay)")
        cid = req.get("cid")
        ok_cid = isinstance(cid, str) and 0 < len(cid) <= 32 and cid.isalnum()
        cmd = fault_command(req, command_id=cid if ok_cid else None)
        self.view.command_sent(cmd, describe(cmd), self.clock())
        self.client.publish(self.topics.cmd_fault, cmd.to_payload(), qos=1)

    def _control(self, req: dict[str, Any]) -> None:
        if self.replay is None:
            raise RequestError("replay controls need a replay (fleettrack web --tlog RUN.tlog)")
        r = replay_request(req)
        self._replay_step()  # time so far at the old speed / position
        if r.action == "play":
            self.replay.play(self.clock())
        elif r.action == "pause":
            self.replay.pause()
        elif r.action == "speed":
            assert r.value is not None
            self.replay.set_speed(r.value)
        elif r.action == "seek":
            assert r.value is not None
            self.replay.seek(r.value)
        self._replay_step()

    # -- live data ----------------------------------------------------------------------

    def _on_mqtt(self, message: Any) -> None:
        if self.view.apply(message.topic, message.payload, self.clock()):
            self.wake.set()

    def _frame(self, full: bool = False, peek: bool = False) -> dict[str, Any]:
        now = self.clock()
        self.view.expire_commands(now, ACK_TIMEOUT_S)
        frame = self.view.snapshot(now) if peek else self.view.frame(now, full=full)
        if self.replay is not None:
            frame["replay"] = self.replay.as_dict()
        return frame

    @staticmethod
    def _encode(frame: dict[str, Any]) -> str:
        return json.dumps(frame, separators=(",", ":"), allow_nan=False)

    def _encode_or_drop(self, frame: dict[str, Any]) -> str | None:
        """The frame as strict JSON; None, counted and logged, when it holds a non-finite
        number (the view refuses what would make one; this is the second line)."""
        try:
            return self._encode(frame)
        except ValueError as exc:
            self.frames_dropped += 1
            self._frame_log.warning("frame not sent: %s (%d dropped so far)", exc,
                                    self.frames_dropped)
            return None

    async def _pusher(self) -> None:
        period = 1.0 / self.config.frame_hz
        last = 0.0
        while True:
            await self.wake.wait()
            wait = last + period - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            self.wake.clear()
            last = time.monotonic()
            if not self.pages:
                continue
            frame = self._frame() if self.view.dirty or self.replay else None
            sends = []
            for ws, page in list(self.pages.items()):
                if frame is not None:
                    page.pending = merge_frames(page.pending, frame)
                if page.ready and page.pending is not None:
                    text = self._encode_or_drop(page.pending)
                    if text is None:
                        page.pending = None
                        continue
                    page.ready, page.pending = False, None
                    sends.append(self._send(ws, text))
            if sends:
                await asyncio.gather(*sends)
                self.frames_sent += len(sends)

    async def _send(self, ws: web.WebSocketResponse, text: str) -> None:
        try:
            async with asyncio.timeout(self.config.send_timeout_s):
                await ws.send_str(text)
        except (TimeoutError, ConnectionError, RuntimeError):
            self.pages.pop(ws, None)  # a page that cannot take a frame is dropped; it reconnects
            with contextlib.suppress(Exception):
                await ws.close()

    async def _broker_watch(self) -> None:
        while True:
            stats = self.client.stats
            self.view.set_broker(stats.connected, self.clock(), stats.last_error)
            if self.view.dirty:
                self.wake.set()
            await asyncio.sleep(0.1)

    async def _commands_watch(self) -> None:
        while True:
            await asyncio.sleep(0.25)
            if self.view.expire_commands(self.clock(), ACK_TIMEOUT_S):
                self.wake.set()

    # -- replay -------------------------------------------------------------------------

    def _replay_step(self) -> None:
        assert self.replay is not None and self.config.timeline is not None
        now = self.clock()
        t0, t1, reset = self.replay.advance(now)
        if reset:
            self.view = FleetView(self.topics)
            self.view.mark_reset()
        if t1 > t0 or reset:
            for _t, message, uav, obj in self.config.timeline.between(t0, t1):
                self.view.apply_message(message, uav, obj, now)
            self.wake.set()

    async def _replayer(self) -> None:
        assert self.replay is not None
        if self.config.replay_autoplay:
            self.replay.play(self.clock())
        self._replay_step()  # statuses and faults at t = 0
        last = None
        while True:
            await asyncio.sleep(1.0 / self.config.frame_hz)
            self._replay_step()
            state = self.replay.as_dict()
            if state != last:  # the page's slider follows even when nothing else changed
                last = state
                self.wake.set()

    # -- run ----------------------------------------------------------------------------

    @contextlib.asynccontextmanager
    async def serving(self, ready: Callable[[int], None] | None = None) -> AsyncIterator[int]:
        """The HTTP site, listening (its port; `ready(port)` once it listens) until the
        block ends; then the pages are closed and the site stopped. OSError if it cannot
        listen (the port is taken, the address is not ours)."""
        runner = web.AppRunner(self.app(), handle_signals=False, access_log=None)
        await runner.setup()
        try:
            site = web.TCPSite(runner, self.config.host, self.config.port)
            await site.start()
            server = getattr(site, "_server", None)
            sockets = getattr(server, "sockets", None) or []
            self.port = sockets[0].getsockname()[1] if sockets else self.config.port
            self.policy = dataclasses.replace(self.policy, port=self.port)
            if ready is not None:
                ready(self.port)
            yield self.port
        finally:
            for ws in list(self.pages):
                with contextlib.suppress(Exception):
                    await ws.close()
            await runner.cleanup()

    def tasks(self) -> dict[str, Callable[[], Coroutine[Any, Any, None]]]:
        """The server's named tasks, to run while `serving` (each runs until cancelled)."""
        tasks: dict[str, Callable[[], Coroutine[Any, Any, None]]] = {
            "web-pusher": self._pusher}
        if self.replay is not None:
            tasks["web-replay"] = self._replayer
        elif self.client is not None:
            tasks["web-mqtt"] = self.client.run
            tasks["web-broker-watch"] = self._broker_watch
            tasks["web-commands"] = self._commands_watch
        return tasks

    async def run(self, ready: Callable[[int], None] | None = None) -> None:
        """Serve until cancelled; `ready(port)` once the site listens. (`fleettrack web`
        runs `tasks` under `fleettrack.runtime.run_until_stopped` instead: a task that
        swallows a cancel, as the MQTT client's connect can on Python 3.11, is cancelled
        again there rather than holding the process.)"""
        async with self.serving(ready), asyncio.TaskGroup() as tg:
            for name, task in self.tasks().items():
                tg.create_task(task(), name=name)
