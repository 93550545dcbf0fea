"""A million fuzz datagrams through `Codec.decode`, and a flood at a running companion's port.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_fuzz.py [--datagrams 1000000]
        [--port-datagrams 200000]

The datagrams: a pool of random bytes, damaged packets (bit flips, cuts, byte changes,
insertions, deletions, length byte) of the ArduSub capture and of our own messages
(plain and signed), and valid packets; the pool is cycled. Reported: decode rate,
rejects by kind, the accounting check (decoded + dropped >= received; every non-empty
datagram counted at least once) and RSS before/after (this process, and the companion's
from /proc/<pid>/status). Decoding runs twice: signing off and on.
"""

from __future__ import annotations

import argparse
import json
import random
import resource
import signal
import socket
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from fleettrack.launcher import free_base_port  # noqa: E402
from fleettrack.mavlink import codec as mc  # noqa: E402
from fleettrack.mavlink import ids  # noqa: E402
from fleettrack.ports import PortPlan  # noqa: E402
from tests.test_fuzz import ALL, KEY, _port_fuzz, _rss_kb, _start, _wait_bound, mutate  # noqa: E402


def _self_rss_kb() -> int:
    return _rss_kb(int(Path("/proc/self/stat").read_text().split()[0]))


def pool(n: int, seed: int = 1) -> list[bytes]:
    rng = random.Random(seed)
    out = []
    for k in range(n):
        kind = k % 5
        if kind == 0:
            out.append(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))))
        elif kind == 4:
            out.append(rng.choice(ALL))
        else:
            out.append(mutate(rng, rng.choice(ALL)))
    return out


def bench_codec(datagrams: list[bytes], total: int, key: bytes | None) -> dict:
    c = mc.Codec(ids.GROUND_SYSTEM, ids.GROUND_COMPONENT, signing_key=key)
    rss0 = _self_rss_kb()
    t0 = time.perf_counter()
    n = len(datagrams)
    now = time.time()
    for k in range(total):
        c.decode(datagrams[k % n], now_s=now)
    dt = time.perf_counter() - t0
    counts = c.counters.as_dict()
    accounted = c.counters.decoded + c.counters.dropped
    return {"signing": key is not None, "datagrams": total, "seconds": dt,
            "rate_per_s": total / dt, "counters": counts,
            "accounted_ge_received": accounted >= c.counters.received,
            "rss_kb_before": rss0, "rss_kb_after": _self_rss_kb(),
            "maxrss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}


def bench_companion_port(total: int, rate_per_s: float = 20_000.0) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        scenario = d / "small.toml"
        scenario.write_text((REPO / "scenarios" / "nominal.toml").read_text().replace(
            "uavs = 8", "uavs = 4"))
        base = free_base_port(4)
        proc = _start(["-m", "companion", "--id", "1", "--scenario", str(scenario),
                       "--base-port", str(base), "--stats", str(d / "stats.json")],
                      d / "uav1.log")
        try:
            port = PortPlan(base).companion(1)
            _wait_bound(port)
            time.sleep(0.3)
            rss0 = _rss_kb(proc.pid)
            batch = _port_fuzz(random.Random(5), 20_000)
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            t0 = time.perf_counter()
            peak = rss0
            for k in range(total):
                s.sendto(batch[k % len(batch)], ("127.0.0.1", port))
                if k % 200 == 199:
                    ahead = (k + 1) / rate_per_s - (time.perf_counter() - t0)
                    if ahead > 0:
                        time.sleep(ahead)
                if k % 20_000 == 0:
                    peak = max(peak, _rss_kb(proc.pid))
            dt = time.perf_counter() - t0
            s.close()
            time.sleep(0.5)
            rss1 = _rss_kb(proc.pid)
            alive = proc.poll() is None
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        st = json.loads((d / "stats.json").read_text())
    return {"datagrams": total, "seconds": dt, "rate_per_s": total / dt, "alive": alive,
            "exit": code, "codec": st["codec"], "internal_errors": st["internal_errors"],
            "node": st["counters"], "rss_kb_before": rss0, "rss_kb_peak": peak,
            "rss_kb_after": rss1}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--datagrams", type=int, default=1_000_000)
    p.add_argument("--port-datagrams", type=int, default=200_000)
    a = p.parse_args(argv)
    import logging

    logging.getLogger("fleettrack.mavlink.codec").setLevel(logging.ERROR)
    data = pool(50_000)
    results = [bench_codec(data, a.datagrams, None), bench_codec(data, a.datagrams, KEY)]
    port = bench_companion_port(a.port_datagrams) if a.port_datagrams else None
    _report(results, port)
    return 0


def _report(results: list[dict], port: dict | None) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console()
    t = Table(title="Codec.decode on fuzz datagrams")
    for col in ("signing", "datagrams", "rate (per s)", "decoded", "rejects by kind",
                "accounted", "RSS before -> after (MB)"):
        t.add_column(col)
    for r in results:
        c = r["counters"]
        kinds = ", ".join(f"{k} {v}" for k, v in c.items()
                          if k not in ("received", "decoded") and v)
        t.add_row("on" if r["signing"] else "off", f"{r['datagrams']:,}",
                  f"{r['rate_per_s']:,.0f}", f"{c['decoded']:,}", kinds,
                  "ok" if r["accounted_ge_received"] else "MISSING",
                  f"{r['rss_kb_before'] / 1024:.1f} -> {r['rss_kb_after'] / 1024:.1f}")
    con.print(t)
    if port is not None:
        c = port["codec"]
        con.print(f"companion port: {port['datagrams']:,} datagrams in {port['seconds']:.1f} s "
                  f"({port['rate_per_s']:,.0f}/s); alive {port['alive']}, exit {port['exit']}, "
                  f"internal errors {port['internal_errors']}")
        con.print(f"  codec received {c['received']:,} (lost in the kernel "
                  f"{port['datagrams'] - c['received']:,}), decoded {c['decoded']:,}, "
                  + ", ".join(f"{k} {v:,}" for k, v in c.items()
                              if k not in ("received", "decoded") and v))
        con.print(f"  node counters: {port['node']}")
        con.print(f"  RSS {port['rss_kb_before'] / 1024:.1f} MB -> peak "
                  f"{port['rss_kb_peak'] / 1024:.1f} -> after {port['rss_kb_after'] / 1024:.1f}")


if __name__ == "__main__":
    sys.exit(main())
