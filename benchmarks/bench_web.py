"""Browser view benchmark: page update rate, data latency, fault round trip, loopback only,
and the fleet's own speed and latency with and without the page open.

1. The real fleet (paper.toml, lockstep, x`--speed`) with MQTT, flown twice in this run:
   A without a page, B with `fleettrack web` serving headless Chromium. For B: page
   renders per second and frames per second, browser CPU (main-thread task time per
   second from the DevTools metrics, and the whole Chromium process tree's CPU), the
   delay from a state's publish (`sent_unix_s`) to its arrival in the page (p50/p99),
   CN 6-7 and LOC 2 clicked on the page: acknowledged and flagged (page clock), and
   every URL the page requested. For A and B: achieved speed and the companions'
   observation-to-estimate latency (p50 / p99), as bench_fleet reports them.
2. 64 followers from a synthetic publisher (10 Hz each, plus truth), same figures.

    .venv/bin/python benchmarks/bench_web.py [--speed 10] [--duration 200] [--json FILE]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import math
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fleettrack.launcher import Fleet  # noqa: E402
from fleettrack.telemetry.broker import MosquittoProcess  # noqa: E402
from fleettrack.telemetry.topics import Topics, state_payload, truth_payload  # noqa: E402
from tests.fleet_helpers import PAPER, fleet_spec  # noqa: E402
from tests.web_helpers import WebProcess, chromium, off_loopback, requested_urls  # noqa: E402

WINDOW_S = 8.0


def fleet_figures(out: Path, n: int) -> dict[str, Any]:
    sim = json.loads((out / "sim-stats.json").read_text())
    p50, p99 = [], []
    for i in range(1, n + 1):
        st = json.loads((out / f"uav{i}-stats.json").read_text())["latency_ms"]
        if st["samples"]:
            p50.append(st["p50"])
            p99.append(st["p99"])
    return {"speed_achieved": sim["speed_achieved"],
            "latency_p50_ms": float(np.median(p50)) if p50 else None,
            "latency_p99_ms": float(np.max(p99)) if p99 else None}


def tree_cpu_s(pid: int) -> float | None:
    """CPU seconds of a process and its children (psutil where installed)."""
    try:
        import psutil
    except ImportError:
        return None
    try:
        root = psutil.Process(pid)
        total = 0.0
        for p in [root, *root.children(recursive=True)]:
            with contextlib.suppress(psutil.Error):
                t = p.cpu_times()
                total += t.user + t.system
        return total
    except psutil.Error:
        return None


def page_sample(driver: Any) -> dict[str, Any]:
    s = driver.execute_script(
        "return {frames: ftStats.frames, renders: ftStats.renders, renderMs: ftStats.renderMs,"
        " bytes: ftStats.bytes, nlat: ftStats.lat.length, now: performance.now()}")
    metrics = driver.execute_cdp_cmd("Performance.getMetrics", {})["metrics"]
    s["task_s"] = next(m["value"] for m in metrics if m["name"] == "TaskDuration")
    s["wall"] = time.monotonic()
    pid = driver.service.process.pid if driver.service.process else None
    s["tree_cpu_s"] = tree_cpu_s(pid) if pid else None
    return s


def measure_page(driver: Any, window_s: float = WINDOW_S) -> dict[str, Any]:
    driver.execute_script("ftStats.lat = []")
    a = page_sample(driver)
    time.sleep(window_s)
    b = page_sample(driver)
    dt = (b["now"] - a["now"]) / 1000.0
    lat = np.array(driver.execute_script("return ftStats.lat")) * 1e3
    out = {
        "renders_per_s": (b["renders"] - a["renders"]) / dt,
        "frames_per_s": (b["frames"] - a["frames"]) / dt,
        "ms_per_render": (b["renderMs"] - a["renderMs"]) / max(1, b["renders"] - a["renders"]),
        "kB_per_s": (b["bytes"] - a["bytes"]) / dt / 1e3,
        "main_thread_cpu": (b["task_s"] - a["task_s"]) / dt,
        "latency_samples": int(lat.size),
        "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
        "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
    }
    if a["tree_cpu_s"] is not None and b["tree_cpu_s"] is not None:
        out["chromium_tree_cpu"] = (b["tree_cpu_s"] - a["tree_cpu_s"]) / (b["wall"] - a["wall"])
    return out


def click_fault(driver: Any, button: str, uav: int, peer: int | None = None) -> dict[str, Any]:
    """Click a fault button; wait for the page to show the ack and the FDI flag."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    Select(driver.find_element(By.ID, "f-uav")).select_by_visible_text(str(uav))
    if peer is not None:
        Select(driver.find_element(By.ID, "f-peer")).select_by_visible_text(str(peer))
    before = set(driver.execute_script("return [...ftState.cmdTimes.keys()]"))
    driver.find_element(By.ID, button).click()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        times = driver.execute_script(
            "return [...ftState.cmdTimes.entries()].map(([k, t]) => [k, t.clicked, t.ack, t.flag])")
        for key, clicked, ack, flag in times:
            if key not in before and ack is not None and flag is not None:
                return {"ack_ms": ack - clicked, "flagged_ms": flag - clicked}
        time.sleep(0.05)
    return {"ack_ms": None, "flagged_ms": None}


def fly(out: Path, url: str, speed: float, duration: float, page: bool) -> dict[str, Any]:
    spec = dataclasses.replace(fleet_spec(out, PAPER, duration_s=duration, speed=speed),
                               mqtt_url=url)
    fleet = Fleet(spec)
    result: dict[str, Any] = {"page": page}
    try:
        if page:
            with WebProcess(["--mqtt", url], out / "web.log") as web:
                web_url = web.wait_ready()
                fleet.start()
                done = threading.Thread(target=fleet.wait, kwargs={"timeout_s": 600}, daemon=True)
                done.start()
                with chromium() as opened:
                    driver: Any = opened
                    driver.execute_cdp_cmd("Performance.enable", {})
                    driver.get(web_url)
                    t0 = time.monotonic()
                    while driver.execute_script("return ftState.uavs.size") < 8:
                        if time.monotonic() - t0 > 60:
                            raise RuntimeError("the page never showed 8 followers")
                        time.sleep(0.1)
                    time.sleep(1.0)
                    result["page8"] = measure_page(driver)
                    result["cn_6_7"] = click_fault(driver, "btn-cn", 6, 7)
                    result["loc_2"] = click_fault(driver, "btn-loc", 2)
                    result["off_loopback"] = off_loopback(requested_urls(driver))
                    result["web_cpu_s"] = tree_cpu_s(web.proc.pid)
                    done.join()
        else:
            fleet.start()
            fleet.wait(timeout_s=600)
    finally:
        fleet.stop()
    result.update(fleet_figures(out, 8))
    return result


async def publish_synthetic(url: str, n: int, rate_hz: float, stop: threading.Event,
                            counts: dict[str, float] | None = None) -> None:
    """n followers' states (and truth) at `rate_hz` each, stamped just before they are
    handed to the client; a tick waits for the last one's queue to drain, so a publisher
    that cannot keep up publishes less (counted), never late."""
    from fleettrack.telemetry.mqtt import TelemetryClient
    from fleettrack.telemetry.topics import encode

    topics = Topics("default")
    client = TelemetryClient(url, "bench-synthetic", queue_size=100000)
    P = np.diag([0.2, 0.2, 0.05, 0.05]).tolist()
    # one payload checked by the builder; the rest formed the same way, without the check
    state_payload(uav=1, seq=0, t_s=0.0, x=[0, 0, 8, 6], P=P, pos_m=[0, 0], slot_m=[0, 0])
    runner = asyncio.create_task(client.run())
    async with asyncio.timeout(20):
        await client.wait_connected()
    k = 0
    t_start = time.monotonic()
    sent = 0
    try:
        while not stop.is_set():
            t = k / rate_hz
            centre = (8.0 * t, 6.0 * t)
            client.publish(topics.sim_truth, truth_payload(t_s=t, x_m=centre, v_mps=(8, 6),
                                                           sent_unix_s=time.time()))
            for i in range(1, n + 1):
                a = 2 * math.pi * (i - 1) / n
                slot = [centre[0] + 60 * math.cos(a), centre[1] + 60 * math.sin(a)]
                left, right = (i - 2) % n + 1, i % n + 1
                client.publish(topics.uav_state(i), encode({
                    "v": 1, "uav": i, "seq": k, "t_s": t,
                    "x": [centre[0] + 0.3 * math.sin(t + i), centre[1], 8.0, 6.0], "P": P,
                    "fdi": [], "heard": [left, right],
                    "link": {str(left): {"age_s": 0.1}, str(right): {"age_s": 0.1}},
                    "counters": {}, "pos_m": slot, "slot_m": slot, "sent_unix_s": time.time()}))
                sent += 1
            k += 1
            while client.stats.queued and not stop.is_set():
                await asyncio.sleep(0.002)
            await asyncio.sleep(max(0.0, t_start + k / rate_hz - time.monotonic()))
    finally:
        if counts is not None:
            counts["states_per_s"] = sent / (time.monotonic() - t_start)
        runner.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await runner


def synthetic(url: str, n: int, out: Path) -> dict[str, Any]:
    stop = threading.Event()
    counts: dict[str, float] = {}
    pub = threading.Thread(
        target=lambda: asyncio.run(publish_synthetic(url, n, 10.0, stop, counts)), daemon=True)
    with WebProcess(["--mqtt", url], out / f"web{n}.log") as web:
        web_url = web.wait_ready()
        pub.start()
        try:
            with chromium() as opened:
                driver: Any = opened
                driver.execute_cdp_cmd("Performance.enable", {})
                driver.get(web_url)
                t0 = time.monotonic()
                while driver.execute_script("return ftState.uavs.size") < n:
                    if time.monotonic() - t0 > 60:
                        raise RuntimeError(f"the page never showed {n} followers")
                    time.sleep(0.1)
                time.sleep(1.0)
                res = measure_page(driver)
                res["off_loopback"] = off_loopback(requested_urls(driver))
        finally:
            stop.set()
            pub.join(timeout=10)
    res["published_states_per_s"] = counts.get("states_per_s")
    return res


def fmt(v: Any, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec)


def show_page(name: str, p: dict[str, Any], goal_hz: float) -> None:
    print(f"{name}: page {p['renders_per_s']:.1f} updates/s (goal >= {goal_hz:g}: "
          f"{'met' if p['renders_per_s'] >= goal_hz else 'NOT met'}), "
          f"frames {p['frames_per_s']:.1f}/s, "
          f"{p['ms_per_render']:.1f} ms per update, {p['kB_per_s']:.0f} kB/s; browser CPU: main "
          f"thread {100 * p['main_thread_cpu']:.0f} %, Chromium processes "
          f"{fmt(100 * p['chromium_tree_cpu'] if 'chromium_tree_cpu' in p else None, '.0f')} % "
          f"of a core; publish->page p50 {fmt(p['latency_p50_ms'])} / p99 "
          f"{fmt(p['latency_p99_ms'])} ms over {p['latency_samples']} samples (goal p99 <= 100: "
          f"{'met' if (p['latency_p99_ms'] or 1e9) <= 100 else 'NOT met'})", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speed", type=float, default=10.0)
    ap.add_argument("--duration", type=float, default=200.0, help="simulated s per flight")
    ap.add_argument("--synthetic", type=int, default=64, help="followers of the synthetic run")
    ap.add_argument("--only-synthetic", action="store_true", help="skip the fleet flights")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    print(f"{os.cpu_count()} cores; paper.toml x{args.speed:g}, {args.duration:g} s simulated "
          "per flight; MQTT: mosquitto on loopback", flush=True)
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp, MosquittoProcess() as broker:
        base = Path(tmp)
        if args.only_synthetic:
            results["synthetic"] = s = synthetic(broker.url, args.synthetic, base)
            show_page(f"{args.synthetic} followers (synthetic, 10 Hz each: "
                      f"{fmt(s['published_states_per_s'], '.0f')} states/s published)", s, 2.0)
            print(f"requests off loopback: {len(s['off_loopback'])}")
            return 0
        for name, page in (("A_no_page", False), ("B_page", True)):
            out = base / name
            results[name] = r = fly(out, broker.url, args.speed, args.duration, page)
            print(f"fleet {name}: achieved x{r['speed_achieved']:.2f}, obs->fused estimate p50 "
                  f"{fmt(r['latency_p50_ms'], '.2f')} / p99 {fmt(r['latency_p99_ms'], '.2f')} ms",
                  flush=True)
        b = results["B_page"]
        show_page("8 followers (real fleet)", b["page8"], 10.0)
        for key in ("cn_6_7", "loc_2"):
            f = b[key]
            print(f"fault {key} from the page: acknowledged {fmt(f['ack_ms'], '.0f')} ms (goal "
                  f"<= 1000), flagged {fmt(f['flagged_ms'], '.0f')} ms (goal <= 1500)", flush=True)
        a = results["A_no_page"]
        print("fleet with the page / without: speed "
              f"x{b['speed_achieved'] / a['speed_achieved']:.3f}, "
              f"latency p50 x{b['latency_p50_ms'] / a['latency_p50_ms']:.2f}, p99 "
              f"x{b['latency_p99_ms'] / a['latency_p99_ms']:.2f}", flush=True)
        results["synthetic"] = s = synthetic(broker.url, args.synthetic, base)
        show_page(f"{args.synthetic} followers (synthetic, 10 Hz each: "
                  f"{fmt(s['published_states_per_s'], '.0f')} states/s published)", s, 2.0)
        off = b["off_loopback"] + s["off_loopback"]
        print(f"requests off loopback: {len(off)} {off[:3]}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
