"""The simulator's configuration: one frozen object built at the entry point."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from fleettrack.ports import DEFAULT_BASE_PORT, PortPlan, parse_udp
from fleettrack.runtime import add_mqtt_arguments, add_realtime_argument, mqtt_url_of
from fleettrack.telemetry.credentials import MqttCredentials, mqtt_credentials_of


@dataclass(frozen=True)
class SimConfig:
    scenario_path: str
    speed: float = 1.0
    duration_s: float | None = None
    seed: int | None = None
    run: int = 0
    ports: PortPlan = PortPlan()
    bind: str = "127.0.0.1"
    uav_host: str = "127.0.0.1"  # may contain {id}, e.g. "uav{id}" under docker compose
    gcs: tuple[str, int] | None = ("127.0.0.1", 14550)
    gcs_rate_hz: float = 4.0
    out_dir: Path = Path("runs/latest")
    wait_followers_s: float = 10.0
    signing_key_file: str | None = None
    mqtt_url: str | None = None
    mqtt_credentials: MqttCredentials | None = None
    mqtt_ca: str | None = None
    """--mqtt-ca: the certificate an mqtts:// broker is checked against (None: the system's)."""
    fleet_name: str = "default"
    target_from: str | None = None
    target_sysid: int | None = None
    lockstep: bool = True
    lockstep_timeout_s: float = 0.5
    realtime: int = 0  # SCHED_FIFO priority, 0: normal scheduling
    plain: bool = False  # SITL-like autopilots that know nothing of the lockstep
    ground_port: int = 0  # the ground link's own port (0: any free one)
    links: str = "hub"  # "hub": the hub forwards neighbour messages; "direct": it records
    fleet_file: str | None = None  # direct links: the companions' addresses, if not the plan's
    peer_timeout_s: float = 30.0  # a station silent this long (wall s) gets no more streams
    clock_faults: tuple[tuple[float, float], ...] = ()
    """--clock-faults: each autopilot's boot clock (offset s, drift ppm), follower 1 first."""
    # the target capture's fix gaps (s on the run clock): set from the capture, not an option
    truth_gaps_s: tuple[tuple[float, float], ...] = ()

    def uav_address(self, uav: int) -> str:
        return self.uav_host.format(id=uav)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sim",
        description="Ground/target simulator of a fleettrack fleet: target truth, sensors, "
        "link emulator, simulated autopilots, ground-station output and tlog recorder.",
    )
    p.add_argument("--scenario", required=True, metavar="FILE", help="scenario TOML file")
    p.add_argument("--speed", type=float, default=1.0, help="simulation speed factor (default 1)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated seconds to run (default: the scenario's)")
    p.add_argument("--seed", type=int, default=None, help="seed (default: the scenario's)")
    p.add_argument("--run", type=int, default=0, help="Monte Carlo run index to fly (default 0)")
    p.add_argument("--base-port", type=int, default=DEFAULT_BASE_PORT,
                   help=f"base UDP port of the port plan (default {DEFAULT_BASE_PORT})")
    p.add_argument("--bind", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--uav-host", default="127.0.0.1",
                   help="host of the companions; '{id}' is replaced by the UAV id "
                   "(default 127.0.0.1; under compose: uav{id})")
    p.add_argument("--gcs", default="udp:127.0.0.1:14550",
                   help="ground-station output, udp:HOST:PORT or 'none' "
                   "(default udp:127.0.0.1:14550)")
    p.add_argument("--out", default="runs/latest", metavar="DIR",
                   help="where the tlog and stats go (default runs/latest)")
    p.add_argument("--wait-followers", type=float, default=10.0, metavar="S",
                   help="wall seconds to wait for every companion's heartbeat before starting "
                   "without the late ones (default 10)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key file (32 bytes, or 64 hex characters)")
    add_mqtt_arguments(p, "telemetry/commands")
    p.add_argument("--target-from", default=None, metavar="TLOG",
                   help="fly a real capture's position stream as the target")
    p.add_argument("--target-sysid", type=int, default=None,
                   help="system id of the position stream in --target-from")
    p.add_argument("--no-lockstep", action="store_true",
                   help="free-running clock: do not wait for every follower's estimate "
                   "before the next step (default: lockstep, as SITL does)")
    p.add_argument("--lockstep-timeout", type=float, default=0.5, metavar="S",
                   help="wall seconds a step waits for a silent follower (default 0.5)")
    p.add_argument("--plain", action="store_true",
                   help="plain autopilots, as ArduCopter SITL: each starts on the ground, "
                   "disarmed in STABILIZE, streams to whoever talks to it at the rates asked "
                   "(SET_MESSAGE_INTERVAL) and knows nothing of the lockstep; the world keeps "
                   "wall time (implies --no-lockstep). For free-running companions")
    p.add_argument("--ground-port", type=int, default=0, metavar="PORT",
                   help="UDP port the ground link sends from and takes commands on "
                   "(default: any free port; ground stations may also just reply to it)")
    p.add_argument("--peer-timeout", type=float, default=30.0, metavar="S",
                   help="wall seconds after which a ground station or autopilot-port peer "
                   "that has sent nothing gets no more streams, until it talks again "
                   "(default 30; stations send HEARTBEAT at 1 Hz; --gcs never expires)")
    p.add_argument("--clock-faults", default=None, metavar="SPEC",
                   help="give each plain autopilot's boot clock an offset and a drift (its "
                   "GPS time stays right): 'seed=N' draws offsets within +-200 ms and "
                   "drifts within +-100 ppm; or one OFFSET_MS/DRIFT_PPM per UAV, "
                   "comma-separated, e.g. '200/100,-200/-100,...' (needs --plain)")
    p.add_argument("--links", choices=("hub", "direct"), default="hub",
                   help="hub (default): neighbour messages pass the hub port, which emulates "
                   "the links (loss, latency, CN faults) and forwards them; direct: the "
                   "companions send them to each other (python -m companion --links direct), "
                   "the hub port records their final estimates and forwards nothing")
    p.add_argument("--fleet-file", default=None, metavar="TOML",
                   help="with --links direct: the companions' addresses (the fleet file they "
                   "fly with), instead of --uav-host on the port plan; its [recorder] must be "
                   "this simulator's hub port")
    add_realtime_argument(p)
    return p


CLOCK_OFFSET_MAX_MS, CLOCK_DRIFT_MAX_PPM = 200.0, 100.0
"""--clock-faults seed=N: offsets and drifts drawn uniformly within these."""


def parse_clock_faults(spec: str, n: int) -> tuple[tuple[float, float], ...]:
    """--clock-faults: (offset s, drift ppm) for each of the n autopilots; ValueError says
    what to fix."""
    import random

    spec = spec.strip()
    if spec.startswith("seed="):
        try:
            rng = random.Random(int(spec[5:]))
        except ValueError:
            raise ValueError(f"--clock-faults seed=N needs an integer N, got {spec!r}") from None
        return tuple((rng.uniform(-CLOCK_OFFSET_MAX_MS, CLOCK_OFFSET_MAX_MS) / 1e3,
                      rng.uniform(-CLOCK_DRIFT_MAX_PPM, CLOCK_DRIFT_MAX_PPM)) for _ in range(n))
    items = [x.strip() for x in spec.split(",")]
    if len(items) != n:
        raise ValueError(f"--clock-faults needs one OFFSET_MS/DRIFT_PPM per UAV ({n}), "
                         f"got {len(items)}")
    out = []
    for item in items:
        offset, sep, drift = item.partition("/")
        try:
            value = (float(offset) / 1e3, float(drift))
        except ValueError:
            value = None
        if not sep or value is None or abs(value[0]) > 10.0 or abs(value[1]) > 1000.0:
            raise ValueError(f"--clock-faults: {item!r} is not OFFSET_MS/DRIFT_PPM with "
                             "|offset| <= 10000 ms and |drift| <= 1000 ppm")
        out.append(value)
    return tuple(out)


def config_from_args(argv: list[str] | None = None) -> SimConfig:
    parser = build_parser()
    a = parser.parse_args(argv)
    from fleettrack.launch_checks import check_positive, check_sysid

    try:
        check_positive("--speed", a.speed, allow_none=False)
        check_positive("--duration", a.duration)
        check_positive("--wait-followers", a.wait_followers, allow_none=False, allow_zero=True)
        check_positive("--lockstep-timeout", a.lockstep_timeout, allow_none=False)
        check_positive("--peer-timeout", a.peer_timeout, allow_none=False)
        check_sysid("--target-sysid", a.target_sysid)
        if a.run < 0:
            raise ValueError(f"--run must be >= 0, got {a.run}")
        ports = PortPlan(a.base_port)
        gcs = None if a.gcs.lower() == "none" else parse_udp(a.gcs, "--gcs")
    except ValueError as exc:
        parser.error(str(exc))
    if a.fleet_file is not None and a.links != "direct":
        parser.error("--fleet-file is for --links direct")
    if not 0 <= a.ground_port <= 65535:
        parser.error(f"--ground-port must be 0..65535, got {a.ground_port}")
    clock_faults: tuple[tuple[float, float], ...] = ()
    if a.clock_faults is not None:
        if not a.plain:
            parser.error("--clock-faults needs --plain (a lockstep companion steps on its "
                         "autopilot's boot clock)")
        from fleettrack.scenario import load_scenario

        try:
            n = load_scenario(a.scenario).n_uavs
            clock_faults = parse_clock_faults(a.clock_faults, n)
        except (OSError, ValueError) as exc:
            parser.error(str(exc))
    mqtt_url = mqtt_url_of(a.mqtt)
    try:  # a password in the URL, a bad credentials file: one line, before anything starts
        credentials = mqtt_credentials_of(mqtt_url, a.mqtt_credentials, ca_file=a.mqtt_ca)
    except ValueError as exc:
        parser.error(str(exc))
    return SimConfig(
        scenario_path=a.scenario, speed=a.speed, duration_s=a.duration, seed=a.seed, run=a.run,
        ports=ports, bind=a.bind, uav_host=a.uav_host, gcs=gcs, out_dir=Path(a.out),
        wait_followers_s=a.wait_followers, signing_key_file=a.signing_key, mqtt_url=mqtt_url,
        mqtt_credentials=credentials, mqtt_ca=a.mqtt_ca,
        fleet_name=a.fleet, target_from=a.target_from, target_sysid=a.target_sysid,
        lockstep=not (a.no_lockstep or a.plain), lockstep_timeout_s=a.lockstep_timeout,
        realtime=a.realtime, plain=a.plain, ground_port=a.ground_port,
        peer_timeout_s=a.peer_timeout, links=a.links, fleet_file=a.fleet_file,
        clock_faults=clock_faults,
    )
