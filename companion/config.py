"""The companion's configuration: one frozen object built at the entry point."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from companion.autopilots import AUTOPILOT_TYPES
from companion.guidance import GUIDANCE_KINDS
from companion.links import LinkUrl, parse_link
from fleettrack.mavlink import ids
from fleettrack.ports import DEFAULT_BASE_PORT, PortPlan
from fleettrack.runtime import add_mqtt_arguments, add_realtime_argument, mqtt_url_of
from fleettrack.telemetry.credentials import MqttCredentials, mqtt_credentials_of


@dataclass(frozen=True)
class CompanionConfig:
    uav: int
    scenario_path: str
    ports: PortPlan = PortPlan()
    bind: str = "127.0.0.1"
    sim_host: str = "127.0.0.1"
    autopilot: LinkUrl | None = None  # default: udpout to the simulator's autopilot port of uav
    target_sysid: int = ids.TARGET_SYSTEM
    signing_key_file: str | None = None
    stats_path: Path | None = None
    mqtt_url: str | None = None
    mqtt_credentials: MqttCredentials | None = None
    mqtt_ca: str | None = None
    """--mqtt-ca: the certificate an mqtts:// broker is checked against (None: the system's)."""
    fleet_name: str = "default"
    mqtt_rate_hz: float = 10.0
    realtime: int = 0  # SCHED_FIFO priority, 0: normal scheduling
    clock: str = "lockstep"  # "lockstep": the autopilot's ticks; "free": own monotonic clock
    autopilot_type: str = "ardupilot"
    altitude_m: float = 20.0
    land_on_exit: bool = True  # land (or hand over to a pilot) before exiting
    land_timeout_s: float = 30.0
    links: str = "hub"  # "hub": through the simulator's link hub; "direct": the fleet file's
    fleet_file: str | None = None  # --fleet-file, read and checked against the scenario
    guidance: str = "setpoints"  # how the slot is flown: companion/guidance.py

    @property
    def free(self) -> bool:
        return self.clock == "free"

    @property
    def lands_on_exit(self) -> bool:
        return self.land_on_exit

    def autopilot_link(self) -> LinkUrl:
        return self.autopilot or LinkUrl("udpout", self.sim_host, self.ports.autopilot(self.uav))

    def hub_address(self) -> tuple[str, int]:
        return self.sim_host, self.ports.hub


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m companion",
        description="One fleettrack follower: filter, neighbour fusion, FDI and formation "
        "guidance over MAVLink 2 / UDP.",
    )
    p.add_argument("--id", type=int, required=True, help="this follower's UAV id (1..N)")
    p.add_argument("--scenario", required=True, metavar="FILE",
                   help="scenario TOML (fleet size, model, fusion and FDI settings, home)")
    p.add_argument("--base-port", type=int, default=DEFAULT_BASE_PORT,
                   help=f"base UDP port of the port plan (default {DEFAULT_BASE_PORT})")
    p.add_argument("--bind", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--sim-host", default="127.0.0.1",
                   help="host of the simulator / link hub (default 127.0.0.1; under compose: sim)")
    p.add_argument("--autopilot", default=None, metavar="URL",
                   help="the link to the autopilot: serial:DEVICE[:BAUD] (baud default "
                   "57600; e.g. serial:/dev/ttyAMA0:921600), tcp:HOST:PORT (a client; SITL: "
                   "tcp:127.0.0.1:5762), tcpin:HOST:PORT (listen for the autopilot's "
                   "connection, as MAVProxy's tcpin), udpin:HOST:PORT (listen, answer the "
                   "sender), "
                   "udpout:HOST:PORT or udp:HOST:PORT (send from this companion's port). "
                   "Default: udpout to the simulator's autopilot port for this UAV")
    p.add_argument("--target-sysid", type=int, default=ids.TARGET_SYSTEM,
                   help=f"system whose GLOBAL_POSITION_INT is also taken as an observation "
                   f"(default {ids.TARGET_SYSTEM})")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key file (32 bytes, or 64 hex characters)")
    p.add_argument("--stats", default=None, metavar="PATH",
                   help="write counters and latency figures as JSON here on exit")
    add_mqtt_arguments(p)
    p.add_argument("--mqtt-rate", type=float, default=10.0, metavar="HZ",
                   help="state publishing rate on MQTT (default 10 Hz)")
    p.add_argument("--clock", choices=("lockstep", "free"), default="lockstep",
                   help="lockstep (default, the simulated fleet): step on the autopilot's "
                   "LOCAL_POSITION_NED ticks; free (a real autopilot, e.g. ArduPilot SITL): "
                   "step on this process's own clock at the scenario's rate, on GPS time "
                   "from the autopilot (SYSTEM_TIME + TIMESYNC), fusing observations at "
                   "their timestamps")
    p.add_argument("--autopilot-type", choices=sorted(AUTOPILOT_TYPES), default="ardupilot",
                   help="the flight stack's mode encoding (default ardupilot: ArduCopter)")
    p.add_argument("--altitude", type=float, default=20.0, metavar="M",
                   help="take-off and flight altitude above home (default 20 m)")
    p.add_argument("--land-on-exit", action=argparse.BooleanOptionalAction, default=True,
                   help="on SIGTERM/SIGINT, land and disarm the vehicle before exiting, or "
                   "leave it to the pilot who has it (default: yes; lockstep: not when the "
                   "simulator has ended its run, its vehicles stop with it)")
    p.add_argument("--land-timeout", type=float, default=30.0, metavar="S",
                   help="longest wait for the landing on exit (default 30 s)")
    p.add_argument("--links", choices=("hub", "direct"), default="hub",
                   help="how neighbour messages travel: hub (default, through the "
                   "simulator's link hub, which emulates the links) or direct (straight to "
                   "each neighbour's address in --fleet-file; docs/direct-links.md)")
    p.add_argument("--fleet-file", default=None, metavar="TOML",
                   help="with --links direct: every member's host and port and the "
                   "recorder's; this companion binds its own entry")
    p.add_argument("--guidance", choices=GUIDANCE_KINDS, default="setpoints",
                   help="how the slot is flown: setpoints (default: SET_POSITION_TARGET "
                   "every step in GUIDED) or follow (the estimate as FOLLOW_TARGET at the "
                   "step rate, the slot as FOLL_OFS_*, in ArduCopter's FOLLOW mode; "
                   "docs/follow-mode.md)")
    add_realtime_argument(p)
    return p


def config_from_args(argv: list[str] | None = None) -> CompanionConfig:
    parser = build_parser()
    a = parser.parse_args(argv)
    if not 1 <= a.id <= ids.MAX_UAV:
        parser.error(f"--id must be 1..{ids.MAX_UAV}, got {a.id}")
    from fleettrack.launch_checks import check_positive, check_sysid

    try:
        check_positive("--mqtt-rate", a.mqtt_rate, allow_none=False)
        check_sysid("--target-sysid", a.target_sysid)
        ports = PortPlan(a.base_port)
        autopilot = parse_link(a.autopilot) if a.autopilot else None
    except ValueError as exc:
        parser.error(str(exc))
    if not 0 < a.altitude <= 1000:
        parser.error(f"--altitude must be in (0, 1000] m, got {a.altitude}")
    if not a.land_timeout >= 0:
        parser.error(f"--land-timeout must be >= 0 s, got {a.land_timeout}")
    if a.guidance == "follow" and a.autopilot_type != "ardupilot":
        parser.error(f"--guidance follow flies ArduCopter's FOLLOW mode; --autopilot-type "
                     f"{a.autopilot_type} is not supported (use --guidance setpoints)")
    if (a.links == "direct") != (a.fleet_file is not None):
        parser.error("--links direct needs --fleet-file TOML" if a.links == "direct"
                     else "--fleet-file is for --links direct")
    mqtt_url = mqtt_url_of(a.mqtt)
    try:  # a password in the URL, a bad credentials file: one line, before anything starts
        credentials = mqtt_credentials_of(mqtt_url, a.mqtt_credentials, ca_file=a.mqtt_ca)
    except ValueError as exc:
        parser.error(str(exc))
    return CompanionConfig(
        uav=a.id, scenario_path=a.scenario, ports=ports, bind=a.bind, sim_host=a.sim_host,
        autopilot=autopilot, target_sysid=a.target_sysid, signing_key_file=a.signing_key,
        stats_path=Path(a.stats) if a.stats else None, mqtt_url=mqtt_url,
        mqtt_credentials=credentials, mqtt_ca=a.mqtt_ca, fleet_name=a.fleet,
        mqtt_rate_hz=a.mqtt_rate, realtime=a.realtime, clock=a.clock,
        autopilot_type=a.autopilot_type, altitude_m=a.altitude, land_on_exit=a.land_on_exit,
        land_timeout_s=a.land_timeout, links=a.links, fleet_file=a.fleet_file,
        guidance=a.guidance,
    )
