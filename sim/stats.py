"""sim-stats.json: the simulator's counters at the end of a run.

What the tlog holds (sim-stats.json reconciles with it): every message sent on
a follower link (sensors, autopilot streams, command acks) and the target's
GLOBAL_POSITION_INT to the ground, every record-only message (run header,
fault labels and commands, link drops, the closing STATUSTEXT), and every
message received on the hub and on the companion links of the autopilot
ports. Per type, tlog count = sent - sent_unrecorded + received, where
`sent_unrecorded` holds the ground link's vehicle streams, the target's
HEARTBEAT and the hub's FLEET_SYNC announcements (derivable from the recorded
estimates). What other peers send to an autopilot port is recorded and
counted as received too; the ground port's traffic and the replies to other
peers are counted in `peers`, not recorded. Forwarded estimates are the
received bytes passed on, not recorded again: forwarded = the sum over routed
FLEET_ESTIMATEs of the sender's neighbours in the fleet's graph (routed x the degree on a
regular graph: 2 on the ring, 2k on ring-k) - FLEET_DROP records - drops["range"] (on a
range topology, messages on slot links out of range: not recorded, the step's FLEET_LINKS
say which), where routed = received FLEET_ESTIMATE - drops["foreign"]. On SIGTERM the
run ends with a closing STATUSTEXT (id `ids.RUN_END_STATUSTEXT_ID`) and the tlog is flushed and
fsynced; on SIGKILL at most the unflushed last half second is lost and the
file ends on a whole record.

What each port's codec refused (malformed, unsigned in a signed fleet, bad values such
as a NaN setpoint) is in `codec`: the hub, the ground port (`ground`) and each autopilot
port (its companion and other peers, summed).
"""

from __future__ import annotations

import time
from typing import Any

from fleettrack.runtime import context_switches, scheduling


def stats_of(g: Any) -> dict[str, Any]:
    """The counters of a `sim.ground.Ground`, as sim-stats.json holds them."""
    steps = g.step + 1
    return {
        "scenario": g.sc.name,
        "cpu_s": time.process_time(),
        "cpu_flying_s": time.process_time() - g.cpu_at_start_s,
        "context_switches_flying": context_switches() - g.switches_at_start,
        "steps_run": steps,
        "lockstep": g.cfg.lockstep,
        "plain": g.cfg.plain,
        # the monotonic clock's time at the run's time 0, and each autopilot's boot clock
        "start_monotonic_s": g.start_monotonic_s,
        "clock_faults": [{"offset_ms": o * 1e3, "drift_ppm": p} for o, p in g.cfg.clock_faults],
        "speed_requested": g.cfg.speed,
        "wall_s": g.wall_s,
        "speed_achieved": steps * g.dt / g.wall_s if g.wall_s else None,
        "barrier_timeouts": len(g.timed_out),
        "barrier_timeout_steps": g.timed_out[:100],  # the first ones (0-based steps)
        "pace_resets": g.pacer.resets if g.pacer is not None else 0,
        "scheduling": scheduling(),
        "steps_planned": g.steps,
        "finished": g.finished,
        "joined_at_s": {str(k): v for k, v in sorted(g.joined.items())},
        "missing": [i for i in range(1, g.n + 1) if i not in g.joined],
        "sent": dict(g.sent),
        "sent_unrecorded": dict(g.sent_unrecorded),
        "received": dict(g.received),
        "peers": dict(g.links.peers),
        "links_kind": g.cfg.links,
        "forwarded": g.hub.forwarded,
        "drops": dict(g.hub.drops),
        # a range topology: slot links that went out of range or came back (summed), steps
        # whose graph in force changed, pair-steps within range without a slot link (ignored)
        "links": ({"changed": g.hub.links_changed, "graph_changes": g.hub.graph_changes,
                   "extra_pairs": g.hub.extra_pairs} if g.hub.dynamic else None),
        "relay_parts": dict(g.hub.parts.counters),  # incomplete, malformed, duplicate, stale
        # a scenario's [radio]: bytes/s each follower and each link sent (over the steps
        # run), the messages its queue dropped and those that came late (also in drops)
        "radio": g.hub.radio.stats(steps * g.dt) if g.hub.radio is not None else None,
        "records": g.records,
        "unrecordable": g.unrecordable,
        "autopilots": {str(i): {"mode": s.vehicle.mode.name, "phase": s.vehicle.phase.value,
                                "counters": s.counters} for i, s in g.services.items()},
        "codec": {
            "hub": g.ground.counters.as_dict(),
            "ground": g.links.ground_rx.counters.as_dict(),  # the ground port's stations
            # everything that reached autopilot port i: its companion link and other peers
            "autopilots": {str(i): _sum(c.counters.as_dict(),
                                        g.links.port_rx[i].counters.as_dict())
                           for i, c in g.autopilot_codecs.items()},
        },
    }


def _sum(a: dict[str, int], b: dict[str, int]) -> dict[str, int]:
    return {k: a.get(k, 0) + b.get(k, 0) for k in {**a, **b}}


def write_stats(g: Any) -> None:
    import json
    (g.cfg.out_dir / "sim-stats.json").write_text(json.dumps(stats_of(g), indent=2) + "\n")
