# The fleet under docker compose: the ground/target simulator, 8 companions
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
#   WAIT_FOLLOWERS=30  RUNS=runs (named volume; a path such as ../runs bind-mounts)
#   FLEET_USER=10001:10001  MQTT_HOST_PORT=11883 (the broker on the host's loopback)
#   REALTIME=0 (off; e.g. 10: SCHED_FIFO priority of the fleet's processes) and
#   RTPRIO=0 (their rtprio limit: raise it, e.g. to 99, for REALTIME where the engine
#     may set it and grants containers real-time CPU time)
#   PYTHON_IMAGE=python:3.11-slim (base of the image)  MQTT_IMAGE=eclipse-mosquitto:2
#   RUNS_VOLUME=fleettrack-runs (name of the runs volume)
# The fleet size is the scenario's: this file has services for 8 companions.
# Written by `fleettrack compose --uavs 8` (tools/compose.py): change that and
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
    test: [CMD, python, -c, "import sys; b = ${BASE_PORT:-15000}; p = {int(l.split()[1].rsplit(':', 1)[1], 16) for l in open('/proc/net/udp').readlines()[1:]}; sys.exit(0 if p & (set(range(b + 21, b + 30)) | set(range(b + 410, b + 500))) else 1)"]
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
    command: [python, -m, sim, --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --speed, "${SPEED:-10}", --duration, "${DURATION:-120}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --uav-host, "uav{id}",
              --gcs, "${GCS:-udp:host.docker.internal:14550}",
              --wait-followers, "${WAIT_FOLLOWERS:-30}",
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
      uav1: {condition: service_started}
      uav2: {condition: service_started}
      uav3: {condition: service_started}
      uav4: {condition: service_started}
      uav5: {condition: service_started}
      uav6: {condition: service_started}
      uav7: {condition: service_started}
      uav8: {condition: service_started}
    # healthy once the link hub (the base port) is bound
    healthcheck:
      test: [CMD, python, -c, "import sys; b = ${BASE_PORT:-15000}; p = {int(l.split()[1].rsplit(':', 1)[1], 16) for l in open('/proc/net/udp').readlines()[1:]}; sys.exit(0 if b in p else 1)"]
      interval: 5s
      timeout: 5s
      retries: 3
      start_period: 60s

  uav1:
    <<: *companion
    command: [python, -m, companion, --id, "1", --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --stats, "/runs/${RUN:-latest}/uav1-stats.json"]
  uav2:
    <<: *companion
    command: [python, -m, companion, --id, "2", --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --stats, "/runs/${RUN:-latest}/uav2-stats.json"]
  uav3:
    <<: *companion
    command: [python, -m, companion, --id, "3", --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --stats, "/runs/${RUN:-latest}/uav3-stats.json"]
  uav4:
    <<: *companion
    command: [python, -m, companion, --id, "4", --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --stats, "/runs/${RUN:-latest}/uav4-stats.json"]
  uav5:
    <<: *companion
    command: [python, -m, companion, --id, "5", --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --stats, "/runs/${RUN:-latest}/uav5-stats.json"]
  uav6:
    <<: *companion
    command: [python, -m, companion, --id, "6", --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --stats, "/runs/${RUN:-latest}/uav6-stats.json"]
  uav7:
    <<: *companion
    command: [python, -m, companion, --id, "7", --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --stats, "/runs/${RUN:-latest}/uav7-stats.json"]
  uav8:
    <<: *companion
    command: [python, -m, companion, --id, "8", --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --stats, "/runs/${RUN:-latest}/uav8-stats.json"]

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
