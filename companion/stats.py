"""The companion's exit figures: counters, latency percentiles, verdicts (JSON)."""

from __future__ import annotations

import json
import logging
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from fleettrack.runtime import context_switches, scheduling

if TYPE_CHECKING:
    from companion.node import CompanionNode

log = logging.getLogger(__name__)


def write_stats(node: CompanionNode) -> None:
    path = node.cfg.stats_path
    if path is None:
        return
    try:
        path.write_text(json.dumps(node_stats(node), indent=2) + "\n")
    except OSError as exc:
        log.error("cannot write stats to %s: %s", path, exc)


def percentiles(ms: np.ndarray) -> dict[str, Any]:
    return {
        "samples": int(ms.size),
        "p50": float(np.percentile(ms, 50)) if ms.size else None,
        "p99": float(np.percentile(ms, 99)) if ms.size else None,
        "max": float(ms.max()) if ms.size else None,
    }


def node_stats(node: CompanionNode) -> dict[str, Any]:
    f = node.follower
    cpu = time.process_time()
    return {
        "uav": node.uav,
        "clock": node.cfg.clock,
        # CPU seconds of this process, and those spent since the run's first step
        "cpu_s": cpu,
        "cpu_flying_s": cpu - node.cpu_at_first_tick_s if node.cpu_at_first_tick_s else 0.0,
        # its wake-ups, roughly, since then
        "context_switches_flying": (context_switches() - node.switches_at_first_tick
                                    if node.cpu_at_first_tick_s else 0),
        "steps": f.counters.steps,
        "counters": dict(node.counters),
        "core": {k: getattr(f.counters, k) for k in f.counters.__dataclass_fields__},
        "codec": node.codec.counters.as_dict(),
        # the autopilot's link: its URL, bytes each way, frames unsent, (re)connections
        "autopilot_link": {"url": str(node.link.url), **node.link.counters},
        "autopilot_link_codec": node.link_codec.counters.as_dict(),
        "internal_errors": node.internal_errors,
        # the free clock's GPS time base: its samples, drift and offsets (companion/clock.py)
        "timebase": node.gps.stats(time.perf_counter()) if node.gps is not None else None,
        "scheduling": scheduling(),
        # observation in -> published (fused) estimate out: includes the consensus rounds
        "latency_ms": percentiles(np.array(node.latency_s) * 1e3),
        # observation in -> own estimate message out: the companion's processing alone
        "local_latency_ms": percentiles(np.array(node.local_latency_s) * 1e3),
        # bring-up: (seconds since the process started, phase) for every move
        "bringup": [(round(t - node.started_s, 3), p.value) for t, p in node.bringup.history],
        "verdicts": [
            {"t_s": v.t_s, "kind": v.kind.name, "state": v.state.name, "subject": v.subject,
             "peer": v.peer} for v in node.verdicts
        ],
    }
