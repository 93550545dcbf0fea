# Direct neighbour links for docker/compose.yaml (docs/direct-links.md): each
# companion sends its neighbour messages straight to its neighbours' addresses,
# read from the fleet file fleet-direct.toml (mounted at /etc/fleettrack/fleet.toml), and the simulator
# provides sensors, autopilots and the recorder only (its stats: "forwarded": 0).
# Every container has a fixed address on 172.31.250.0/24, the fleet file's, so a
# restarted companion comes back where its neighbours send. Laid over the hub file:
#
#   docker compose -f docker/compose.yaml -f docker/compose.direct.yaml up --exit-code-from sim
#
# The fleet file is the port plan of BASE_PORT=15000. The scenario's CN and link-loss
# faults are the hub's, so they are not applied here: cut a link on the network instead.
# Written by `fleettrack compose --direct --uavs 8` (tools/compose.py), with the
# fleet file; tests/test_compose.py checks they agree.

services:
  sim:
    command: [python, -m, sim, --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --speed, "${SPEED:-10}", --duration, "${DURATION:-120}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --uav-host, "uav{id}",
              --gcs, "${GCS:-udp:host.docker.internal:14550}",
              --wait-followers, "${WAIT_FOLLOWERS:-30}",
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --links, direct, --fleet-file, /etc/fleettrack/fleet.toml,
              --out, "/runs/${RUN:-latest}"]
    networks:
      fleet: {ipv4_address: 172.31.250.200}
    volumes:
      - ./fleet-direct.toml:/etc/fleettrack/fleet.toml:ro

  uav1:
    command: [python, -m, companion, --id, "1", --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --links, direct, --fleet-file, /etc/fleettrack/fleet.toml,
              --stats, "/runs/${RUN:-latest}/uav1-stats.json"]
    networks:
      fleet: {ipv4_address: 172.31.250.11}
    volumes:
      - ./fleet-direct.toml:/etc/fleettrack/fleet.toml:ro
  uav2:
    command: [python, -m, companion, --id, "2", --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --links, direct, --fleet-file, /etc/fleettrack/fleet.toml,
              --stats, "/runs/${RUN:-latest}/uav2-stats.json"]
    networks:
      fleet: {ipv4_address: 172.31.250.12}
    volumes:
      - ./fleet-direct.toml:/etc/fleettrack/fleet.toml:ro
  uav3:
    command: [python, -m, companion, --id, "3", --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --links, direct, --fleet-file, /etc/fleettrack/fleet.toml,
              --stats, "/runs/${RUN:-latest}/uav3-stats.json"]
    networks:
      fleet: {ipv4_address: 172.31.250.13}
    volumes:
      - ./fleet-direct.toml:/etc/fleettrack/fleet.toml:ro
  uav4:
    command: [python, -m, companion, --id, "4", --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --links, direct, --fleet-file, /etc/fleettrack/fleet.toml,
              --stats, "/runs/${RUN:-latest}/uav4-stats.json"]
    networks:
      fleet: {ipv4_address: 172.31.250.14}
    volumes:
      - ./fleet-direct.toml:/etc/fleettrack/fleet.toml:ro
  uav5:
    command: [python, -m, companion, --id, "5", --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --links, direct, --fleet-file, /etc/fleettrack/fleet.toml,
              --stats, "/runs/${RUN:-latest}/uav5-stats.json"]
    networks:
      fleet: {ipv4_address: 172.31.250.15}
    volumes:
      - ./fleet-direct.toml:/etc/fleettrack/fleet.toml:ro
  uav6:
    command: [python, -m, companion, --id, "6", --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --links, direct, --fleet-file, /etc/fleettrack/fleet.toml,
              --stats, "/runs/${RUN:-latest}/uav6-stats.json"]
    networks:
      fleet: {ipv4_address: 172.31.250.16}
    volumes:
      - ./fleet-direct.toml:/etc/fleettrack/fleet.toml:ro
  uav7:
    command: [python, -m, companion, --id, "7", --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --links, direct, --fleet-file, /etc/fleettrack/fleet.toml,
              --stats, "/runs/${RUN:-latest}/uav7-stats.json"]
    networks:
      fleet: {ipv4_address: 172.31.250.17}
    volumes:
      - ./fleet-direct.toml:/etc/fleettrack/fleet.toml:ro
  uav8:
    command: [python, -m, companion, --id, "8", --scenario, "${SCENARIO:-scenarios/paper.toml}",
              --base-port, "${BASE_PORT:-15000}", --bind, 0.0.0.0, --sim-host, sim,
              --mqtt, "${MQTT_URL:-mqtt://mosquitto:1883}", --fleet, "${FLEET:-default}",
              --realtime, "${REALTIME:-0}",
              --links, direct, --fleet-file, /etc/fleettrack/fleet.toml,
              --stats, "/runs/${RUN:-latest}/uav8-stats.json"]
    networks:
      fleet: {ipv4_address: 172.31.250.18}
    volumes:
      - ./fleet-direct.toml:/etc/fleettrack/fleet.toml:ro

networks:
  fleet:
    ipam:
      config:
        - subnet: 172.31.250.0/24
          ip_range: 172.31.250.128/26
