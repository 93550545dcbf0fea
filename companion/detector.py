"""A follower's bearing sensor on the companion: LANDING_TARGET in, `Detection` out.

The sensor's LANDING_TARGET (body FRD angles) comes ahead of the autopilot's stream of
the same instant; it waits for the vehicle's pose at its time: the last ATTITUDE and
the LOCAL_POSITION_NED whose time reaches the detection's (`detection`). A detection
no pose reaches within a step is dropped (counted `rejected` by the node).
"""

from __future__ import annotations

import math
from typing import Any

from fleettrack.core.formation import Formation
from fleettrack.core.types import Detection
from fleettrack.mavlink import codec as mc
from fleettrack.scenario import Scenario


class RelativeSensor:
    def __init__(self, scenario: Scenario, uav: int):
        s = scenario.sensor
        self.bearing_var_rad2 = math.radians(s.bearing_sigma_deg) ** 2
        self.range_var_m2 = None if s.range_sigma_m is None else s.range_sigma_m**2
        self.dt_s = scenario.dt_s
        dx, dy = Formation(scenario.n_uavs, scenario.radius_m).slot_offset(uav)
        self.yaw = math.atan2(-dx, -dy) % (2 * math.pi)
        """The heading from the follower's slot to the formation's centre, its estimate."""
        self.attitude: Any = None
        self._pending: Any = None

    def heard(self, msg: Any) -> None:
        self._pending = msg  # the latest: a step takes one observation

    def detection(self, local_position_ned: Any, home: Any) -> Detection | None:
        """The pending detection seen from this pose, when the pose reaches its time;
        ValueError for one no pose of its step reached, or a malformed one."""
        lt = self._pending
        if lt is None or self.attitude is None:
            return None
        t_lt, t_pose = lt.time_usec / 1e6, local_position_ned.time_boot_ms / 1000.0
        if t_pose + 1e-3 < t_lt:
            return None  # an older pose: wait for the detection's own
        self._pending = None
        if t_pose - t_lt > self.dt_s + 1e-3:
            raise ValueError(f"no pose for the detection of t={t_lt:.3f} s")
        pose = mc.pose_from_msgs(local_position_ned, self.attitude)
        return mc.detection_from_landing_target(lt, pose, self.bearing_var_rad2,
                                                range_var_m2=self.range_var_m2)

