"""`fleettrack watch`: live terminal view of a running fleet, from MQTT.

One row per follower (estimate, error against truth, covariance size, FDI
verdicts, online/offline, last heard), the link matrix (row hears column,
from each state's ``heard`` field) and the simulator's active faults.

`DashboardModel.apply()` folds received messages into the model and
`render(model, now_unix_s)` turns it into a rich renderable; both are pure,
so tests drive them without a terminal or a broker. ``--once`` waits for a
snapshot (at least one state), prints it and exits.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import math
import time
from dataclasses import dataclass, field
from typing import Any

from fleettrack.runtime import add_mqtt_access_arguments
from fleettrack.telemetry.topics import PayloadError, Topics, decode_message, parse_topic

DEFAULT_URL = "mqtt://127.0.0.1:1883"
TRUTH_MATCH_S = 0.5  # a truth sample further than this from an estimate's t_s is not used


@dataclass
class UavView:
    uav: int
    online: bool | None = None  # None: no status seen yet
    status_reason: str = ""
    last_heard_unix_s: float | None = None
    t_s: float | None = None
    x: list[float] = field(default_factory=list)
    P: list[list[float]] = field(default_factory=list)
    fdi: list[dict[str, Any]] = field(default_factory=list)
    heard: list[int] = field(default_factory=list)
    counters: dict[str, int] = field(default_factory=dict)
    states: int = 0
    last_event: str = ""

    @property
    def sigma_m(self) -> float | None:
        """sqrt(trace) of the position block of P: one number for 'how sure'."""
        if len(self.P) < 2:
            return None
        return math.sqrt(max(0.0, self.P[0][0] + self.P[1][1]))


class DashboardModel:
    """What the dashboard knows, folded from bus messages (no I/O, no clock reads)."""

    def __init__(self, topics: Topics, truth_history: int = 200) -> None:
        self.topics = topics
        self.uavs: dict[int, UavView] = {}
        self.truth: collections.deque[tuple[float, list[float]]] = collections.deque(
            maxlen=truth_history
        )
        self.faults: list[dict[str, Any]] = []
        self.sim_online: bool | None = None
        self.messages = 0
        self.bad_messages = 0
        self.last_bad = ""

    def _uav(self, uav: int) -> UavView:
        view = self.uavs.get(uav)
        if view is None:
            view = self.uavs[uav] = UavView(uav)
        return view

    def apply(self, topic: str, payload: bytes, now_unix_s: float) -> bool:
        """Fold one message in; False (and counted) if it is not ours or malformed."""
        ref = parse_topic(self.topics, topic)
        if ref is None or ref.message in ("cmd_fault", "ack"):
            return False
        try:
            obj = decode_message(ref.message, payload)
        except PayloadError as exc:
            self.bad_messages += 1
            self.last_bad = f"{topic}: {exc}"
            return False
        self.messages += 1
        if ref.uav is not None:
            view = self._uav(ref.uav)
            if ref.message == "status":
                view.online = obj["status"] == "online"
                view.status_reason = obj.get("reason", "")
                return True
            view.last_heard_unix_s = now_unix_s
            if view.online is False:  # its data arrives: a (spoofed?) "offline" is past
                view.online, view.status_reason = True, f"its {ref.message}s arrive"
            if ref.message == "state":
                view.t_s = obj["t_s"]
                view.x = obj["x"]
                view.P = obj["P"]
                view.fdi = obj["fdi"]
                view.heard = obj["heard"]
                view.counters = obj["counters"]
                view.states += 1
            elif ref.message == "event":
                peer = f"-{obj['peer']}" if obj.get("peer") else ""
                view.last_event = f"{obj['event']} {obj['kind']} {obj['subject']}{peer}"
            return True
        if ref.message == "truth":
            if self.sim_online is False:  # as for a follower: the truth is the live sign
                self.sim_online = True
            self.truth.append((obj["t_s"], obj["x_m"]))
        elif ref.message == "faults":
            self.faults = obj["active"]
        elif ref.message == "status":
            self.sim_online = obj["status"] == "online"
        return True

    def truth_at(self, t_s: float) -> list[float] | None:
        best: tuple[float, list[float]] | None = None
        for t, x in self.truth:
            if best is None or abs(t - t_s) < abs(best[0] - t_s):
                best = (t, x)
        if best is None or abs(best[0] - t_s) > TRUTH_MATCH_S:
            return None
        return best[1]

    def error_m(self, uav: int) -> float | None:
        view = self.uavs.get(uav)
        if view is None or view.t_s is None or len(view.x) < 2:
            return None
        truth = self.truth_at(view.t_s)
        if truth is None:
            return None
        return math.hypot(view.x[0] - truth[0], view.x[1] - truth[1])

    @property
    def has_snapshot(self) -> bool:
        return any(v.states for v in self.uavs.values())


def _fmt(value: float | None, spec: str = ".2f") -> str:
    return "-" if value is None else format(value, spec)


def _verdict(entry: dict[str, Any]) -> str:
    peer = f"-{entry['peer']}" if entry.get("peer") else ""
    return f"{entry['kind'].upper()} {entry['subject']}{peer}"


def render(model: DashboardModel, now_unix_s: float) -> Any:
    """The dashboard as a rich renderable (a Group of tables)."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    ids = sorted(model.uavs)
    sim = {None: "?", True: "online", False: "OFFLINE"}[model.sim_online]
    table = Table(title=f"fleet {model.topics.fleet}  (sim {sim})", title_justify="left",
                  expand=False)
    for name, justify in (("uav", "right"), ("t_s", "right"), ("east m", "right"),
                          ("north m", "right"), ("err m", "right"), ("sigma m", "right"),
                          ("FDI", "left"), ("status", "left"), ("last heard", "right"),
                          ("last event", "left")):
        table.add_column(name, justify=justify)  # type: ignore[arg-type]
    for uav in ids:
        view = model.uavs[uav]
        online = {None: Text("?", "yellow"), True: Text("online", "green"),
                  False: Text("offline", "bold red")}[view.online]
        ago = (None if view.last_heard_unix_s is None
               else max(0.0, now_unix_s - view.last_heard_unix_s))
        fdi = ", ".join(_verdict(e) for e in view.fdi) or "ok"
        table.add_row(
            str(uav),
            _fmt(view.t_s, ".1f"),
            _fmt(view.x[0] if view.x else None),
            _fmt(view.x[1] if len(view.x) > 1 else None),
            _fmt(model.error_m(uav)),
            _fmt(view.sigma_m),
            Text(fdi, "red" if view.fdi else "green"),
            online,
            "-" if ago is None else f"{ago:.1f}s ago",
            view.last_event or "-",
        )
    parts: list[Any] = [table]
    if ids:
        matrix = Table(title_justify="left")
        matrix.add_column("", justify="right")
        for j in ids:
            matrix.add_column(str(j), justify="center")
        for i in ids:
            heard = set(model.uavs[i].heard)
            cells = ["-" if i == j else ("●" if j in heard else "·") for j in ids]
            matrix.add_row(str(i), *cells)
        parts += [Text("links (row hears column)"), matrix]
    faults = ", ".join(
        " ".join([f["kind"].upper()] + [f"{k}={v}" for k, v in f.items() if k != "kind"])
        for f in model.faults
    ) or "none"
    footer = f"faults active: {faults}   messages {model.messages}"
    if model.bad_messages:
        footer += f"   malformed {model.bad_messages} (last: {model.last_bad[:80]})"
    parts.append(Text(footer))
    return Group(*parts)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mqtt", default=DEFAULT_URL, metavar="URL",
                        help=f"broker URL (default {DEFAULT_URL})")
    add_mqtt_access_arguments(parser)
    parser.add_argument("--fleet", default="default", help="fleet name (default 'default')")
    parser.add_argument("--once", action="store_true",
                        help="wait for one snapshot, print it and exit")
    parser.add_argument("--timeout", type=float, default=10.0, metavar="S",
                        help="--once: how long to wait for the broker and a state (default 10)")
    parser.add_argument("--settle", type=float, default=0.6, metavar="S",
                        help="--once: collect for this long after the first state (default 0.6)")
    parser.add_argument("--refresh", type=float, default=4.0, metavar="HZ",
                        help="screen refreshes per second (default 4)")


class WatchError(RuntimeError):
    pass


async def _watch(args: argparse.Namespace, console: Any) -> None:
    from rich.live import Live

    from fleettrack.telemetry.credentials import mqtt_credentials_of
    from fleettrack.telemetry.mqtt import TelemetryClient, tls_options_of

    topics = Topics(args.fleet)
    model = DashboardModel(topics)
    credentials = mqtt_credentials_of(args.mqtt, getattr(args, "mqtt_credentials", None))
    client = TelemetryClient(args.mqtt, f"watch-{time.monotonic_ns() % 10**9}",
                             credentials=credentials,
                             tls=tls_options_of(args.mqtt, getattr(args, "mqtt_ca", None)),
                             rx_queue_size=10000, timeout_s=5.0)
    client.subscribe(topics.everything, qos=0)
    failure: list[str] = []

    async def consume() -> None:
        async for message in client.messages():
            model.apply(message.topic, message.payload, time.time())

    async def once(tasks: list[asyncio.Task[None]]) -> None:
        try:
            try:
                async with asyncio.timeout(args.timeout):
                    await client.wait_connected()
            except TimeoutError:
                why = client.stats.last_error or "no answer"
                failure.append(f"no MQTT broker reachable at {client.url} ({why})")
                return
            try:
                async with asyncio.timeout(args.timeout):
                    while not model.has_snapshot:
                        await asyncio.sleep(0.05)
            except TimeoutError:
                failure.append(f"no state from fleet '{args.fleet}' within {args.timeout:g} s")
                return
            await asyncio.sleep(args.settle)
            console.print(render(model, time.time()))
        finally:
            for task in tasks:
                task.cancel()

    async def live(tasks: list[asyncio.Task[None]]) -> None:
        period = 1.0 / max(0.5, args.refresh)
        with Live(render(model, time.time()), console=console, auto_refresh=False,
                  transient=False) as screen:
            while True:
                screen.update(render(model, time.time()), refresh=True)
                await asyncio.sleep(period)

    async with asyncio.TaskGroup() as tg:
        tasks = [tg.create_task(client.run(), name="watch-mqtt"),
                 tg.create_task(consume(), name="watch-consume")]
        if args.once:
            tg.create_task(once(tasks), name="watch-once")
        else:
            tg.create_task(live(tasks), name="watch-live")
    if failure:
        raise WatchError(failure[0])


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    console = Console()
    try:
        Topics(args.fleet)
        asyncio.run(_watch(args, console))
    except ValueError as exc:
        Console(stderr=True).print(f"[red]fleettrack watch: {exc}[/red]")
        return 2
    except WatchError as exc:
        Console(stderr=True).print(f"[red]fleettrack watch: {exc}[/red]")
        return 1
    return 0
