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
    # anonymous clients on 1883, nothing stored: the ground's view, never the flight path
    command: [sh, -c, "@MOSQUITTO_CONF@"]
    networks: [fleet]
    ports:
      - "127.0.0.1:${MQTT_HOST_PORT:-11883}:1883"
    healthcheck:
      test: [CMD, mosquitto_sub, -h, 127.0.0.1, -p, "1883", -t, "$$SYS/broker/uptime",
             -C, "1", -W, "3"]
      interval: 5s
      timeout: 5s
      retries: 3
      start_period: 10s

  sim:
    <<: *fleettrack
    command: [python, -m, sim, --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --speed, "${SPEED:-10}", --duration, "${DURATION:-120}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --uav-host, "uav{id}",
              --gcs, "${GCS:-udp:host.docker.internal:14550}",
              --wait-followers, "${WAIT_FOLLOWERS:-@WAIT@}",
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --out, "/runs/${RUN:-latest}"]
    environment:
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
_MOSQUITTO_CONF = (r"printf 'listener 1883\\nallow_anonymous true\\npersistence false\\n' "
                   "> /tmp/fleettrack-mosquitto.conf "
                   "&& exec mosquitto -c /tmp/fleettrack-mosquitto.conf")
_DEPENDS = "      uav{i}: {{condition: service_started}}\n"
_COMPANION = """\
  uav{i}:
    <<: *companion
    command: [python, -m, companion, --id, "{i}", --scenario, "${{SCENARIO:-scenarios/paper.toml}}",
              --base-port, "${{BASE_PORT:-15000}}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${{MQTT_URL:-mqtt://mosquitto:1883}}", --fleet, "${{FLEET:-default}}",
              --realtime, "${{REALTIME:-0}}",
              --stats, "/runs/${{RUN:-latest}}/uav{i}-stats.json"]
"""


def render(n: int) -> str:
    """The compose file's text for a fleet of `n` followers (3..99, as a scenario's)."""
    from fleettrack.mavlink.ids import MAX_UAV

    if isinstance(n, bool) or not isinstance(n, int) or not 3 <= n <= MAX_UAV:
        raise ValueError(f"--uavs must be 3..{MAX_UAV} (a scenario's fleet.uavs), got {n!r}")
    uavs = range(1, n + 1)
    from fleettrack.launcher import follower_wait_s

    parts = {
        "@N@": str(n),
        "@WAIT@": f"{max(30.0, follower_wait_s(n)):g}",  # the companions' start, in parallel
        "@COMPANION_BOUND@": _COMPANION_BOUND,
        "@HUB_BOUND@": _HUB_BOUND,
        "@BOUND@": _BOUND,
        "@MOSQUITTO_CONF@": _MOSQUITTO_CONF,
        "@DEPENDS@": "".join(_DEPENDS.format(i=i) for i in uavs),
        "@COMPANIONS@": "".join(_COMPANION.format(i=i) for i in uavs),
    }
    text = _TEMPLATE
    for marker, part in parts.items():
        text = text.replace(marker, part)
    return text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--uavs", type=int, default=DEFAULT_UAVS, metavar="N",
                        help=f"followers: services uav1..uavN (3..99, default {DEFAULT_UAVS}; "
                        "the scenario's fleet.uavs)")
    parser.add_argument("--out", default="-", metavar="FILE",
                        help="where to write it (default '-': standard output); the committed "
                        "file is docker/compose.yaml")


def run(args: argparse.Namespace) -> int:
    import sys

    from . import console

    try:
        text = render(args.uavs)
    except ValueError as exc:
        console.error(str(exc))
        return 2
    if args.out == "-":
        sys.stdout.write(text)
        return 0
    out = Path(args.out)
    if out.is_dir():
        console.error(f"--out {out} is a directory; name the file, e.g. {out}/compose.yaml")
        return 2
    out.write_text(text)
    console.note(f"wrote {out}: the simulator, {args.uavs} companions and the broker "
                 f"(docker compose -f {out} up --exit-code-from sim)")
    return 0
