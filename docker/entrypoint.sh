#!/bin/sh
# Entry point of the fleettrack image.
#
# Runs the container's command (python -m sim ..., python -m companion ...,
# fleettrack ...). Without SCORE_RUN it simply execs it. With SCORE_RUN set to a
# run directory (the simulator service sets it to its --out), it runs the
# command in the background, passes SIGTERM/SIGINT on to it (so `docker compose
# stop` ends the run cleanly and the tlog is closed), and when the command has
# succeeded it scores the run from its tlog:
#     fleettrack score "$SCORE_RUN" --json "$SCORE_RUN/score.json"
# The exit status is the command's if it failed, otherwise the scorer's.
set -u
PYTHON="${PYTHON:-python}"

if [ "$#" -eq 0 ]; then
    set -- fleettrack --help
fi
if [ -z "${SCORE_RUN:-}" ]; then
    exec "$@"
fi

child=0
forward() {
    if [ "$child" -ne 0 ]; then
        kill -TERM "$child" 2>/dev/null || true
    fi
}
trap forward TERM INT
"$@" &
child=$!
# A trapped signal makes `wait` return early: wait again until the child is gone.
while :; do
    wait "$child"
    status=$?
    kill -0 "$child" 2>/dev/null || break
done
trap - TERM INT

if [ "$status" -ne 0 ]; then
    echo "entrypoint: '$*' exited with status $status; not scoring $SCORE_RUN" >&2
    exit "$status"
fi
exec "$PYTHON" -m fleettrack score "$SCORE_RUN" --json "$SCORE_RUN/score.json"
