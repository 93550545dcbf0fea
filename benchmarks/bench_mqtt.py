"""MQTT telemetry bus benchmark: 8 followers at 10 Hz state + events through a broker.

    .venv/bin/python benchmarks/bench_mqtt.py                 # 20 s through mosquitto
    .venv/bin/python benchmarks/bench_mqtt.py --duration 120  # the full goal
    .venv/bin/python benchmarks/bench_mqtt.py --broker amqtt  # the embedded broker
    .venv/bin/python benchmarks/bench_mqtt.py --url mqtt://host:1883   # a broker of yours

Each of the 8 publishers is its own `TelemetryClient` (own connection) in one
event loop, phases spread over the period; a ground subscriber receives
everything at QoS 1. Latency is receive wall time minus the ``sent_unix_s``
stamped when `publish()` was called (so it includes the client's queue). Lost = published - received
(unique), counted per message at the end after a bounded drain.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleettrack.telemetry.broker import MosquittoProcess, start_embedded_broker  # noqa: E402
from fleettrack.telemetry.mqtt import Received, TelemetryClient  # noqa: E402
from fleettrack.telemetry.topics import (  # noqa: E402
    Topics,
    decode,
    event_payload,
    state_payload,
    verdict_entry,
)


def _percentile(sorted_values: list[float], q: float) -> float:
    if not sorted_values:
        return float("nan")
    k = min(len(sorted_values) - 1, max(0, round(q * (len(sorted_values) - 1))))
    return sorted_values[k]


async def bench(url: str, duration_s: float, n_uavs: int, rate_hz: float, event_every_s: float,
                state_qos: int) -> dict[str, Any]:
    topics = Topics("bench")
    latencies: dict[str, list[float]] = {"state": [], "event": []}
    seen: set[tuple[str, int, int]] = set()
    duplicates = 0

    def on_message(message: Received) -> None:
        nonlocal duplicates
        now = time.time()
        obj = decode(message.payload)
        kind = "event" if message.topic.endswith("/event") else "state"
        key = (kind, obj["uav"], obj["seq"])
        if key in seen:
            duplicates += 1
            return
        seen.add(key)
        latencies[kind].append(now - obj["sent_unix_s"])

    ground = TelemetryClient(url, "bench-ground", on_message=on_message, queue_size=10)
    ground.subscribe(f"{topics.base}/uav/+/state", qos=1)
    ground.subscribe(f"{topics.base}/uav/+/event", qos=1)
    uavs = [TelemetryClient(url, f"bench-uav-{i}", status_topic=topics.uav_status(i),
                            queue_size=1000) for i in range(1, n_uavs + 1)]
    published = {"state": 0, "event": 0}

    async def follower(i: int, client: TelemetryClient) -> None:
        period = 1.0 / rate_hz
        event_period = max(1, round(event_every_s * rate_hz))
        # Companions are separate processes with unsynchronised clocks: spread the phases
        # (all 8 firing in the same instant would measure this one event loop, not the bus).
        await asyncio.sleep(period * (i - 1) / n_uavs)
        start = time.monotonic()
        k = 0
        while time.monotonic() - start < duration_s:
            t_s = k * period
            client.publish(topics.uav_state(i), state_payload(
                uav=i, seq=k, t_s=t_s, x=[8.0 * t_s, 6.0 * t_s, 8.0, 6.0],
                P=[[0.2 if r == c else 0.0 for c in range(4)] for r in range(4)],
                fdi=[verdict_entry("cn", i, i % n_uavs + 1, 1.0)] if k % 50 > 40 else [],
                heard=[(i - 2) % n_uavs + 1, i % n_uavs + 1],
                link={i % n_uavs + 1: {"age_s": 0.1, "loss": 0.0}},
                counters={"obs_rx": k, "nbr_rx": 2 * k}, sent_unix_s=time.time(),
            ), qos=state_qos)
            published["state"] += 1
            if k % event_period == event_period - 1:
                client.publish(topics.uav_event(i), event_payload(
                    uav=i, seq=k // event_period, t_s=t_s, event="detected", kind="sensor",
                    subject=i, statistic=12.5, sent_unix_s=time.time()), qos=1)
                published["event"] += 1
            k += 1
            await asyncio.sleep(max(0.0, start + k * period - time.monotonic()))

    async with asyncio.TaskGroup() as tg:
        runners = [tg.create_task(c.run(), name=c.client_id) for c in [ground, *uavs]]
        async with asyncio.timeout(10):
            for c in [ground, *uavs]:
                await c.wait_connected()
        t0 = time.monotonic()
        async with asyncio.TaskGroup() as pubs:
            for i, c in enumerate(uavs, start=1):
                pubs.create_task(follower(i, c), name=f"follower-{i}")
        expected = published["state"] + published["event"]
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(5):  # bounded drain
                while len(seen) < expected:
                    await asyncio.sleep(0.02)
        elapsed = time.monotonic() - t0
        for r in runners:
            r.cancel()

    result: dict[str, Any] = {"elapsed_s": elapsed, "duplicates": duplicates,
                              "dropped": sum(c.stats.dropped for c in uavs)}
    for kind in ("state", "event"):
        lat = sorted(latencies[kind])
        result[kind] = {
            "published": published[kind],
            "received": len(lat),
            "lost": published[kind] - len(lat),
            "p50_ms": 1e3 * _percentile(lat, 0.50),
            "p99_ms": 1e3 * _percentile(lat, 0.99),
            "max_ms": 1e3 * (lat[-1] if lat else float("nan")),
            "mean_ms": 1e3 * (statistics.fmean(lat) if lat else float("nan")),
        }
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="seconds (default 20)")
    parser.add_argument("--uavs", type=int, default=8)
    parser.add_argument("--rate", type=float, default=10.0, help="state rate per uav, Hz")
    parser.add_argument("--event-every", type=float, default=1.0, help="s between events")
    parser.add_argument("--state-qos", type=int, default=1, choices=(0, 1))
    parser.add_argument("--broker", choices=("mosquitto", "amqtt"), default="mosquitto")
    parser.add_argument("--url", default=None, help="use this broker instead of starting one")
    args = parser.parse_args(argv)

    with contextlib.ExitStack() as stack:
        if args.url:
            url = args.url
        elif args.broker == "mosquitto":
            url = stack.enter_context(MosquittoProcess()).url
        else:
            url = stack.enter_context(start_embedded_broker()).url
        print(f"broker {args.url or args.broker} at {url}: {args.uavs} uavs x {args.rate:g} Hz "
              f"state (QoS {args.state_qos}) + events (QoS 1) for {args.duration:g} s")
        r = asyncio.run(bench(url, args.duration, args.uavs, args.rate, args.event_every,
                              args.state_qos))
    for kind in ("state", "event"):
        k = r[kind]
        print(f"{kind:5s}: published {k['published']:6d}  received {k['received']:6d}  "
              f"lost {k['lost']:4d}   latency p50 {k['p50_ms']:.2f} ms  p99 {k['p99_ms']:.2f} ms"
              f"  max {k['max_ms']:.2f} ms")
    print(f"queue drops {r['dropped']}  duplicates {r['duplicates']}  "
          f"elapsed {r['elapsed_s']:.1f} s")
    return 0 if r["state"]["lost"] == 0 and r["event"]["lost"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
