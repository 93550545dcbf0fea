"""Observations off the step grid: fuse them at their own timestamps. Pure.

A free-running companion steps on its own clock; its observations were taken
whenever the sensor took them, a little before the step or, when they came
late, before the previous one. `observation_at` carries an observation taken
at t_z to the step time t along the filter's prediction: with x predicted from
the filter's time to both t_z and t,

    z' = z + H (x(t) - x(t_z)),      R' = R + H Q(|t - t_z|) H'

so the innovation the step forms, z' - H x(t), is z - H x(t_z): the residual at
the observation's own time. The process noise between the two times grows the
variance (the correlation of that noise with the state is neglected: for gaps
of a step or two it is orders of magnitude below the sensor's variance). An
observation before the filter's time is handled the same way (F of a negative
gap runs the model backward), so late data is fused, not dropped.

`combine` merges the observations of one step into one (information-weighted
mean, exact for independent observations of the same position), since a step
takes at most one.
"""

from __future__ import annotations

from collections.abc import Sequence

from fleettrack.core import models
from fleettrack.core.types import FloatArray, Observation


def observation_at(model: models.MotionModel, x: FloatArray, t_x_s: float,
                   obs: Observation, t_s: float) -> Observation:
    """`obs` (taken at obs.t_s) as an observation at `t_s`, predicted from state x at t_x_s."""
    if obs.t_s == t_s:
        return obs
    a = models.F(model, t_s - t_x_s) @ x + models.u(model, t_s - t_x_s)
    b = models.F(model, obs.t_s - t_x_s) @ x + models.u(model, obs.t_s - t_x_s)
    q = models.Q(model, abs(t_s - obs.t_s))
    return Observation(
        t_s=t_s,
        z_m=(obs.z_m[0] + float(a[0] - b[0]), obs.z_m[1] + float(a[1] - b[1])),
        var_m2=(obs.var_m2[0] + float(q[0, 0]), obs.var_m2[1] + float(q[1, 1])),
    )


def combine(observations: Sequence[Observation]) -> Observation:
    """One observation from several at the same time: per axis, the information-weighted
    mean z = sum(z_i / var_i) / sum(1 / var_i), with variance 1 / sum(1 / var_i)."""
    if not observations:
        raise ValueError("nothing to combine")
    first = observations[0]
    if len(observations) == 1:
        return first
    if any(o.t_s != first.t_s for o in observations):
        raise ValueError("combine observations of one time only (carry them first)")
    z, var = [], []
    for axis in range(2):
        info = sum(1.0 / o.var_m2[axis] for o in observations)
        z.append(sum(o.z_m[axis] / o.var_m2[axis] for o in observations) / info)
        var.append(1.0 / info)
    return Observation(first.t_s, (z[0], z[1]), (var[0], var[1]))
