#!/bin/sh
# The one way Basil is migrated and started: the Docker image's entrypoint, and what CI and
# the tests run directly.
#
#   entrypoint.sh migrate   wait for the database, apply the Alembic migrations, exit
#   entrypoint.sh api       migrate, then exec `basil serve` (HTTP on BASIL_HOST:BASIL_PORT)
#   entrypoint.sh worker    migrate, then exec `basil worker` (jobs; procrastinate on PostgreSQL)
#   entrypoint.sh basil ... any other basil command, e.g. `basil keys create --name robot`
#
# Settings come from BASIL_* variables (DESIGN.md); BASIL_DB_WAIT_S bounds the wait for a
# database that is still starting (default 60 s). Migrating from several containers at once
# is safe: the migration holds a database lock. `exec` hands the process over, so SIGTERM
# from `docker stop` reaches uvicorn or the worker directly and they shut down gracefully.
set -eu

BASIL="${BASIL_BIN:-basil}"
WAIT_S="${BASIL_DB_WAIT_S:-60}"

migrate() {
    waited=0
    until "$BASIL" db upgrade >/dev/null; do
        if [ "$waited" -ge "$WAIT_S" ]; then
            echo "entrypoint: the database did not accept the migration within ${WAIT_S} s" >&2
            exit 1
        fi
        echo "entrypoint: database not ready; retrying in 2 s" >&2
        sleep 2
        waited=$((waited + 2))
    done
    echo "entrypoint: database migrated"
}

command="${1:-api}"
[ "$#" -gt 0 ] && shift
case "$command" in
    migrate) migrate ;;
    api) migrate; exec "$BASIL" serve --host "${BASIL_HOST:-0.0.0.0}" "$@" ;;
    worker) migrate; exec "$BASIL" worker "$@" ;;
    basil) exec "$BASIL" "$@" ;;
    *)
        echo "usage: entrypoint.sh api|worker|migrate|basil ARGS..." >&2
        exit 2
        ;;
esac
