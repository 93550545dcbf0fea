"""`fleettrack inject`: send a live fault command to a running fleet over MQTT.

    fleettrack inject loc 5
    fleettrack inject cn 3 4 [--oneway]
    fleettrack inject bias 2 --x 10 [--y 0]
    fleettrack inject drift 2 --x 0.5
    fleettrack inject stuck 6 | noise 1 --factor 10 | loss 7 --p 0.3
    fleettrack inject clear loc 5
    fleettrack inject clear all

The command is published at QoS 1 on ``fleettrack/<fleet>/cmd/fault``; the
tool then waits (bounded by ``--timeout``) for the simulator's answer on
``fleettrack/<fleet>/sim/ack`` with the same id. Exit status: 0 acknowledged,
1 rejected / no broker / no answer, 2 bad arguments.
"""

from __future__ import annotations

import argparse
import asyncio
import os
from collections.abc import Sequence
from typing import Any

from fleettrack.runtime import add_mqtt_access_arguments
from fleettrack.telemetry.topics import (
    FAULT_KINDS,
    FaultCommand,
    FaultCommandError,
    PayloadError,
    Topics,
    decode_message,
    new_command_id,
)

DEFAULT_URL = "mqtt://127.0.0.1:1883"


class InjectError(RuntimeError):
    """The command did not get through (no broker, no answer, or rejected)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "words", nargs="+", metavar="FAULT",
        help=f"[clear] KIND UAV [PEER]; KIND is one of {'|'.join(FAULT_KINDS)}; 'clear all'",
    )
    parser.add_argument("--x", type=float, default=0.0, help="bias (m) / drift (m/s) on east")
    parser.add_argument("--y", type=float, default=0.0, help="bias (m) / drift (m/s) on north")
    parser.add_argument("--p", type=float, default=None, help="loss: probability per observation")
    parser.add_argument("--factor", type=float, default=None, help="noise: variance multiplier")
    parser.add_argument("--oneway", action="store_true", help="cn: cut only PEER -> UAV")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="end the fault by itself after S seconds of simulation time")
    parser.add_argument("--mqtt", default=DEFAULT_URL, metavar="URL",
                        help=f"broker URL (default {DEFAULT_URL})")
    add_mqtt_access_arguments(parser)
    parser.add_argument("--fleet", default="default", help="fleet name (default 'default')")
    parser.add_argument("--timeout", type=float, default=5.0, metavar="S",
                        help="how long to wait for the broker and for the ack (default 5)")


def command_from_words(
    words: Sequence[str],
    *,
    x: float = 0.0,
    y: float = 0.0,
    p: float | None = None,
    factor: float | None = None,
    oneway: bool = False,
    duration_s: float | None = None,
    command_id: str = "",
) -> FaultCommand:
    """``["clear", "cn", "3", "4"]`` and options → a validated `FaultCommand`."""
    rest = list(words)
    action = "inject"
    if rest and rest[0] == "clear":
        action = "clear"
        rest = rest[1:]
    if not rest:
        raise FaultCommandError("kind", "missing (e.g. 'loc 5', 'cn 3 4', 'clear all')")
    kind, numbers = rest[0], rest[1:]
    ids: list[int] = []
    for name, word in zip(("uav", "peer"), numbers, strict=False):
        try:
            ids.append(int(word))
        except ValueError:
            raise FaultCommandError(name, f"must be an integer, got {word!r}") from None
    expected = 0 if kind == "all" else 2 if kind == "cn" else 1
    if len(numbers) != expected:
        names = ("uav", "peer", "peer")
        raise FaultCommandError(
            names[min(len(numbers), expected)],
            f"'{kind}' takes {expected} id(s), got {len(numbers)}: {' '.join(numbers) or '-'}",
        )
    return FaultCommand(
        action=action,  # type: ignore[arg-type]
        kind=kind,
        uav=ids[0] if ids else None,
        peer=ids[1] if len(ids) > 1 else None,
        oneway=oneway,
        x=x if kind in ("bias", "drift") else 0.0,
        y=y if kind in ("bias", "drift") else 0.0,
        p=p,
        factor=factor,
        duration_s=duration_s,
        id=command_id or new_command_id(),
    )


async def send_fault_command(url: str, fleet: str, command: FaultCommand,
                             timeout_s: float = 5.0,
                             credentials: Any = None, tls: Any = None) -> dict[str, Any]:
    """Publish `command` and return the simulator's ack object; raise `InjectError`."""
    from fleettrack.telemetry.mqtt import TelemetryClient

    topics = Topics(fleet)
    client = TelemetryClient(url, f"inject-{os.getpid()}-{command.id[:8]}",
                             credentials=credentials, tls=tls,
                             timeout_s=min(timeout_s, 5.0), queue_size=16)
    client.subscribe(topics.sim_ack, qos=1)
    outcome: dict[str, Any] = {}

    async def _exchange(runner: asyncio.Task[None]) -> None:
        try:
            try:
                async with asyncio.timeout(timeout_s):
                    await client.wait_connected()
            except TimeoutError:
                why = client.stats.last_error or "no answer"
                outcome["error"] = f"no MQTT broker reachable at {client.url} ({why})"
                return
            client.publish(topics.cmd_fault, command.to_payload(), qos=1)
            try:
                async with asyncio.timeout(timeout_s):
                    async for message in client.messages():
                        try:
                            ack = decode_message("ack", message.payload)
                        except PayloadError:
                            continue
                        if ack["id"] == command.id:
                            outcome["ack"] = ack
                            return
            except TimeoutError:
                outcome["error"] = (
                    f"no acknowledgement from the simulator within {timeout_s:g} s "
                    f"on {topics.sim_ack} (is a simulator running with fleet '{fleet}'?)"
                )
        finally:
            runner.cancel()

    async with asyncio.TaskGroup() as tg:
        runner = tg.create_task(client.run(), name="inject-mqtt")
        tg.create_task(_exchange(runner), name="inject-exchange")
    if "ack" not in outcome:
        raise InjectError(outcome.get("error", "interrupted"))
    ack: dict[str, Any] = outcome["ack"]
    if not ack["ok"]:
        raise InjectError(f"the simulator rejected the command: {ack.get('error') or '?'}")
    return ack


def describe(command: FaultCommand) -> str:
    params = command.params()
    kind = params.pop("kind")
    detail = " ".join(f"{k}={v}" for k, v in params.items())
    return f"{command.action} {kind} {detail}".strip()


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    out, err = Console(), Console(stderr=True)
    try:
        command = command_from_words(
            args.words, x=args.x, y=args.y, p=args.p, factor=args.factor,
            oneway=args.oneway, duration_s=args.duration,
        )
        Topics(args.fleet)
    except ValueError as exc:
        err.print(f"[red]fleettrack inject: bad command: {exc}[/red]")
        return 2
    try:
        from fleettrack.telemetry.credentials import mqtt_credentials_of
        from fleettrack.telemetry.mqtt import tls_options_of

        credentials = mqtt_credentials_of(args.mqtt, args.mqtt_credentials)
        tls = tls_options_of(args.mqtt, args.mqtt_ca)
        asyncio.run(send_fault_command(args.mqtt, args.fleet, command, args.timeout,
                                       credentials, tls))
    except ValueError as exc:  # bad URL
        err.print(f"[red]fleettrack inject: {exc}[/red]")
        return 2
    except InjectError as exc:
        err.print(f"[red]fleettrack inject: {exc}[/red]")
        return 1
    out.print(f"acknowledged: {describe(command)} (id {command.id})")
    return 0
