"""`fleettrack compose --uavs N`: the docker compose file of a fleet of N followers.

The file has one service per companion (`uav1` .. `uavN`: each runs its own
`--id`, and the simulator addresses companion i as host `uav{i}`), the simulator,
which waits for all of them, and the broker. What every companion shares sits
in the `x-companion` extension field, so a companion's service is only its
command. `docker/compose.yaml` is this command's output for the paper's eight
followers (tests/test_compose.py regenerates it and compares the bytes):

    fleettrack compose --uavs 8 --out docker/compose.yaml

A fleet of another size: write its own file and pass it to compose with `-f`,
with a scenario of the same size (`SCENARIO=...`).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

DEFAULT_UAVS = 8
"""The committed file's fleet: the paper's eight followers."""

_TEMPLATE = r"""# The fleet under docker compose: the ground/target simulator, @N@ companions
# (one per follower UAV) and a mosquitto broker, on one
# network, peers addressed by service name. See docker/README.md.
#
#   docker compose -f docker/compose.yaml up --build --exit-code-from sim
#
# Settings come from the environment (or an .env file beside this one), with
# the native launcher's defaults:
#   SCENARIO=scenarios/paper.toml  SPEED=10  DURATION=120  FLEET=default
#   MQTT_URL=mqtt://mosquitto:1883  BASE_PORT=15000  RUN=latest
#   GCS=udp:host.docker.internal:14550  (the docker host, also on Linux; or none)
#   WAIT_FOLLOWERS=@WAIT@  RUNS=runs (named volume; a path such as ../runs bind-mounts)
#   FLEET_USER=10001:10001  MQTT_HOST_PORT=11883 (the broker on the host's loopback)
#   REALTIME=0 (off; e.g. 10: SCHED_FIFO priority of the fleet's processes) and
#   RTPRIO=0 (their rtprio limit: raise it, e.g. to 99, for REALTIME where the engine
#     may set it and grants containers real-time CPU time)
#   PYTHON_IMAGE=python:3.11-slim (base of the image)  MQTT_IMAGE=eclipse-mosquitto:2
#   RUNS_VOLUME=fleettrack-runs (name of the runs volume)
# The fleet size is the scenario's: this file has services for @N@ companions.
# Written by `fleettrack compose --uavs @N@` (tools/compose.py): change that and
# regenerate, rather than editing this file; tests/test_compose.py checks they agree.

x-fleettrack: &fleettrack
  image: ${IMAGE:-fleettrack:latest}
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      PYTHON_IMAGE: ${PYTHON_IMAGE:-python:3.11-slim}
  init: true
  user: ${FLEET_USER:-10001:10001}
  # the highest SCHED_FIFO priority the fleet user may ask for (REALTIME); 0, the
  # engine's usual limit, works everywhere; raising it needs an engine that may
  # (e.g. RTPRIO=99 REALTIME=10)
  ulimits:
    rtprio: ${RTPRIO:-0}
  networks: [fleet]
  volumes:
    - ${RUNS:-runs}:/runs
  # the fleet user's MQTT password (FLEETTRACK_MQTT_USERNAME/PASSWORD), written at
  # bring-up by `fleettrack compose --mqtt-env docker/mqtt.env`: never in a command
  env_file: ["${MQTT_ENV:-mqtt.env}"]
  restart: "no"

# One companion; each uavN service adds its own command (the id is an argument).
x-companion: &companion
  <<: *fleettrack
  depends_on:
    mosquitto:
      condition: service_started
  # healthy once the companion has bound its UDP port (companion i: base + 20 + i,
  # from 10 on base + 400 + i)
  healthcheck:
    test: [CMD, python, -c, "import sys; b = ${BASE_PORT:-15000}; @BOUND@; @COMPANION_BOUND@"]
    interval: 5s
    timeout: 5s
    retries: 3
    start_period: 30s

services:
  mosquitto:
    image: ${MQTT_IMAGE:-eclipse-mosquitto:2}
    # users fleet and viewer with the env file's passwords and the fleet's ACL, no
    # anonymous client, nothing stored: the ground's view, never the flight path
    command: [sh, /fleettrack/broker-start.sh]
    env_file: ["${MQTT_ENV:-mqtt.env}"]
    environment:
      FLEET: ${FLEET:-default}
    volumes:
      - ./broker-start.sh:/fleettrack/broker-start.sh:ro
    networks: [fleet]
    ports:
      - "127.0.0.1:${MQTT_HOST_PORT:-11883}:1883"
    # healthy once it takes the viewer's subscription (its option file: the password
    # in no argument)
    healthcheck:
      test: [CMD, env, XDG_CONFIG_HOME=/tmp/fleettrack-mqtt, mosquitto_sub, -h, 127.0.0.1,
             -p, "1883", -t, "fleettrack/${FLEET:-default}/sim/status", -E, -W, "3"]
      interval: 5s
      timeout: 5s
      retries: 3
      start_period: 10s

  sim:
    <<: *fleettrack
@SIM_COMMAND@    environment:
      # the entry point scores the run once the simulator has finished
      SCORE_RUN: /runs/${RUN:-latest}
    extra_hosts:
      - host.docker.internal:host-gateway
    depends_on:
      mosquitto: {condition: service_started}
@DEPENDS@    # healthy once the link hub (the base port) is bound
    healthcheck:
      test: [CMD, python, -c, "@HUB_BOUND@"]
      interval: 5s
      timeout: 5s
      retries: 3
      start_period: 60s

@COMPANIONS@
  # Not started by `up`: the image's tools on the same volume, e.g.
  #   docker compose -f docker/compose.yaml run --rm tools fleettrack report /runs/latest
  tools:
    <<: *fleettrack
    profiles: [tools]
    command: [fleettrack, --help]

networks:
  fleet: {}

volumes:
  runs:
    name: ${RUNS_VOLUME:-fleettrack-runs}
"""

_BOUND = ("p = {int(l.split()[1].rsplit(':', 1)[1], 16) "
          "for l in open('/proc/net/udp').readlines()[1:]}")
"""The UDP ports bound in the container (its own network namespace)."""
_COMPANION_BOUND = ("sys.exit(0 if p & (set(range(b + 21, b + 30)) | set(range(b + 410, b + 500)))"
                    " else 1)")
"""Healthy once a companion port of the plan is bound (companions 1..9, then 10..99)."""
_HUB_BOUND = "import sys; b = ${BASE_PORT:-15000}; " + _BOUND + "; sys.exit(0 if b in p else 1)"
"""Healthy once the simulator's link hub (the base port) is bound."""
_SIM_COMMAND = """\
    command: [python, -m, sim, --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --speed, "${SPEED:-10}", --duration, "${DURATION:-120}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --uav-host, "uav{id}",
              --gcs, "${GCS:-udp:host.docker.internal:14550}",
              --wait-followers, "${WAIT_FOLLOWERS:-@WAIT@}",
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",@EXTRA@
              --out, "/runs/${RUN:-latest}"]
"""
_DEPENDS = "      uav{i}: {{condition: service_started}}\n"
_COMPANION_COMMAND = """\
    command: [python, -m, companion, --id, "{i}", --scenario, "${{SCENARIO:-scenarios/paper.toml}}",
              --base-port, "${{BASE_PORT:-15000}}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${{MQTT_URL:-mqtt://mosquitto:1883}}", --fleet, "${{FLEET:-default}}",
              --realtime, "${{REALTIME:-0}}",{extra}
              --stats, "/runs/${{RUN:-latest}}/uav{i}-stats.json"]
"""
_COMPANION = "  uav{i}:\n    <<: *companion\n" + _COMPANION_COMMAND


def render(n: int) -> str:
    """The compose file's text for a fleet of `n` followers (3..99, as a scenario's)."""
    from fleettrack.mavlink.ids import MAX_UAV

    if isinstance(n, bool) or not isinstance(n, int) or not 3 <= n <= MAX_UAV:
        raise ValueError(f"--uavs must be 3..{MAX_UAV} (a scenario's fleet.uavs), got {n!r}")
    uavs = range(1, n + 1)
    from fleettrack.launcher import follower_wait_s

    parts = {
        "@SIM_COMMAND@": _SIM_COMMAND.replace("@EXTRA@", ""),
        "@N@": str(n),
        "@WAIT@": f"{max(30.0, follower_wait_s(n)):g}",  # the companions' start, in parallel
        "@COMPANION_BOUND@": _COMPANION_BOUND,
        "@HUB_BOUND@": _HUB_BOUND,
        "@BOUND@": _BOUND,
        "@DEPENDS@": "".join(_DEPENDS.format(i=i) for i in uavs),
        "@COMPANIONS@": "".join(_COMPANION.format(i=i, extra="") for i in uavs),
    }
    text = _TEMPLATE
    for marker, part in parts.items():
        text = text.replace(marker, part)
    return text


DIRECT_SUBNET = "172.31.250.0/24"
"""The overlay's network: fixed container addresses, the fleet file's."""
DIRECT_FLEET_FILE = "fleet-direct.toml"
"""The overlay's fleet file, beside it; mounted in each container at `_FLEET_IN`."""
_FLEET_IN = "/etc/fleettrack/fleet.toml"
_SIM_HOST_INDEX = 200
"""The simulator (the recorder) on the subnet's .200; companion i on .(10 + i)."""

_DIRECT_TEMPLATE = r"""# Direct neighbour links for docker/compose.yaml (docs/direct-links.md): each
# companion sends its neighbour messages straight to its neighbours' addresses,
# read from the fleet file @FLEET@ (mounted at @FLEET_IN@), and the simulator
# provides sensors, autopilots and the recorder only (its stats: "forwarded": 0).
# Every container has a fixed address on @SUBNET@, the fleet file's, so a
# restarted companion comes back where its neighbours send. Laid over the hub file:
#
#   docker compose -f docker/compose.yaml -f docker/compose.direct.yaml up --exit-code-from sim
#
# The fleet file is the port plan of BASE_PORT=15000. The scenario's CN and link-loss
# faults are the hub's, so they are not applied here: cut a link on the network instead.
# Written by `fleettrack compose --direct --uavs @N@` (tools/compose.py), with the
# fleet file; tests/test_compose.py checks they agree.

services:
  sim:
@SIM_COMMAND@    networks:
      fleet: {ipv4_address: @SIM_ADDR@}
    volumes:
      - ./@FLEET@:@FLEET_IN@:ro

@COMPANIONS@
networks:
  fleet:
    ipam:
      config:
        - subnet: @SUBNET@
          ip_range: @DYNAMIC@
"""

_DIRECT_COMPANION_EXTRA = f"""
              --links, direct, --fleet-file, {_FLEET_IN},"""
_DIRECT_COMPANION_NET = """\
    networks:
      fleet: {{ipv4_address: {addr}}}
    volumes:
      - ./{fleet}:{inside}:ro
"""


def direct_fleet(n: int, subnet: str = DIRECT_SUBNET) -> Any:
    """The overlay's fleet file: companion i at the subnet's .(10 + i) on the port plan's
    companion port, the recorder at the simulator's .200 on the hub port."""
    from fleettrack.fleetfile import FleetFile
    from fleettrack.ports import PortPlan

    net = _direct_subnet(subnet)
    plan = PortPlan()
    return FleetFile({i: (str(net[10 + i]), plan.companion(i)) for i in range(1, n + 1)},
                     (str(net[_SIM_HOST_INDEX]), plan.hub))


def _direct_subnet(subnet: str) -> Any:
    import ipaddress

    try:
        net = ipaddress.IPv4Network(subnet)
    except ValueError as exc:
        raise ValueError(f"--direct-subnet {subnet!r} is not an IPv4 network: {exc}") from None
    if net.num_addresses < 256:
        raise ValueError(f"--direct-subnet {subnet} is smaller than a /24 (the companions "
                         "take .11-.109, the simulator .200)")
    return net


def render_direct(n: int, subnet: str = DIRECT_SUBNET) -> tuple[str, str]:
    """The direct-links overlay's text for `n` followers, and its fleet file's text."""
    from fleettrack.fleetfile import fleet_text

    render(n)  # the same checks of n
    fleet = direct_fleet(n, subnet)
    assert fleet.recorder is not None
    parts = {
        "@SIM_COMMAND@": _SIM_COMMAND.replace("@EXTRA@", _DIRECT_COMPANION_EXTRA).replace(
            "@WAIT@", f"{max(30.0, _wait_s(n)):g}"),
        "@N@": str(n),
        "@FLEET@": DIRECT_FLEET_FILE,
        "@FLEET_IN@": _FLEET_IN,
        "@SUBNET@": str(_direct_subnet(subnet)),
        "@SIM_ADDR@": fleet.recorder[0],
        # the broker's and the tools' addresses (.128-.191): none of the fleet file's
        "@DYNAMIC@": f"{_direct_subnet(subnet)[128]}/26",
        "@COMPANIONS@": "".join(
            f"  uav{i}:\n" + _COMPANION_COMMAND.format(i=i, extra=_DIRECT_COMPANION_EXTRA)
            + _DIRECT_COMPANION_NET.format(addr=fleet.members[i][0], fleet=DIRECT_FLEET_FILE,
                                           inside=_FLEET_IN)
            for i in range(1, n + 1)),
    }
    text = _DIRECT_TEMPLATE
    for marker, part in parts.items():
        text = text.replace(marker, part)
    return text, fleet_text(fleet)


def _wait_s(n: int) -> float:
    from fleettrack.launcher import follower_wait_s

    return follower_wait_s(n)


VIEWER_PASSWORD_ENV = "FLEETTRACK_MQTT_VIEWER_PASSWORD"
"""The env file's viewer password: the broker's (docker/broker-start.sh), and `watch`'s."""


def mqtt_env_text() -> str:
    """An env file with fresh random passwords (256 bits each) for the compose broker's
    two users: the fleet's processes connect as `fleet` (FLEETTRACK_MQTT_USERNAME and
    FLEETTRACK_MQTT_PASSWORD, as every MQTT command reads them), the broker also gets the
    viewer's."""
    from fleettrack.telemetry.broker import FLEET_USER, VIEWER_USER
    from fleettrack.telemetry.credentials import PASSWORD_ENV, USERNAME_ENV, new_credentials

    fleet, viewer = new_credentials(FLEET_USER), new_credentials(VIEWER_USER)
    return ("# MQTT passwords of one compose fleet (fleettrack compose --mqtt-env); keep "
            "it private\n"
            f"{USERNAME_ENV}={fleet.username}\n{PASSWORD_ENV}={fleet.password}\n"
            f"{VIEWER_PASSWORD_ENV}={viewer.password}\n")


def write_mqtt_env(path: Path) -> Path:
    """`path` replaced by a fresh env file, mode 0600 from its creation."""
    import os

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as out:
        out.write(mqtt_env_text())
    os.replace(tmp, path)
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--uavs", type=int, default=DEFAULT_UAVS, metavar="N",
                        help=f"followers: services uav1..uavN (3..99, default {DEFAULT_UAVS}; "
                        "the scenario's fleet.uavs)")
    parser.add_argument("--direct", action="store_true",
                        help="write the direct-links overlay instead (laid over the hub file "
                        f"with a second -f; the committed one is docker/compose.direct.yaml), "
                        f"and its fleet file {DIRECT_FLEET_FILE} beside --out")
    parser.add_argument("--direct-subnet", default=DIRECT_SUBNET, metavar="CIDR",
                        help="--direct: the compose network's subnet, /24 or larger, whose "
                        f"fixed addresses the fleet file names (default {DIRECT_SUBNET})")
    parser.add_argument("--mqtt-env", default=None, metavar="FILE",
                        help="write FILE instead (mode 0600, replacing it): fresh MQTT "
                        "passwords for the compose broker's users fleet and viewer, the env "
                        "file compose gives the fleet and the broker (default name beside "
                        "the compose file: docker/mqtt.env, or MQTT_ENV=FILE); run it at "
                        "each bring-up")
    parser.add_argument("--out", default="-", metavar="FILE",
                        help="where to write it (default '-': standard output); the committed "
                        "file is docker/compose.yaml")


def run(args: argparse.Namespace) -> int:
    import sys

    from . import console

    if args.mqtt_env is not None:
        env = Path(args.mqtt_env)
        if env.is_dir():
            console.error(f"--mqtt-env {env} is a directory; name the file, e.g. "
                          f"{env}/mqtt.env")
            return 2
        try:
            write_mqtt_env(env)
        except OSError as exc:
            console.error(f"--mqtt-env {env}: cannot write: {exc.strerror or exc}")
            return 2
        console.note(f"wrote {env}: MQTT passwords of users fleet and viewer (mode 0600)")
        return 0
    try:
        if args.direct:
            text, fleet = render_direct(args.uavs, args.direct_subnet)
        else:
            text, fleet = render(args.uavs), None
    except ValueError as exc:
        console.error(str(exc))
        return 2
    if args.out == "-":
        if fleet is not None:
            console.error(f"--direct writes two files: name the overlay with --out FILE "
                          f"(its fleet file {DIRECT_FLEET_FILE} goes beside it)")
            return 2
        sys.stdout.write(text)
        return 0
    out = Path(args.out)
    if out.is_dir():
        console.error(f"--out {out} is a directory; name the file, e.g. {out}/compose.yaml")
        return 2
    out.write_text(text)
    if fleet is not None:
        (out.parent / DIRECT_FLEET_FILE).write_text(fleet)
        console.note(f"wrote {out} and {out.parent / DIRECT_FLEET_FILE}: direct links for "
                     f"{args.uavs} companions (docker compose -f {out.parent}/compose.yaml "
                     f"-f {out} up --exit-code-from sim)")
        return 0
    console.note(f"wrote {out}: the simulator, {args.uavs} companions and the broker "
                 f"(docker compose -f {out} up --exit-code-from sim)")
    return 0
