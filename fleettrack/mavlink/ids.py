"""System and component id conventions of the fleet.

- UAV i (1..MAX_UAV) is MAVLink system i. Its components:
  autopilot 1 (MAV_COMP_ID_AUTOPILOT1, the simulated or real flight controller),
  companion 191 (MAV_COMP_ID_ONBOARD_COMPUTER, the fleettrack companion process),
  sensor 100 (MAV_COMP_ID_CAMERA: the FOLLOW_TARGET observations delivered to
  follower i are sent as system i, component 100).
- The target is system 100 (its GLOBAL_POSITION_INT comes from component 1).
- The ground/simulator is system 250, component 190 (MAV_COMP_ID_MISSIONPLANNER).

A real autopilot would replace the simulated one under the same ids.
"""

from __future__ import annotations

from dataclasses import dataclass

AUTOPILOT_COMPONENT = 1  # MAV_COMP_ID_AUTOPILOT1
SENSOR_COMPONENT = 100  # MAV_COMP_ID_CAMERA
COMPANION_COMPONENT = 191  # MAV_COMP_ID_ONBOARD_COMPUTER

TARGET_SYSTEM = 100
TARGET_COMPONENT = AUTOPILOT_COMPONENT
GROUND_SYSTEM = 250
GROUND_COMPONENT = 190  # MAV_COMP_ID_MISSIONPLANNER

RUN_INFO_STATUSTEXT_ID = 4242
"""STATUSTEXT id of the simulator's chunked JSON run header (scenario text, seed, run)."""
RUN_END_STATUSTEXT_ID = 4243
"""STATUSTEXT id of the simulator's closing record."""
SCENARIO_DIGEST_TUNNEL_TYPE = 42110
"""TUNNEL payload type (private range, >= 32768) of the simulator's answer to a
companion's HEARTBEAT: the SHA-256 of the scenario it flies (`codec.scenario_digest_msg`)."""

MAX_UAV = TARGET_SYSTEM - 1
"""Followers are systems 1..99, below the target's system id."""


@dataclass(frozen=True, slots=True)
class Endpoint:
    """A MAVLink (system id, component id) pair."""

    system: int
    component: int

    def __post_init__(self) -> None:
        if not 1 <= self.system <= 255 or not 0 <= self.component <= 255:
            raise ValueError(f"invalid MAVLink ids {self.system}/{self.component}")


def check_fleet_size(n: int, what: str = "fleet.uavs") -> int:
    """`n` if a fleet of `n` followers has system ids (1..MAX_UAV), else ValueError in one
    line naming `what` and the limit."""
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_UAV:
        raise ValueError(f"{what}: a fleet has 1..{MAX_UAV} followers (MAVLink system ids "
                         f"1..{MAX_UAV}; {TARGET_SYSTEM} is the target's), got {n!r}")
    return n


def _check_uav(uav: int) -> int:
    if not 1 <= uav <= MAX_UAV:
        raise ValueError(f"UAV id must be 1..{MAX_UAV}, got {uav}")
    return uav


def uav_system(uav: int) -> int:
    """MAVLink system id of follower `uav` (1-based)."""
    return _check_uav(uav)


def autopilot(uav: int) -> Endpoint:
    return Endpoint(uav_system(uav), AUTOPILOT_COMPONENT)


def companion(uav: int) -> Endpoint:
    return Endpoint(uav_system(uav), COMPANION_COMPONENT)


def sensor(uav: int) -> Endpoint:
    """Sender of the FOLLOW_TARGET observations delivered to follower `uav`."""
    return Endpoint(uav_system(uav), SENSOR_COMPONENT)


TARGET = Endpoint(TARGET_SYSTEM, TARGET_COMPONENT)
GROUND = Endpoint(GROUND_SYSTEM, GROUND_COMPONENT)


def fleet_systems(n_uav: int) -> frozenset[int]:
    """Every system id of a fleet of `n_uav` followers: the followers, the target, the ground.

    Suitable as a Codec's `allowed_systems`.
    """
    check_fleet_size(n_uav, "fleet size")
    return frozenset(range(1, n_uav + 1)) | {TARGET_SYSTEM, GROUND_SYSTEM}
