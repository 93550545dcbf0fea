"""UDP port plan of a fleet, from one base port (all overridable on the command line).

    base             simulator: link emulator / ground hub (companions send estimates here)
    base + 10 + i    simulator: autopilot of UAV i (setpoints, commands, heartbeats)
    base + 20 + i    companion i (observations, autopilot telemetry, neighbour estimates)
    14550            ground-station output (MAVProxy / QGroundControl), configurable
"""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_BASE_PORT = 15000
DEFAULT_GCS = ("127.0.0.1", 14550)
MAX_FLEET = 99


@dataclass(frozen=True, slots=True)
class PortPlan:
    base: int = DEFAULT_BASE_PORT

    def __post_init__(self) -> None:
        if not 1024 <= self.base <= 65535 - 20 - MAX_FLEET * 2:
            top = 65535 - 20 - MAX_FLEET * 2
            raise ValueError(f"base port must be 1024..{top}, got {self.base}")

    @property
    def hub(self) -> int:
        return self.base

    def autopilot(self, uav: int) -> int:
        return self.base + 10 + uav if uav < 10 else self.base + 200 + uav

    def companion(self, uav: int) -> int:
        return self.base + 20 + uav if uav < 10 else self.base + 400 + uav


def parse_udp(text: str, what: str = "address") -> tuple[str, int]:
    """'udp:HOST:PORT' or 'HOST:PORT' -> (host, port), with an error that says what to write."""
    t = text[4:] if text.startswith("udp:") else text
    host, sep, port = t.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{what} must look like udp:HOST:PORT, got {text!r}")
    return host, int(port)
