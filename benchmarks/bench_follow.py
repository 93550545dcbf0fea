"""FOLLOW mode fed the fleet's estimate at 10 Hz against FOLLOW fed the raw 1 Hz beacon.

    .venv/bin/python benchmarks/bench_follow.py                 # 300 s, seeds 1..5
    .venv/bin/python benchmarks/bench_follow.py --duration 120 --seeds 3 --json F.json

One run, three simulated ArduCopters in FOLLOW (`fleettrack.sim.vehicle`, AP_Follow's
estimate in `fleettrack.sim.follow`), each given its formation slot as FOLL_OFS_* and
the same observations of the same target:

- **fused**: what `--guidance follow` sends: the tracker's estimate (position, velocity,
  covariance, the observation's time) as FOLLOW_TARGET at 10 Hz. The estimate is the
  fleet's, taken here as its centralized twin (every follower's observations in one
  filter, the reference the fused estimates match: docs/performance.md), with the
  scenario's constant-velocity model.
- **fused_ca**: the same from a constant-acceleration estimate (`q_j` = `Q_J`) of the
  same observations, its acceleration sent too (`companion.guidance` sends one for a
  model that has it).
- **raw**: FOLLOW_TARGET built straight from each 1 Hz observation, position bit only,
  as a beacon app (MAVSDK's FollowMe) sends it.

The target drives at 5 m/s on a 150 m circle (in the local frame, around home); each of
the N followers observes it once a second with `sigma` m noise, each observation lost
with probability 30 % (seeded), and every follower's observations are cut for 3 s at
fixed times (`GAPS_S`), so the raw beacon has gaps of 3 s and more. Figures: the slot
error RMS (vehicle against true target + slot, horizontal, after `settle` s), its 95th
percentile, and how many times AP_Follow's estimate was lost and reset; and where the
error comes from: the FOLLOW_TARGET's own position and velocity errors, AP_Follow's
shaped estimate against the target, and the vehicle against the shaped estimate plus the
slot (its position loop). Goal: the fused slot error RMS <= 1.5 m and no reset.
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
from fleettrack.core.follow_feed import FollowFeed  # noqa: E402
from fleettrack.core.formation import Formation  # noqa: E402
from fleettrack.core.kalman import TrackFilter  # noqa: E402
from fleettrack.core.types import FINAL_STAGE, Estimate  # noqa: E402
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


Q_J = 5e-4
"""The constant-acceleration feed's white-jerk PSD (m^2/s^5), one value for every run."""
FEEDS = ("fused", "fused_ca", "feed", "raw")
"""The vehicles of a run: the CV estimate, the constant-acceleration one (a fixed `q_j`),
the follow feed on the CV estimate (`core.follow_feed`, adaptive CA), the raw beacon."""


@dataclass(frozen=True, slots=True)
class Result:
    rms_m: float
    p95_m: float
    resets: int
    estimate_rms_m: float
    """The FOLLOW_TARGET positions' own error RMS (what the vehicle cannot do better than)."""
    velocity_rms_m: float = 0.0
    """The FOLLOW_TARGET velocities' error RMS (m/s; the raw beacon sends none: 0)."""
    shaped_rms_m: float = 0.0
    """AP_Follow's shaped estimate against the true target (the estimate + the shaping)."""
    loop_rms_m: float = 0.0
    """The vehicle against the shaped estimate plus the slot (its position loop)."""


def truth(t: float) -> tuple[np.ndarray, np.ndarray]:
    """The target's position and velocity (ENU) at t: a circle at SPEED_MPS."""
    w = SPEED_MPS / TURN_RADIUS_M
    a = w * t
    p = np.array([TURN_RADIUS_M * math.sin(a), TURN_RADIUS_M * (1 - math.cos(a))])
    v = np.array([SPEED_MPS * math.cos(a), SPEED_MPS * math.sin(a)])
    return p, v


def _follower(offset_en: tuple[float, float], start: np.ndarray,
              shaping: tuple[float, float] | None = None) -> Vehicle:
    e, n = offset_en
    params = FollowParams(enable=True, sysid=LEAD_SYSID, offset_ned_m=(n, e, -ALT_M),
                          alt_type=0, dist_max_m=1000.0)
    if shaping is not None:
        params = dataclasses.replace(params, accel_ne_mps2=shaping[0],
                                     jerk_ne_mps3=shaping[1])
    v = Vehicle.flying((float(start[0] + e), float(start[1] + n), ALT_M))
    v.follow = FollowEstimate(OWN_SYSID, params)
    v.set_mode(CopterMode.FOLLOW)
    return v


def _filter(model: models.MotionModel, p0: np.ndarray, sigma_m: float) -> TrackFilter:
    """The fleet's estimate as its centralized twin, started at the first position."""
    extra = [1.0, 1.0] if model.order >= 3 else []
    x0 = np.zeros(2 * model.order)
    x0[:2] = p0
    return TrackFilter(model, x0, np.diag([sigma_m**2, sigma_m**2, 25.0, 25.0, *extra]), 0.0)


def _fix_of(x: np.ndarray, t: float) -> Fix:
    """What `--guidance follow` sends (`companion.guidance.follow_target_of`), as read."""
    acc = (float(x[4]), float(x[5]), 0.0) if x.shape[0] >= 6 else (0.0, 0.0, 0.0)
    return Fix(t, (float(x[0]), float(x[1]), 0.0), (float(x[2]), float(x[3]), 0.0), acc)


def run(duration_s: float = 300.0, seed: int = 1, n: int = 8, sigma_m: float = 3.0,
        dropout: float = 0.3, q_a: float = 0.05, radius_m: float = 30.0,
        settle_s: float = 30.0, q_j: float = Q_J,
        shaping: tuple[float, float] | None = None) -> dict[str, Result]:
    """One run: each feed's slot error and where it comes from, same observations.
    `shaping`: (FOLL_ACCEL_NE, FOLL_JERK_NE) for every vehicle (None: the defaults)."""
    rng = np.random.default_rng(seed)
    offset = np.array(Formation(n, radius_m).slot_offset(1))
    p0, v0 = truth(0.0)
    vehicles = {name: _follower((float(offset[0]), float(offset[1])), p0, shaping)
                for name in FEEDS}
    fleet_model = models.ConstantVelocity(q_a)
    filters = {"fused": _filter(fleet_model, p0, sigma_m),
               "fused_ca": _filter(models.ConstantAcceleration(q_j), p0, sigma_m)}
    feed = FollowFeed(fleet_model)
    R = np.eye(2) * sigma_m**2
    keys = ("slot", "sent", "vel", "shaped", "loop")
    err: dict[str, dict[str, list[float]]] = {name: {k: [] for k in keys} for name in FEEDS}
    steps = int(round(duration_s / DT_S))
    per_obs = int(round(1.0 / DT_S))
    gaps = gaps_in(duration_s)
    follow = {name: vehicle.follow for name, vehicle in vehicles.items()}
    raw_f = follow["raw"]
    assert raw_f is not None
    for k in range(1, steps + 1):
        t = k * DT_S
        p, v = truth(t)
        # the vehicles fly to t on what they were sent at t - DT_S (the lockstep's step)
        for name, vehicle in vehicles.items():
            h = DT_S / SUBSTEPS
            for j in range(1, SUBSTEPS + 1):
                vehicle.step(h, t - DT_S + j * h)
            f = follow[name]
            if t >= settle_s and f is not None and f.shaped is not None:
                at = np.array(vehicle.position_m[:2])
                shaped = np.array(f.shaped[0][:2])
                err[name]["slot"].append(float(np.hypot(*(at - p - offset))))
                err[name]["shaped"].append(float(np.hypot(*(shaped - p))))
                err[name]["loop"].append(float(np.hypot(*(at - shaped - offset))))
        for kf in filters.values():
            kf.predict_to(t)
        if k % per_obs == 0:
            in_gap = any(g <= t < g + GAP_LEN_S for g in gaps)
            zs = [p + rng.normal(0.0, sigma_m, 2) for _ in range(n)]
            kept = [z for z, drop in zip(zs, rng.random(n) < dropout, strict=True)
                    if not drop and not in_gap]
            for z in kept:
                for kf in filters.values():
                    kf.update(z, R)
            if kept:  # follower 1's beacon: the first observation that came through
                z = kept[0]
                raw_f.on_fix(LEAD_SYSID, Fix(t, (float(z[0]), float(z[1]), 0.0)), t)
        if t >= settle_s and raw_f.fix is not None and raw_f.fix.t_s == t:
            err["raw"]["sent"].append(float(np.hypot(raw_f.fix.position_m[0] - p[0],
                                                     raw_f.fix.position_m[1] - p[1])))
        fused = filters["fused"]
        sent = {name: kf.x for name, kf in filters.items()}
        sent["feed"] = feed.step(Estimate(1, t, FINAL_STAGE, fused.x.copy(), fused.P.copy()))[0]
        for name, x in sent.items():
            if t >= settle_s:
                err[name]["sent"].append(float(np.hypot(x[0] - p[0], x[1] - p[1])))
                err[name]["vel"].append(float(np.hypot(x[2] - v[0], x[3] - v[1])))
            f = follow[name]
            assert f is not None
            f.on_fix(LEAD_SYSID, _fix_of(x, t), t)
    out = {}
    for name in FEEDS:
        e = err[name]
        f = follow[name]
        assert f is not None
        out[name] = Result(_rms(e["slot"]), float(np.percentile(e["slot"], 95)), f.resets,
                           _rms(e["sent"]), _rms(e["vel"]), _rms(e["shaped"]),
                           _rms(e["loop"]))
    return out


def _rms(values: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(values)))) if values else 0.0


def gaps_in(duration_s: float) -> tuple[float, ...]:
    """The fixed gaps inside a run of `duration_s` (a short run: one, at its middle)."""
    inside = tuple(g for g in GAPS_S if g + GAP_LEN_S < duration_s)
    return inside or (duration_s / 2,)


def main() -> None:
    global TURN_RADIUS_M
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=300.0, metavar="S")
    ap.add_argument("--seeds", type=int, default=5, help="runs, seeds 1..N (default 5)")
    ap.add_argument("--followers", type=int, default=8)
    ap.add_argument("--sigma", type=float, default=3.0, metavar="M")
    ap.add_argument("--json", default=None, metavar="PATH")
    ap.add_argument("--q-j", type=float, default=Q_J, metavar="PSD",
                    help=f"the constant-acceleration feed's jerk PSD (default {Q_J})")
    ap.add_argument("--turn-radius", type=float, default=TURN_RADIUS_M, metavar="M",
                    help=f"the target's circle (default {TURN_RADIUS_M:.0f} m; 1e6: a line)")
    ap.add_argument("--shaping", type=float, nargs=2, default=None,
                    metavar=("ACCEL", "JERK"),
                    help="FOLL_ACCEL_NE and FOLL_JERK_NE for every vehicle (default: 2.5 5)")
    a = ap.parse_args()
    TURN_RADIUS_M = a.turn_radius
    rows = []
    shaping = tuple(a.shaping) if a.shaping else None
    for seed in range(1, a.seeds + 1):
        r = run(a.duration, seed, a.followers, a.sigma, q_j=a.q_j, shaping=shaping)
        rows.append({k: dataclasses.asdict(v) for k, v in r.items()})
        print(f"seed {seed}: " + " | ".join(
            f"{name} RMS {x.rms_m:.2f} m (p95 {x.p95_m:.2f}, resets {x.resets}, sent"
            f" {x.estimate_rms_m:.2f} m {x.velocity_rms_m:.2f} m/s, shaped"
            f" {x.shaped_rms_m:.2f}, loop {x.loop_rms_m:.2f})" for name, x in r.items()))
    for name in FEEDS:
        rms = [row[name]["rms_m"] for row in rows]
        resets = sum(row[name]["resets"] for row in rows)
        parts = {k: np.mean([row[name][k] for row in rows])
                 for k in ("estimate_rms_m", "velocity_rms_m", "shaped_rms_m", "loop_rms_m")}
        print(f"{name}: slot error RMS mean {np.mean(rms):.2f} m, worst {max(rms):.2f} m;"
              f" resets {resets} in {len(rows)} runs; sent position"
              f" {parts['estimate_rms_m']:.2f} m, velocity {parts['velocity_rms_m']:.2f} m/s;"
              f" shaped {parts['shaped_rms_m']:.2f} m; position loop {parts['loop_rms_m']:.2f} m")
    for name in ("fused", "fused_ca", "feed"):
        worst = max(row[name]["rms_m"] for row in rows)
        resets = sum(row[name]["resets"] for row in rows)
        print(f"{name}: goal slot error RMS <= 1.5 m: {'met' if worst <= 1.5 else 'NOT met'};"
              f" no reset across 3 s gaps: {'met' if resets == 0 else 'NOT met'}")
    if a.json:
        Path(a.json).write_text(json.dumps({"args": vars(a), "runs": rows}, indent=2))


if __name__ == "__main__":
    main()
