#!/bin/sh
# The compose fleet's MQTT broker: mosquitto with the users and ACL of the embedded
# broker (docs/security.md), from the passwords of the env file compose hands it
# (`fleettrack compose --mqtt-env docker/mqtt.env` writes one at bring-up):
#   fleet   (the fleet's processes, `fleettrack inject`): publish and subscribe
#           under fleettrack/$FLEET/, so only they send commands and statuses;
#   viewer  (`fleettrack watch`, the healthcheck): subscribe there, publish nothing;
#   anyone else, and a wrong password, is refused at CONNECT.
# The passwords go to files only (printf is the shell's own: no process argument
# holds them); mosquitto gets them hashed (mosquitto_passwd -U). The mosquitto_sub
# and mosquitto_pub option files in $DIR let `docker exec -e XDG_CONFIG_HOME=$DIR`
# clients connect as viewer. FLEETTRACK_MQTT_DIR, MQTT_LISTEN_PORT and MQTT_LISTEN_HOST
# move the files and the listener (tests/test_mqtt_auth.py runs it natively on loopback).
set -eu
: "${FLEETTRACK_MQTT_PASSWORD:?no MQTT password: write the env file with fleettrack compose --mqtt-env docker/mqtt.env}"
: "${FLEETTRACK_MQTT_VIEWER_PASSWORD:?no viewer password: write the env file with fleettrack compose --mqtt-env docker/mqtt.env}"
fleet="${FLEET:-default}"
DIR="${FLEETTRACK_MQTT_DIR:-/tmp/fleettrack-mqtt}"
PORT="${MQTT_LISTEN_PORT:-1883}"
LISTEN="$PORT${MQTT_LISTEN_HOST:+ $MQTT_LISTEN_HOST}"  # all of the container's addresses
umask 077
mkdir -p "$DIR"
printf 'fleet:%s\nviewer:%s\n' "$FLEETTRACK_MQTT_PASSWORD" "$FLEETTRACK_MQTT_VIEWER_PASSWORD" \
    > "$DIR/passwd"
mosquitto_passwd -U "$DIR/passwd"
printf 'user fleet\ntopic readwrite fleettrack/%s/#\nuser viewer\ntopic read fleettrack/%s/#\n' \
    "$fleet" "$fleet" > "$DIR/acl"
for tool in mosquitto_sub mosquitto_pub; do
    printf -- '-u viewer\n-P %s\n' "$FLEETTRACK_MQTT_VIEWER_PASSWORD" > "$DIR/$tool"
done
printf 'listener %s\nallow_anonymous false\npersistence false\npassword_file %s\nacl_file %s\n' \
    "$LISTEN" "$DIR/passwd" "$DIR/acl" > "$DIR/mosquitto.conf"
# mosquitto reads its files as the user it drops to
chown mosquitto "$DIR" "$DIR/passwd" "$DIR/acl" "$DIR/mosquitto.conf" 2>/dev/null || true
unset FLEETTRACK_MQTT_PASSWORD FLEETTRACK_MQTT_VIEWER_PASSWORD FLEETTRACK_MQTT_USERNAME
exec mosquitto -c "$DIR/mosquitto.conf"
