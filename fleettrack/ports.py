"""UDP port plan of a fleet, from one base port (all overridable on the command line).

    base                 simulator: link emulator / ground hub (companions send estimates here)
    base + k             ground router: station port k, k = 1..`MAX_STATIONS` (`stations` of
                         them; one ground station each, with its own streams and replies)
    base + 10 + i        simulator: autopilot of UAV i, i = 1..9 (setpoints, commands, heartbeats)
    base + 200 + i       simulator: autopilot of UAV i, i = 10..99
    base + 20 + i        companion i, i = 1..9 (observations, telemetry, neighbour estimates)
    base + 400 + i       companion i, i = 10..99
    14550                ground-station output (MAVProxy / QGroundControl), configurable

The first nine of each kind keep the compact layout of the paper's eight-follower
fleet (base + 11..19, base + 21..29); followers 10..99 have their own hundreds. A
plan for the largest fleet, `MAX_FLEET` followers (the MAVLink system ids below
the target's, `fleettrack.mavlink.ids.MAX_UAV`), spans base .. base + `SPAN`.
"""

from __future__ import annotations

from dataclasses import dataclass

from fleettrack.mavlink.ids import MAX_UAV, check_fleet_size

DEFAULT_BASE_PORT = 15000
DEFAULT_GCS = ("127.0.0.1", 14550)
MAX_FLEET = MAX_UAV
"""The largest fleet a plan (and the system ids) can hold."""
SPAN = 400 + MAX_FLEET
"""Highest offset from the base port a plan of `MAX_FLEET` followers uses."""
MAX_STATIONS = 9
"""The most station ports a plan reserves (base + 1..9, below the first autopilot's)."""
MIN_BASE_PORT = 1024
MAX_BASE_PORT = 65535 - SPAN


@dataclass(frozen=True, slots=True)
class PortPlan:
    base: int = DEFAULT_BASE_PORT
    stations: int = 0
    """How many ground-station ports (`station(k)`) the ground router binds."""

    def __post_init__(self) -> None:
        if isinstance(self.stations, bool) or not isinstance(self.stations, int) or not (
                0 <= self.stations <= MAX_STATIONS):
            raise ValueError(f"ground stations must be 0..{MAX_STATIONS} (station ports "
                             f"base+1..base+{MAX_STATIONS}), got {self.stations}")
        if isinstance(self.base, bool) or not isinstance(self.base, int) or not (
                MIN_BASE_PORT <= self.base <= MAX_BASE_PORT):
            raise ValueError(f"base port must be {MIN_BASE_PORT}..{MAX_BASE_PORT} (the plan "
                             f"spans base..base+{SPAN} for up to {MAX_FLEET} followers), "
                             f"got {self.base}")

    @property
    def hub(self) -> int:
        return self.base

    def station(self, k: int) -> int:
        """The ground router's port for station k (1..`MAX_STATIONS`)."""
        if not 1 <= k <= MAX_STATIONS:
            raise ValueError(f"station must be 1..{MAX_STATIONS}, got {k}")
        return self.base + k

    @property
    def station_ports(self) -> list[int]:
        return [self.station(k) for k in range(1, self.stations + 1)]

    def autopilot(self, uav: int) -> int:
        _check_uav(uav)
        return self.base + 10 + uav if uav < 10 else self.base + 200 + uav

    def companion(self, uav: int) -> int:
        _check_uav(uav)
        return self.base + 20 + uav if uav < 10 else self.base + 400 + uav

    def ports(self, n: int) -> dict[int, str]:
        """Every port a fleet of `n` followers binds -> what binds it ("hub", "station 1",
        "autopilot 3", "companion 12"), in plan order."""
        check_fleet_size(n)
        out = {self.hub: "hub"}
        out |= {p: f"station {k}" for k, p in enumerate(self.station_ports, 1)}
        out |= {self.autopilot(i): f"autopilot {i}" for i in range(1, n + 1)}
        out |= {self.companion(i): f"companion {i}" for i in range(1, n + 1)}
        return out

    def top(self, n: int) -> int:
        """The highest port of a fleet of `n` followers."""
        return max(self.ports(n))


def _check_uav(uav: int) -> None:
    if not 1 <= uav <= MAX_FLEET:
        raise ValueError(f"UAV id must be 1..{MAX_FLEET}, got {uav}")


def parse_udp(text: str, what: str = "address") -> tuple[str, int]:
    """'udp:HOST:PORT' or 'HOST:PORT' -> (host, port), with an error that says what to write."""
    t = text[4:] if text.startswith("udp:") else text
    host, sep, port = t.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{what} must look like udp:HOST:PORT, got {text!r}")
    return host, int(port)
