"""The MQTT adapter: the only module of the project that imports aiomqtt.

`TelemetryClient` is a long-lived connection run as one task of the caller's
`asyncio.TaskGroup`::

    tele = TelemetryClient("mqtt://127.0.0.1:1883", client_id="uav-3",
                           status_topic=topics.uav_status(3))
    async with asyncio.TaskGroup() as tg:
        tg.create_task(tele.run(), name="telemetry")
        tele.publish(topics.uav_state(3), payload)      # never waits for the network

- `publish()` only appends to a bounded queue; when it is full the OLDEST
  message is dropped and counted (`stats.dropped`). A sender task drains the
  queue while connected; a message whose send fails goes back to the front.
- On connection loss the client reconnects with capped, jittered exponential
  backoff, publishes its retained "online" status again and resubscribes
  before it resumes sending. The broker publishes the retained "offline" last
  will if the process dies; a clean cancel publishes "offline" itself.
- Received messages (from `subscribe()` filters) go to the `on_message`
  callback if one is given, else to the bounded `messages()` async iterator.
  A message that matches none of this client's own filters (some brokers push
  retained messages that match another session's filters) is dropped and
  counted (`stats.unmatched`), never handed on.
- Every network wait is bounded (`timeout_s`); cancelling `run()` is clean.

If the broker is down the caller never notices beyond the counters: MQTT is
the ground's view, never the flight path.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import random
import socket
import ssl
from collections.abc import AsyncIterator, Callable, Mapping
from dataclasses import dataclass
from typing import Any
from urllib.parse import unquote, urlsplit

import aiomqtt

from fleettrack.ratelog import RateLimitedLog
from fleettrack.telemetry.credentials import PASSWORD_ENV, USERNAME_ENV, MqttCredentials
from fleettrack.telemetry.topics import PayloadError, encode, status_payload

log = logging.getLogger(__name__)

Payload = bytes | bytearray | str | Mapping[str, Any]
MessageCallback = Callable[["Received"], None]


@dataclass(frozen=True, slots=True)
class BrokerUrl:
    """``mqtt://[user@]host[:port]`` or ``mqtts://...`` (TLS), parsed. A password is
    never in a URL (`parse_broker_url` refuses one): see `credentials`."""

    scheme: str
    host: str
    port: int
    username: str | None = None

    @property
    def tls(self) -> bool:
        return self.scheme == "mqtts"

    def __str__(self) -> str:
        user = f"{self.username}@" if self.username else ""
        return f"{self.scheme}://{user}{self.host}:{self.port}"


def parse_broker_url(url: str) -> BrokerUrl:
    """Parse a broker URL; raise ValueError naming what is wrong. A URL with a password
    is refused (without echoing it): the command line of every fleet process would show
    it; credentials come from a file or the environment (`credentials`)."""
    parts = urlsplit(url)
    if parts.password is not None:
        raise ValueError(
            "the broker URL holds a password, which `ps` would show for every process; "
            "drop it from the URL and give it with --mqtt-credentials FILE (user:password, "
            f"mode 0600) or {PASSWORD_ENV} and {USERNAME_ENV} in the environment")
    if parts.scheme not in ("mqtt", "mqtts"):
        raise ValueError(f"broker URL must start with mqtt:// or mqtts://, got {url!r}")
    if not parts.hostname:
        raise ValueError(f"broker URL has no host: {url!r}")
    try:
        port = parts.port
    except ValueError:
        raise ValueError(f"broker URL has a bad port: {url!r}") from None
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ValueError(f"broker URL takes no path or query: {url!r}")
    return BrokerUrl(
        scheme=parts.scheme,
        host=parts.hostname,
        port=port or (8883 if parts.scheme == "mqtts" else 1883),
        username=unquote(parts.username) if parts.username else None,
    )


@dataclass(frozen=True, slots=True)
class TlsOptions:
    """TLS settings for ``mqtts://``: CA bundle, client certificate/key, and `insecure`
    (skip certificate and hostname verification: for test brokers only)."""

    ca_file: str | None = None
    cert_file: str | None = None
    key_file: str | None = None
    insecure: bool = False

    def context(self) -> ssl.SSLContext:
        ctx = ssl.create_default_context(cafile=self.ca_file)
        if self.cert_file:
            ctx.load_cert_chain(self.cert_file, self.key_file)
        if self.insecure:
            ctx.check_hostname = False
            ctx.verify_mode = ssl.CERT_NONE
        return ctx


def tls_options_of(url: str, ca_file: str | None) -> TlsOptions | None:
    """``--mqtt-ca``, checked at a process's entry point: TLS options trusting `ca_file`
    for an mqtts:// `url`; None without one. ValueError (one line) for a plain mqtt://
    URL or a file that is no PEM certificate."""
    if ca_file is None:
        return None
    if not parse_broker_url(url).tls:
        raise ValueError(f"--mqtt-ca is for an mqtts:// broker, not {url}")
    try:
        ssl.create_default_context(cafile=ca_file)
    except (OSError, ssl.SSLError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise ValueError(f"--mqtt-ca {ca_file}: not a readable PEM certificate ({why})") from None
    return TlsOptions(ca_file=ca_file)


@dataclass(frozen=True, slots=True)
class Received:
    """A message from the broker."""

    topic: str
    payload: bytes
    retain: bool = False
    qos: int = 0


@dataclass(frozen=True, slots=True)
class TelemetryStats:
    connected: bool
    queued: int  # waiting to be sent now
    published: int  # accepted by publish()
    sent: int  # handed to the broker (QoS 1: acknowledged)
    dropped: int  # oldest messages thrown away because the queue was full
    received: int
    rx_dropped: int  # received messages thrown away (incoming queue full)
    unmatched: int  # received messages matching none of our filters, thrown away
    callback_errors: int
    connects: int  # successful connections (1 + reconnects)
    connect_failures: int
    last_error: str
    bad: int = 0  # lazy payloads that could not be built or encoded, not sent


def topic_matches(topic: str, topic_filter: str) -> bool:
    """MQTT filter matching: ``+`` is one level, a final ``#`` any rest (also none);
    a wildcard first level never matches a ``$``-topic (MQTT 3.1.1 s. 4.7.2)."""
    levels = topic.split("/")
    wanted = topic_filter.split("/")
    if wanted[0] == "$share" and len(wanted) > 2:
        wanted = wanted[2:]
    if topic.startswith("$") and wanted[0] in ("+", "#"):
        return False
    for i, w in enumerate(wanted):
        if w == "#":
            return True
        if i >= len(levels) or (w != "+" and w != levels[i]):
            return False
    return len(levels) == len(wanted)


def backoff_delay_s(attempt: int, rng: random.Random, initial_s: float = 0.1,
                    cap_s: float = 5.0) -> float:
    """Capped exponential backoff with jitter in [50 %, 100 %] of the step."""
    step = min(cap_s, initial_s * (2.0 ** min(attempt, 30)))
    return step * rng.uniform(0.5, 1.0)


class _Outgoing:
    """A queued message. Its payload is bytes, or a callable giving the mapping, built and
    encoded the first time `payload` is read: by the sender as it goes out, so a message
    dropped from a full queue before then is never built (PayloadError/ValueError if the
    callable's payload cannot be encoded)."""

    __slots__ = ("topic", "_data", "_build", "qos", "retain")

    def __init__(self, topic: str, payload: bytes | Callable[[], Mapping[str, Any]], qos: int,
                 retain: bool) -> None:
        self.topic, self.qos, self.retain = topic, qos, retain
        if callable(payload):
            self._data: bytes | None = None
            self._build: Callable[[], Mapping[str, Any]] | None = payload
        else:
            self._data, self._build = payload, None

    @property
    def payload(self) -> bytes:
        if self._data is None:
            assert self._build is not None
            self._data = encode(self._build())
            self._build = None
        return self._data


class _MessageIterator:
    def __init__(self, client: TelemetryClient) -> None:
        self._client = client

    def __aiter__(self) -> _MessageIterator:
        return self

    async def __anext__(self) -> Received:
        return await self._client._next_received()


class TelemetryClient:
    """A resilient MQTT connection for one process; see the module docstring.

    Args:
        url: ``mqtt://[user@]host[:port]`` or ``mqtts://...`` (no password in it).
        credentials: username and password for the broker (`credentials.resolve_credentials`
            reads them from a file or the environment); None: anonymous.
        client_id: MQTT client identifier (unique per broker), e.g. ``"uav-3"``.
        status_topic: if set, retained ``online`` is published there on every
            connect, ``offline`` is the last will, and a clean stop publishes
            ``offline`` too.
        tls: `TlsOptions` for ``mqtts://`` (default: system CAs, verified).
        queue_size: bound of the outgoing queue (oldest dropped beyond it).
        rx_queue_size: bound of the `messages()` queue (oldest dropped beyond it).
        on_message: callback for received messages (must not block); when given,
            messages go to it instead of `messages()`.
        timeout_s: bound on every network wait (connect, ack, subscribe).
        backoff_initial_s / backoff_max_s: reconnect backoff.
        keepalive_s: MQTT keepalive; a silent dead broker is noticed in ~1.5x this.
        seed: seeds the backoff jitter (tests).
    """

    def __init__(
        self,
        url: str,
        client_id: str,
        *,
        status_topic: str | None = None,
        tls: TlsOptions | None = None,
        credentials: MqttCredentials | None = None,
        queue_size: int = 1000,
        rx_queue_size: int = 1000,
        on_message: MessageCallback | None = None,
        timeout_s: float = 5.0,
        backoff_initial_s: float = 0.1,
        backoff_max_s: float = 5.0,
        keepalive_s: int = 10,
        seed: int | None = None,
    ) -> None:
        if queue_size < 1 or rx_queue_size < 1:
            raise ValueError("queue sizes must be at least 1")
        if not client_id:
            raise ValueError("client_id must not be empty")
        self.url = parse_broker_url(url)
        if tls is not None and not self.url.tls:
            raise ValueError("TLS options given for a plain mqtt:// URL; use mqtts://")
        self.client_id = client_id
        self.status_topic = status_topic
        self._credentials = credentials
        self._tls_context = (tls or TlsOptions()).context() if self.url.tls else None
        self._on_message = on_message
        self._timeout_s = timeout_s
        self._backoff = (backoff_initial_s, backoff_max_s)
        self._keepalive_s = keepalive_s
        self._rng = random.Random(seed)

        self._out: collections.deque[_Outgoing] = collections.deque()
        self._out_max = queue_size
        self._out_ready = asyncio.Event()
        self._in: collections.deque[Received] = collections.deque()
        self._in_max = rx_queue_size
        self._in_ready = asyncio.Event()
        self._subscriptions: dict[str, int] = {}
        self._matches: dict[str, bool] = {}  # topic -> matches one of our filters
        self._client: aiomqtt.Client | None = None
        self._connected = asyncio.Event()
        self._running = False

        self._published = 0
        self._sent = 0
        self._dropped = 0
        self._received = 0
        self._rx_dropped = 0
        self._unmatched = 0
        self._callback_errors = 0
        self._bad = 0
        self._connects = 0
        self._connect_failures = 0
        self._last_error = ""
        self._conn_log = RateLimitedLog(log)
        self._cb_log = RateLimitedLog(log)
        self._bad_log = RateLimitedLog(log)

    # ------------------------------------------------------------------ caller API

    def publish(self, topic: str, payload: Payload | Callable[[], Mapping[str, Any]],
                qos: int = 0, retain: bool = False) -> None:
        """Queue a message; returns at once, connected or not. A mapping is JSON-encoded.

        A callable payload is lazy: it is called for its mapping (then JSON-encoded) only
        when the message goes out, so one dropped first is never built; one that cannot
        be built or encoded (`PayloadError`, ValueError) is counted in `stats.bad` and
        skipped. Call from the event loop's thread. When the queue is full the oldest
        queued message is dropped (counted in `stats.dropped`).
        """
        if qos not in (0, 1, 2):
            raise ValueError(f"qos must be 0, 1 or 2, got {qos!r}")
        data: bytes | Callable[[], Mapping[str, Any]]
        if isinstance(payload, Mapping):
            data = encode(payload)
        elif isinstance(payload, str):
            data = payload.encode()
        elif callable(payload):
            data = payload
        else:
            data = bytes(payload)
        if len(self._out) >= self._out_max:
            self._out.popleft()
            self._dropped += 1
        self._out.append(_Outgoing(topic, data, qos, retain))
        self._published += 1
        self._out_ready.set()

    def subscribe(self, topic_filter: str, qos: int = 1) -> None:
        """Add a subscription; made on every (re)connect before sending resumes."""
        self._subscriptions[topic_filter] = qos
        self._matches.clear()
        if self._connected.is_set():
            self._out_ready.set()  # the sender task subscribes now

    def messages(self) -> AsyncIterator[Received]:
        """Received messages, oldest first, for as long as the caller iterates."""
        return _MessageIterator(self)

    async def _next_received(self) -> Received:
        while not self._in:
            self._in_ready.clear()
            await self._in_ready.wait()
        return self._in.popleft()

    async def wait_connected(self) -> None:
        """Return once connected, subscribed and sending (bound it with asyncio.timeout)."""
        await self._connected.wait()

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    @property
    def stats(self) -> TelemetryStats:
        return TelemetryStats(
            connected=self._connected.is_set(),
            queued=len(self._out),
            published=self._published,
            sent=self._sent,
            dropped=self._dropped,
            received=self._received,
            rx_dropped=self._rx_dropped,
            unmatched=self._unmatched,
            callback_errors=self._callback_errors,
            connects=self._connects,
            connect_failures=self._connect_failures,
            last_error=self._last_error,
            bad=self._bad,
        )

    @property
    def dropped(self) -> int:
        """`stats.dropped` without building the whole snapshot (read on hot paths)."""
        return self._dropped

    # ------------------------------------------------------------------ the task

    async def run(self) -> None:
        """Connect, keep connected, send and receive until cancelled."""
        if self._running:
            raise RuntimeError("TelemetryClient.run() is already running")
        self._running = True
        attempt = 0
        try:
            while True:
                connected_before = self._connects
                try:
                    await self._session()
                except* (aiomqtt.MqttError, OSError, TimeoutError) as eg:
                    self._note_error(eg.exceptions[0])
                finally:
                    self._connected.clear()
                    self._client = None
                if self._connects > connected_before:
                    attempt = 0
                else:
                    self._connect_failures += 1
                delay = backoff_delay_s(attempt, self._rng, *self._backoff)
                attempt += 1
                await asyncio.sleep(delay)
        finally:
            self._running = False

    def _note_error(self, exc: BaseException) -> None:
        self._last_error = f"{type(exc).__name__}: {exc}"
        self._conn_log.warning("MQTT %s (%s): %s", self.url, self.client_id, self._last_error)

    def _make_client(self) -> aiomqtt.Client:
        will = None
        if self.status_topic:
            offline = encode(status_payload(False, self.client_id, "will"))
            will = aiomqtt.Will(self.status_topic, offline, qos=1, retain=True)
        return aiomqtt.Client(
            self.url.host,
            self.url.port,
            username=(self._credentials.username if self._credentials else self.url.username),
            password=self._credentials.password if self._credentials else None,
            identifier=self.client_id,
            will=will,
            clean_session=True,
            timeout=self._timeout_s,
            keepalive=self._keepalive_s,
            tls_context=self._tls_context,
            # Small messages on a LAN: do not let Nagle hold them back for an ACK.
            socket_options=((socket.IPPROTO_TCP, socket.TCP_NODELAY, 1),),
            logger=logging.getLogger(f"{__name__}.paho"),
        )

    async def _session(self) -> None:
        client = self._make_client()
        async with asyncio.timeout(self._timeout_s * 2):
            await client.__aenter__()  # bounded connect (executor + CONNACK)
        try:
            self._client = client
            self._connects += 1
            if self.status_topic:
                online = encode(status_payload(True, self.client_id, "connected"))
                await client.publish(self.status_topic, online, qos=1, retain=True)
            subscribed: dict[str, int] = {}
            await self._sync_subscriptions(client, subscribed)
            self._connected.set()
            log.info("MQTT %s connected as %s", self.url, self.client_id)
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._sender(client, subscribed), name=f"mqtt-send-{self.client_id}")
                tg.create_task(self._receiver(client), name=f"mqtt-recv-{self.client_id}")
        except asyncio.CancelledError:
            await self._goodbye(client)
            raise
        finally:
            with contextlib.suppress(aiomqtt.MqttError, OSError, TimeoutError):
                async with asyncio.timeout(self._timeout_s):
                    await client.__aexit__(None, None, None)

    async def _goodbye(self, client: aiomqtt.Client) -> None:
        """On a clean stop: flush what is queued and say offline, within one timeout."""
        self._connected.clear()
        with contextlib.suppress(aiomqtt.MqttError, OSError, TimeoutError):
            async with asyncio.timeout(min(1.0, self._timeout_s)):
                while self._out:
                    item = self._out.popleft()
                    try:
                        payload = item.payload
                    except (PayloadError, ValueError):
                        self._bad += 1
                        continue
                    await client.publish(item.topic, payload, item.qos, item.retain)
                    self._sent += 1
                if self.status_topic:
                    offline = encode(status_payload(False, self.client_id, "shutdown"))
                    await client.publish(self.status_topic, offline, qos=1, retain=True)

    async def _sync_subscriptions(self, client: aiomqtt.Client, done: dict[str, int]) -> None:
        for topic_filter, qos in list(self._subscriptions.items()):
            if done.get(topic_filter) != qos:
                await client.subscribe(topic_filter, qos)
                done[topic_filter] = qos

    async def _sender(self, client: aiomqtt.Client, subscribed: dict[str, int]) -> None:
        while True:
            if subscribed != self._subscriptions:
                await self._sync_subscriptions(client, subscribed)
                _honour_cancel()
            if not self._out:
                self._out_ready.clear()
                await self._out_ready.wait()
                continue
            item = self._out.popleft()
            try:
                payload = item.payload  # a lazy one is built here, as it goes out
            except (PayloadError, ValueError) as exc:  # the caller's bug or a non-finite value
                self._bad += 1
                self._bad_log.warning("payload for %s not sent: %s", item.topic, exc)
                continue
            try:
                await client.publish(item.topic, payload, item.qos, item.retain)
            except BaseException:
                # Not confirmed: put it back at the front unless newer ones filled the queue.
                if len(self._out) < self._out_max:
                    self._out.appendleft(item)
                else:
                    self._dropped += 1
                raise
            self._sent += 1
            _honour_cancel()

    def _wanted(self, topic: str) -> bool:
        """Whether `topic` matches one of our own subscription filters (cached)."""
        hit = self._matches.get(topic)
        if hit is None:
            hit = any(topic_matches(topic, f) for f in self._subscriptions)
            if len(self._matches) >= 4096:
                self._matches.clear()
            self._matches[topic] = hit
        return hit

    async def _receiver(self, client: aiomqtt.Client) -> None:
        async for message in client.messages:
            _honour_cancel()
            payload = message.payload
            if isinstance(payload, str):
                data = payload.encode()
            elif isinstance(payload, bytes | bytearray):
                data = bytes(payload)
            else:
                data = str(payload).encode() if payload is not None else b""
            received = Received(str(message.topic), data, bool(message.retain), int(message.qos))
            self._received += 1
            if not self._wanted(received.topic):
                self._unmatched += 1
                continue
            if self._on_message is not None:
                try:
                    self._on_message(received)
                except Exception:  # the caller's bug must not kill the connection
                    self._callback_errors += 1
                    self._cb_log.warning("on_message callback failed on %s", received.topic)
                    log.debug("callback failure", exc_info=True)
                continue
            if len(self._in) >= self._in_max:
                self._in.popleft()
                self._rx_dropped += 1
            self._in.append(received)
            self._in_ready.set()


def _honour_cancel() -> None:
    """Raise CancelledError when this task was cancelled during an await that returned.

    On Python 3.11, `asyncio.wait_for` (aiomqtt's publish and subscribe wait through it)
    returns the result when the awaited future completes in the same loop pass as the
    cancel, and the cancel is lost. The session's sender would then wait for the next
    message for ever, its TaskGroup with it: a fleet process that outlived SIGTERM under
    load. The cancel request is still counted on the task (`cancelling()`), so each loop
    of the sender and receiver checks it here."""
    task = asyncio.current_task()
    if task is not None and task.cancelling():
        raise asyncio.CancelledError
