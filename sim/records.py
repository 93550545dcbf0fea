"""What the simulator writes besides traffic: the run header, fault labels, fault records.

Each function turns a pure object's record (or the scenario) into the dialect
message the tlog holds; the shell only writes them.
"""

from __future__ import annotations

import json
from typing import Any

from fleettrack.core.types import FINAL_STAGE
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.scenario import FaultSpec
from fleettrack.sim.faultbook import CommandRecord, LabelRecord
from fleettrack.sim.hub import Hub

dialect = mc.dialect


def header_msgs(info: dict[str, Any]) -> list[Any]:
    """The run header: JSON in 50-character STATUSTEXT chunks, then an empty end chunk."""
    text = json.dumps(info, separators=(",", ":"))
    chunks = [text[i:i + 50] for i in range(0, len(text), 50)]
    out = [dialect.MAVLink_statustext_message(6, chunk.encode("utf-8"),
                                              ids.RUN_INFO_STATUSTEXT_ID, seq)
           for seq, chunk in enumerate(chunks)]
    out.append(dialect.MAVLink_statustext_message(6, b"", ids.RUN_INFO_STATUSTEXT_ID,
                                                  len(chunks)))
    return out


def end_msg(finished: bool, steps: int) -> Any:
    end = json.dumps({"end": "finished" if finished else "stopped", "steps": steps},
                     separators=(",", ":"))
    return dialect.MAVLink_statustext_message(6, end.encode("ascii")[:50],
                                              ids.RUN_END_STATUSTEXT_ID, 0)


def scheduled_label_msg(t: float, idx: int, f: FaultSpec, start: bool) -> Any:
    peer = f.uavs[1] if f.type == "cn" else 0
    detail = f.type if f.type != "cn" else f"cn:{f.direction}"
    if len(f.uavs) > 2 or (f.type != "cn" and len(f.uavs) > 1):
        detail = f"{f.type}:" + ",".join(str(u) for u in f.uavs)
    state = mc.FaultLabelState.START if start else mc.FaultLabelState.END
    return mc.fault_label_msg(t, idx, f.kind, state, f.uavs[0], peer=peer,
                              source=mc.FaultSource.SCHEDULED, magnitude=float(f.x_m or f.p),
                              detail=detail[:24])


def live_record_msg(r: CommandRecord | LabelRecord) -> Any:
    match r:
        case CommandRecord():
            action = mc.FaultAction.INJECT if r.inject else mc.FaultAction.CLEAR
            return mc.fault_command_msg(r.t_s, action, r.kind, r.uav, peer=r.peer,
                                        value_x=r.x, value_y=r.y)
        case LabelRecord():
            state = mc.FaultLabelState.START if r.start else mc.FaultLabelState.END
            return mc.fault_label_msg(r.t_s, r.index, r.kind, state, r.uav, peer=r.peer,
                                      source=mc.FaultSource.LIVE, magnitude=r.magnitude,
                                      detail=r.detail)
    raise TypeError(f"not a fault record: {r!r}")


def drop_msg(t_s: float, src: int, dst: int, stage: int, reason: str,
             msgid: int = dialect.MAVLINK_MSG_ID_FLEET_ESTIMATE) -> Any:
    why = (mc.DropReason.CN if reason == "cn"
           else mc.DropReason.QUEUE if reason in ("queue", "late")  # the radio's
           else mc.DropReason.LOSS)
    return mc.drop_msg(t_s, src, dst, msgid, why, stage=stage)


def header_info(cfg: Any, sc: Any, world: Any) -> dict[str, Any]:
    """The run header's fields (`duration_s`: the steps the world holds, times dt)."""
    from pathlib import Path
    return {"fleettrack": 1, "scenario": sc.name,
            "scenario_toml": Path(cfg.scenario_path).read_text(encoding="utf-8"),
            "seed": cfg.seed if cfg.seed is not None else sc.seed, "run": cfg.run,
            "speed": cfg.speed, "duration_s": world.steps * sc.dt_s,
            "target_from": cfg.target_from, "target_sysid": cfg.target_sysid,
            # the capture's fix gaps: its truth there is interpolated, and not scored
            "truth_gaps_s": [list(g) for g in getattr(cfg, "truth_gaps_s", ())]}



def truth4(x: Any) -> list[float]:
    """The target's state as FLEET_TRUTH carries it: east, north and (CV) velocities, 0 else."""
    return [float(x[0]), float(x[1]), float(x[2]) if len(x) > 2 else 0.0,
            float(x[3]) if len(x) > 3 else 0.0]


def ahead_of_tick(hub: Hub, uav: int, t: float, t_last: float, flags: mc.LinksFlags
                  ) -> list[Any]:
    """What follower `uav` is told just before its tick at `t`: its links in force (a range
    topology's FLEET_LINKS) and, as `hub.tells_lockstep` asks, the lockstep announcement
    (FLEET_SYNC of the finals of the step at `t_last`: a companion that sees it keeps its
    round timer as a dead-hub guard only; stage 255 matches no round, so it ends none)."""
    out = []
    if (links := hub.links(uav)) is not None:
        out.append(mc.links_msg(t, uav, links, flags))
    if hub.tells_lockstep(uav):
        out.append(mc.sync_msg(max(t_last, 0.0), FINAL_STAGE))
    return out
