# A mosquitto broker from Debian's package, for machines that cannot pull the
# upstream eclipse-mosquitto image (docker/ci.py builds it there; compose uses
# it through MQTT_IMAGE). The compose file gives the broker its configuration.
#
#   docker build -t fleettrack-ci/mosquitto --build-arg BASE_IMAGE=debian:bookworm-slim - < docker/broker.Dockerfile

ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}
RUN apt-get update \
    && apt-get install -y --no-install-recommends mosquitto mosquitto-clients \
    && rm -rf /var/lib/apt/lists/*
EXPOSE 1883
CMD ["mosquitto", "-c", "/etc/mosquitto/mosquitto.conf"]
