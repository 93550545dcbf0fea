"""One follower's multi-target tracker: gating, association, initiation, deletion. Pure.

Every track is a Kalman filter over the project's motion model (`models`, the CV
model's layout [x, y, vx, vy]; `kalman.step_matrices` gives F, Q and B u), all tracks
stacked in arrays so that one step is a few numpy operations whatever their number.
The update is filterpy's (Joseph form, kept for numerical symmetry), generalised to
association weights: with beta_ij the weights of track i's detections and beta_0 = 1 -
sum_j beta_ij (`associate`),

    K = P H' S^-1,   y = sum_j beta_ij r_ij
    x = x + K y
    P = beta_0 P + (1 - beta_0) P_c + K (sum_j beta_ij r_ij r_ij' - y y') K'

with P_c = (I - K H) P (I - K H)' + K R K' the covariance after one detection. One-hot
weights (GNN) make it exactly the Kalman update with that detection.

A step may hold several scans of one instant, as the centralized tracker's
all-followers step does: initiation counts scans (each one more look), deletion counts
steps (time without a detection), a step hitting a track when at least
`step_hit_fraction` of its scans (since the track's birth) do, that share of them
rounded to the nearest whole scan, half down (one scan: when it does; 8 scans: 6; 7: 5):

- the confirmed tracks are associated first, the tentative ones with the detections
  left; every detection no track claims starts a tentative track there (single-point
  initiation): position z with covariance R, velocity 0 with a wide prior
  (`init_sigma_mps` per axis);
- a scan hits a track when its weights sum to at least one half;
- a tentative track is confirmed at `confirm_hits` hits within its first
  `confirm_window` scans (its first detection one of them), and dropped once it can no
  longer reach them;
- a confirmed track is dropped after `delete_misses` steps in a row that missed it, or
  once its position standard deviation (the root of half the trace) passes
  `max_sigma_m`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fleettrack.core import kalman, models
from fleettrack.core.multitarget.associate import GNN, Associator
from fleettrack.core.multitarget.gating import gate, gate_threshold
from fleettrack.core.multitarget.types import Scan, Track, TrackStatus
from fleettrack.core.types import FloatArray

IntArray = NDArray[np.int64]
_EYE4 = np.eye(4)
HIT_WEIGHT = 0.5
"""A scan hits a track when its association weights sum to at least this."""


@dataclass(frozen=True, slots=True)
class TrackerConfig:
    """A tracker's collaborators and thresholds, fixed for its life."""

    model: models.MotionModel = models.ConstantVelocity(0.01)
    associator: Associator = field(default_factory=GNN)
    p_gate: float = 0.99
    confirm_hits: int = 4
    confirm_window: int = 5
    delete_misses: int = 3
    max_sigma_m: float = 50.0
    init_sigma_mps: float = 2.0
    step_hit_fraction: float = 0.75
    """A step of several scans hits a track when at least this share of them do
    (rounded to the nearest whole scan, half down): a track that holds on only by the
    detections of targets beside it (a target that ended where others pass) is missed,
    a target seen at p_D 0.9 is not, by 8 sensors as by 7 (rounded up, 7 would need 6
    hits: a fleet that lost one sensor would drop its targets' tracks)."""
    first_id: int = 1
    """The first track id this tracker gives out (ids then count up: a fleet gives each
    follower its own range)."""

    def __post_init__(self) -> None:
        if self.model.order != 2 or self.model.adaptation(np.zeros(4), np.eye(4)) is not None:
            raise ValueError("the multi-target tracker needs a fixed position-velocity model "
                             "(cv)")
        gate_threshold(self.p_gate)
        if not 1 <= self.confirm_hits <= self.confirm_window:
            raise ValueError(f"confirm_hits must lie in 1..confirm_window "
                             f"({self.confirm_window}), got {self.confirm_hits}")
        if self.delete_misses < 1:
            raise ValueError(f"delete_misses must be >= 1, got {self.delete_misses}")
        if not self.max_sigma_m > 0 or not self.init_sigma_mps > 0:
            raise ValueError("max_sigma_m and init_sigma_mps must be > 0")
        if not 0.0 < self.step_hit_fraction <= 1.0:
            raise ValueError(f"step_hit_fraction must lie in (0, 1], got "
                             f"{self.step_hit_fraction}")
        if self.first_id < 0:
            raise ValueError(f"first_id must be >= 0, got {self.first_id}")


class Tracker:
    """The tracks of one follower, stepped by its scans; time is the scans' `t_s`."""

    def __init__(self, config: TrackerConfig, t0_s: float = 0.0):
        self.config = config
        self.t_s = float(t0_s)
        self._threshold = gate_threshold(config.p_gate)
        self.x: FloatArray = np.zeros((0, 4))
        self.P: FloatArray = np.zeros((0, 4, 4))
        self.ids: IntArray = np.zeros(0, dtype=np.int64)
        self.confirmed: NDArray[np.bool_] = np.zeros(0, dtype=bool)
        self.age: IntArray = np.zeros(0, dtype=np.int64)
        self.hits: IntArray = np.zeros(0, dtype=np.int64)
        self.misses: IntArray = np.zeros(0, dtype=np.int64)
        self._hit: NDArray[np.bool_] = np.zeros(0, dtype=bool)  # this scan
        self._step_hits: IntArray = np.zeros(0, dtype=np.int64)  # this step's scans: hits
        self._step_looks: IntArray = np.zeros(0, dtype=np.int64)  # and scans since birth
        self._next_id = config.first_id

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    # -- one step -------------------------------------------------------------------

    def step(self, scans: Sequence[Scan]) -> tuple[Track, ...]:
        """Fuse a step's scans in time order, then drop the confirmed tracks no scan of
        `delete_misses` steps hit; the confirmed tracks after it."""
        self._step_hits = np.zeros(len(self), dtype=np.int64)
        self._step_looks = np.zeros(len(self), dtype=np.int64)
        for scan in scans:
            self._scan(scan)
        self._end_step()
        return self.tracks()

    def update(self, scan: Scan) -> None:
        """A step of one scan."""
        self.step([scan])

    def predict_to(self, t_s: float) -> None:
        """Every track to `t_s`: x = F x + B u, P = F P F' + Q."""
        dt = t_s - self.t_s
        if dt < 0:
            raise kalman.LateObservationError(f"t={t_s} is before the tracker time {self.t_s}")
        if dt > 0:
            F, Q, Bu = kalman.step_matrices(self.config.model, dt)
            self.x = self.x @ F.T + Bu
            self.P = F @ self.P @ F.T + Q
            self.t_s = float(t_s)

    def _scan(self, scan: Scan) -> None:
        """One scan: predict to its time, gate, associate, update, start tracks on the
        detections no track claims, then confirm or drop tentative ones. The confirmed tracks
        take their detections first, the tentative ones what is left: a tentative track
        on a target never takes a detection from the target's confirmed track."""
        self.predict_to(scan.t_s)
        z, R = scan.z, scan.R
        m = z.shape[0]
        self._hit = np.zeros(len(self), dtype=bool)
        free = np.ones(m, dtype=bool)
        for group in (self.confirmed.nonzero()[0], (~self.confirmed).nonzero()[0]):
            if group.size and free.any():
                self._associate(group, scan, free)
        fresh = z[free]
        if fresh.shape[0]:
            self._start(fresh, R)
        self._manage()

    def _associate(self, group: IntArray, scan: Scan, free: NDArray[np.bool_]) -> None:
        """Tracks `group` against the scan's detections still `free` (cleared where a
        track claims one)."""
        cols = free.nonzero()[0]
        g = gate(self.x[group], self.P[group], scan.z[cols], scan.R, self._threshold)
        a = self.config.associator.associate(g, scan.p_detect, self.config.p_gate,
                                             scan.clutter_density)
        free[cols[a.claimed]] = False
        weight = a.beta.sum(axis=1)
        self._hit[group] |= weight >= HIT_WEIGHT
        sub = (weight > 0.0).nonzero()[0]
        if sub.size:
            self._weighted_update(group[sub], a.beta[sub], g.r[sub], g.S_inv[sub], scan.R)

    def _weighted_update(self, rows: IntArray, beta: FloatArray, r: FloatArray,
                         S_inv: FloatArray, R: FloatArray) -> None:
        x, P = self.x[rows], self.P[rows]
        # K = P H' S^-1 (H selects the position)
        K = P[:, :, :2] @ S_inv
        Kt = K.transpose(0, 2, 1)
        # P_c = (I - K H) P (I - K H)' + K R K' (Joseph form)
        I_KH = np.empty_like(P)
        I_KH[:] = _EYE4
        I_KH[:, :, :2] -= K
        Pc = I_KH @ P @ I_KH.transpose(0, 2, 1) + K @ R @ Kt
        best = beta.argmax(axis=1)
        each = np.arange(beta.shape[0])
        if (beta[each, best] == 1.0).all():
            # one-hot weights (GNN): the Kalman update with that detection; the general
            # form below gives the same numbers, its extra terms being exact zeros
            x = x + np.einsum("nij,nj->ni", K, r[each, best])
            P = Pc
        else:
            b0 = 1.0 - beta.sum(axis=1)
            # y = sum_j beta_ij r_ij
            y = np.einsum("nm,nmk->nk", beta, r)
            x = x + np.einsum("nij,nj->ni", K, y)
            # the spread of the weighted innovations: sum_j beta_ij r r' - y y'
            spread = np.einsum("nm,nmk,nml->nkl", beta, r, r) - y[:, :, None] * y[:, None, :]
            P = (b0[:, None, None] * P + (1.0 - b0)[:, None, None] * Pc + K @ spread @ Kt)
        self.x[rows] = x
        self.P[rows] = P

    def _start(self, z: FloatArray, R: FloatArray) -> None:
        """Tentative tracks at detections z (k, 2): position z (covariance R), velocity 0
        with variance init_sigma_mps^2 per axis."""
        k = z.shape[0]
        x0 = np.zeros((k, 4))
        x0[:, :2] = z
        P0 = np.zeros((k, 4, 4))
        P0[:, :2, :2] = R
        P0[:, 2, 2] = P0[:, 3, 3] = self.config.init_sigma_mps**2
        ids = np.arange(self._next_id, self._next_id + k, dtype=np.int64)
        self._next_id += k
        self.x = np.concatenate([self.x, x0])
        self.P = np.concatenate([self.P, P0])
        self.ids = np.concatenate([self.ids, ids])
        zeros = np.zeros(k, dtype=np.int64)
        self.confirmed = np.concatenate([self.confirmed, np.zeros(k, dtype=bool)])
        self.age = np.concatenate([self.age, zeros])
        self.hits = np.concatenate([self.hits, zeros])
        self.misses = np.concatenate([self.misses, zeros])
        self._hit = np.concatenate([self._hit, np.ones(k, dtype=bool)])
        self._step_hits = np.concatenate([self._step_hits, zeros])
        self._step_looks = np.concatenate([self._step_looks, zeros])

    def _manage(self) -> None:
        """The scan's end: count the tentative tracks' looks and hits, confirm, drop the
        hopeless."""
        c = self.config
        hit = self._hit
        self._step_hits += hit
        self._step_looks += 1
        self.age += 1
        self.hits += hit
        self.confirmed |= self.hits >= c.confirm_hits
        self._keep(self.confirmed
                   | (self.age - self.hits <= c.confirm_window - c.confirm_hits))
        self._hit = np.zeros(len(self), dtype=bool)

    def _end_step(self) -> None:
        """The step's end: count the misses, drop the lost confirmed tracks."""
        c = self.config
        seen = self._step_hits >= np.ceil(c.step_hit_fraction * self._step_looks - 0.5)
        self.misses = np.where(seen, 0, self.misses + 1)
        var = self.P[:, 0, 0] + self.P[:, 1, 1]
        self._keep(~(self.confirmed & ((self.misses >= c.delete_misses)
                                       | (var > 2.0 * c.max_sigma_m**2))))

    def _keep(self, keep: NDArray[np.bool_]) -> None:
        if not keep.all():
            self.x, self.P, self.ids = self.x[keep], self.P[keep], self.ids[keep]
            self.confirmed, self.age = self.confirmed[keep], self.age[keep]
            self.hits, self.misses = self.hits[keep], self.misses[keep]
            self._hit = self._hit[keep]
            self._step_hits, self._step_looks = self._step_hits[keep], self._step_looks[keep]

    # -- what it reports --------------------------------------------------------------

    def tracks(self, tentative: bool = False) -> tuple[Track, ...]:
        """The confirmed tracks (with `tentative`, every track), as `Track`s."""
        out = []
        for i in range(len(self)):
            if self.confirmed[i] or tentative:
                status = TrackStatus.CONFIRMED if self.confirmed[i] else TrackStatus.TENTATIVE
                out.append(Track(int(self.ids[i]), self.t_s, self.x[i].copy(),
                                 self.P[i].copy(), status))
        return tuple(out)

    def confirmed_positions(self) -> FloatArray:
        """(k, 2) the confirmed tracks' positions (what GOSPA scores)."""
        return self.x[self.confirmed, :2]

    def set_state(self, track_id: int, x: FloatArray, P: FloatArray) -> None:
        """Replace one track's estimate (a fusion of tracks writes its result back)."""
        where = np.flatnonzero(self.ids == track_id)
        if where.size != 1:
            raise KeyError(f"no track {track_id}")
        if x.shape != (4,) or P.shape != (4, 4) or not math.isfinite(float(np.sum(P))):
            raise ValueError(f"x {x.shape} / P {P.shape} do not fit a track")
        self.x[where[0]] = x
        self.P[where[0]] = P

    def adopt(self, track_id: int, x: FloatArray, P: FloatArray) -> None:
        """A track the fleet detected this step (the fusion of tracks): its fused estimate
        replaces this one's, confirmed and hit; a new track under `track_id` when there
        is none."""
        if not any(self.ids == track_id):
            self._start(x[None, :2], P[:2, :2])
            self.ids[-1] = track_id
            self._hit[-1] = False
        self.set_state(track_id, x, P)
        i = int(np.flatnonzero(self.ids == track_id)[0])
        self.confirmed[i] = True
        self.misses[i] = 0

    def copy(self) -> Tracker:
        """An independent tracker in this one's state (a fleet keeps snapshots to step a
        past instant again when a late scan of it arrives)."""
        other = Tracker.__new__(Tracker)
        other.__dict__.update(self.__dict__)
        for name in ("x", "P", "ids", "confirmed", "age", "hits", "misses", "_hit",
                     "_step_hits", "_step_looks"):
            setattr(other, name, getattr(self, name).copy())
        return other

    def drop(self, track_id: int) -> None:
        """Delete one track (a fusion of tracks found it a duplicate of another)."""
        self._keep(self.ids != track_id)
