#!/bin/sh
# A throwaway PostgreSQL server for the tests (docs/development.md, "PostgreSQL"): Debian's
# packages (installed with apt-get when missing), a cluster in a fresh temporary directory,
# listening on 127.0.0.1 only at a free port, trust authentication (nothing but this machine's
# loopback reaches it), stopped and deleted by `stop`.
#
#   eval "$(sh .ci/postgres.sh start)"   # exports TAHSC_TEST_PG_URL and TAHSC_TEST_PG_DIR
#   ...                                  # tests/test_subjects_postgres.py, tests/test_postgres_*.py
#   sh .ci/postgres.sh stop "$TAHSC_TEST_PG_DIR"
#
# PostgreSQL refuses to run as root: as root the cluster belongs to the `postgres` user (which
# Debian's package creates). Messages go to stderr; stdout carries only the export lines.
set -eu
say() { echo "postgres.sh: $*" >&2; }

bindir() {
    for d in /usr/lib/postgresql/*/bin; do
        [ -x "$d/initdb" ] && { echo "$d"; return 0; }
    done
    return 1
}

as_owner() {  # run "$@" as the cluster's owner
    if [ "$(id -u)" -eq 0 ]; then
        su postgres -s /bin/sh -c "$(printf '%s ' "$@")"
    else
        "$@"
    fi
}

start() {
    if ! BIN=$(bindir); then
        if ! command -v apt-get >/dev/null 2>&1; then
            say "PostgreSQL's server (initdb) is missing and apt-get is not available: install" \
                "the postgresql package by hand; the PostgreSQL tests skip without it"
            exit 1
        fi
        SUDO=""
        if [ "$(id -u)" -ne 0 ]; then
            if command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
                say "need root (or sudo) to apt-get install postgresql"; exit 1
            fi
        fi
        export DEBIAN_FRONTEND=noninteractive
        $SUDO apt-get update -q >&2
        $SUDO apt-get install -y -q postgresql >&2
        BIN=$(bindir)
    fi
    DIR=$(mktemp -d /tmp/tahsc-pg.XXXXXX)
    if [ "$(id -u)" -eq 0 ]; then
        id postgres >/dev/null 2>&1 || { say "no postgres user to own the cluster"; exit 1; }
        chown postgres "$DIR"
    fi
    chmod 700 "$DIR"
    PORT=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
    as_owner "$BIN/initdb" -D "$DIR/data" -U postgres --auth=trust --data-checksums \
        --encoding=UTF8 --locale=C.UTF-8 >/dev/null
    as_owner "$BIN/pg_ctl" -D "$DIR/data" -l "$DIR/server.log" -w -t 60 \
        -o "'-c listen_addresses=127.0.0.1 -c port=$PORT -c unix_socket_directories=$DIR -c fsync=off'" \
        start >/dev/null
    say "PostgreSQL $("$BIN/postgres" --version | awk '{print $3}') on 127.0.0.1:$PORT ($DIR)"
    echo "export TAHSC_TEST_PG_URL='postgresql+psycopg://postgres@127.0.0.1:$PORT/postgres'"
    echo "export TAHSC_TEST_PG_DIR='$DIR'"
}

stop() {
    DIR=${1:-}
    case "$DIR" in /tmp/tahsc-pg.*) ;; *) say "stop: not a cluster of this script: '$DIR'"; exit 1 ;; esac
    BIN=$(bindir)
    [ -d "$DIR/data" ] && as_owner "$BIN/pg_ctl" -D "$DIR/data" -m immediate -w stop >/dev/null 2>&1 || true
    rm -rf "$DIR"
}

case "${1:-}" in
    start) start ;;
    stop) stop "${2:-}" ;;
    *) say "usage: postgres.sh start | stop DIR"; exit 2 ;;
esac
