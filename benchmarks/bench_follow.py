"""FOLLOW mode fed the fleet's estimate at 10 Hz against FOLLOW fed the raw 1 Hz beacon.

    .venv/bin/python benchmarks/bench_follow.py                 # 300 s, seeds 1..5
    .venv/bin/python benchmarks/bench_follow.py --duration 120 --seeds 3 --json F.json

One run, two simulated ArduCopters in FOLLOW (`fleettrack.sim.vehicle`, AP_Follow's
estimate in `fleettrack.sim.follow`), each given its formation slot as FOLL_OFS_* and
the same observations of the same target:

- **fused**: what `--guidance follow` sends: the tracker's estimate (position, velocity,
  covariance, the observation's time) as FOLLOW_TARGET at 10 Hz. The estimate is the
  fleet's, taken here as its centralized twin (every follower's observations in one
  filter, the reference the fused estimates match: docs/performance.md), with the
  scenario's constant-velocity model.
- **raw**: FOLLOW_TARGET built straight from each 1 Hz observation, position bit only,
  as a beacon app (MAVSDK's FollowMe) sends it.

The target drives at 5 m/s on a 150 m circle (in the local frame, around home); each of
the N followers observes it once a second with `sigma` m noise, each observation lost
with probability 30 % (seeded), and every follower's observations are cut for 3 s at
fixed times (`GAPS_S`), so the raw beacon has gaps of 3 s and more. Figures: the slot
error RMS (vehicle against true target + slot, horizontal, after `settle` s), its 95th
percentile, and how many times AP_Follow's estimate was lost and reset. Goal: the fused
slot error RMS <= 1.5 m and no reset.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleettrack.core import models  # noqa: E402
from fleettrack.core.formation import Formation  # noqa: E402
from fleettrack.core.kalman import TrackFilter  # noqa: E402
from fleettrack.sim.follow import Fix, FollowEstimate, FollowParams  # noqa: E402
from fleettrack.sim.vehicle import CopterMode, Vehicle  # noqa: E402

DT_S = 0.1  # the companion's step, and the FOLLOW_TARGET period of the fused feed
SUBSTEPS = 5  # airframe steps per DT_S (the simulator's 50 Hz)
SPEED_MPS = 5.0
TURN_RADIUS_M = 150.0
GAPS_S = (60.0, 150.0, 240.0)  # every observation lost for 3 s from these times
GAP_LEN_S = 3.0
ALT_M = 20.0
LEAD_SYSID = 100
OWN_SYSID = 1


@dataclass(frozen=True, slots=True)
class Result:
    rms_m: float
    p95_m: float
    resets: int
    estimate_rms_m: float
    """The FOLLOW_TARGET positions' own error RMS (what the vehicle cannot do better than)."""


def truth(t: float) -> tuple[np.ndarray, np.ndarray]:
    """The target's position and velocity (ENU) at t: a circle at SPEED_MPS."""
    w = SPEED_MPS / TURN_RADIUS_M
    a = w * t
    p = np.array([TURN_RADIUS_M * math.sin(a), TURN_RADIUS_M * (1 - math.cos(a))])
    v = np.array([SPEED_MPS * math.cos(a), SPEED_MPS * math.sin(a)])
    return p, v


def _follower(offset_en: tuple[float, float], start: np.ndarray) -> Vehicle:
    e, n = offset_en
    params = FollowParams(enable=True, sysid=LEAD_SYSID, offset_ned_m=(n, e, -ALT_M),
                          alt_type=0, dist_max_m=1000.0)
    v = Vehicle.flying((float(start[0] + e), float(start[1] + n), ALT_M))
    v.follow = FollowEstimate(OWN_SYSID, params)
    v.set_mode(CopterMode.FOLLOW)
    return v


def run(duration_s: float = 300.0, seed: int = 1, n: int = 8, sigma_m: float = 3.0,
        dropout: float = 0.3, q_a: float = 0.05, radius_m: float = 30.0,
        settle_s: float = 30.0) -> dict[str, Result]:
    """One run: the fused feed's and the raw beacon's slot errors, same observations."""
    rng = np.random.default_rng(seed)
    offset = Formation(n, radius_m).slot_offset(1)
    p0, v0 = truth(0.0)
    fused, raw = _follower(offset, p0), _follower(offset, p0)
    model = models.ConstantVelocity(q_a)
    kf = TrackFilter(model, np.array([p0[0], p0[1], 0.0, 0.0]),
                     np.diag([sigma_m**2, sigma_m**2, 25.0, 25.0]), 0.0)
    R = np.eye(2) * sigma_m**2
    errors: dict[str, list[float]] = {"fused": [], "raw": []}
    sent: dict[str, list[float]] = {"fused": [], "raw": []}
    steps = int(round(duration_s / DT_S))
    per_obs = int(round(1.0 / DT_S))
    gaps = gaps_in(duration_s)
    assert fused.follow is not None and raw.follow is not None
    fused_f, raw_f = fused.follow, raw.follow
    for k in range(1, steps + 1):
        t = k * DT_S
        p, _ = truth(t)
        # the vehicles fly to t on what they were sent at t - DT_S (the lockstep's step)
        for vehicle, name in ((fused, "fused"), (raw, "raw")):
            h = DT_S / SUBSTEPS
            for j in range(1, SUBSTEPS + 1):
                vehicle.step(h, t - DT_S + j * h)
            if t >= settle_s:
                slot = p + np.array(offset)
                errors[name].append(float(np.hypot(*(np.array(vehicle.position_m[:2]) - slot))))
        kf.predict_to(t)
        if k % per_obs == 0:
            in_gap = any(g <= t < g + GAP_LEN_S for g in gaps)
            zs = [p + rng.normal(0.0, sigma_m, 2) for _ in range(n)]
            kept = [z for z, drop in zip(zs, rng.random(n) < dropout, strict=True)
                    if not drop and not in_gap]
            for z in kept:
                kf.update(z, R)
            if kept:  # follower 1's beacon: the first observation that came through
                z = kept[0]
                raw_f.on_fix(LEAD_SYSID, Fix(t, (float(z[0]), float(z[1]), 0.0)), t)
        x = kf.x
        if t >= settle_s:
            sent["fused"].append(float(np.hypot(x[0] - p[0], x[1] - p[1])))
            if raw_f.fix is not None and raw_f.fix.t_s == t:
                sent["raw"].append(float(np.hypot(raw_f.fix.position_m[0] - p[0],
                                                  raw_f.fix.position_m[1] - p[1])))
        fused_f.on_fix(LEAD_SYSID, Fix(t, (float(x[0]), float(x[1]), 0.0),
                                      (float(x[2]), float(x[3]), 0.0)), t)
    out = {}
    for name, vehicle in (("fused", fused), ("raw", raw)):
        e = np.array(errors[name])
        assert vehicle.follow is not None
        out[name] = Result(float(np.sqrt(np.mean(e**2))), float(np.percentile(e, 95)),
                           vehicle.follow.resets,
                           float(np.sqrt(np.mean(np.square(sent[name])))))
    return out


def gaps_in(duration_s: float) -> tuple[float, ...]:
    """The fixed gaps inside a run of `duration_s` (a short run: one, at its middle)."""
    inside = tuple(g for g in GAPS_S if g + GAP_LEN_S < duration_s)
    return inside or (duration_s / 2,)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=300.0, metavar="S")
    ap.add_argument("--seeds", type=int, default=5, help="runs, seeds 1..N (default 5)")
    ap.add_argument("--followers", type=int, default=8)
    ap.add_argument("--sigma", type=float, default=3.0, metavar="M")
    ap.add_argument("--json", default=None, metavar="PATH")
    a = ap.parse_args()
    rows = []
    for seed in range(1, a.seeds + 1):
        r = run(a.duration, seed, a.followers, a.sigma)
        rows.append({k: dataclasses.asdict(v) for k, v in r.items()})
        f, w = r["fused"], r["raw"]
        print(f"seed {seed}: fused RMS {f.rms_m:.2f} m (p95 {f.p95_m:.2f}, resets {f.resets},"
              f" estimate sent {f.estimate_rms_m:.2f}) | raw RMS {w.rms_m:.2f} m"
              f" (p95 {w.p95_m:.2f}, resets {w.resets}, beacon {w.estimate_rms_m:.2f})")
    for name in ("fused", "raw"):
        rms = [row[name]["rms_m"] for row in rows]
        resets = sum(row[name]["resets"] for row in rows)
        print(f"{name}: slot error RMS mean {np.mean(rms):.2f} m, worst {max(rms):.2f} m;"
              f" resets {resets} in {len(rows)} runs")
    fused_worst = max(row["fused"]["rms_m"] for row in rows)
    fused_resets = sum(row["fused"]["resets"] for row in rows)
    print(f"goal slot error RMS <= 1.5 m: {'met' if fused_worst <= 1.5 else 'NOT met'};"
          f" no reset across 3 s gaps: {'met' if fused_resets == 0 else 'NOT met'}")
    if a.json:
        Path(a.json).write_text(json.dumps({"args": vars(a), "runs": rows}, indent=2))


if __name__ == "__main__":
    main()
