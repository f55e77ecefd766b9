#!/usr/bin/env bash
# A throwaway PostgreSQL server on 127.0.0.1 for the PostgreSQL tests (tests/experiments/postgres.rs).
#
#   eval "$(bash tools/test-postgres.sh start /tmp/torqued-pg)"   # exports TORQUED_TEST_POSTGRES_URL
#   cargo test --test experiments -- --ignored postgres::
#   bash tools/test-postgres.sh stop /tmp/torqued-pg
#
# PostgreSQL refuses to run as root: as root, the server runs as the `postgres` user.
set -euo pipefail
cmd="${1:?start|stop}"
dir="${2:?a directory for the cluster}"
bindir="$(dirname "$(command -v initdb 2>/dev/null || ls -d /usr/lib/postgresql/*/bin/initdb | sort -V | tail -1)")"
as_pg() {
  if [ "$(id -u)" -eq 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi
}
case "$cmd" in
  start)
    mkdir -p "$dir"
    if [ "$(id -u)" -eq 0 ]; then chown postgres "$dir"; fi
    as_pg "$bindir/initdb" -D "$dir/data" -A trust -U postgres >"$dir/initdb.log" 2>&1 \
      || { cat "$dir/initdb.log" >&2; exit 1; }
    port="$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
    as_pg "$bindir/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w \
      -o "-k $dir -p $port -h 127.0.0.1 -c fsync=on" start >/dev/null \
      || { cat "$dir/server.log" >&2; exit 1; }
    as_pg "$bindir/psql" -h 127.0.0.1 -p "$port" -U postgres -qc "CREATE DATABASE torqued_test" postgres >/dev/null 2>&1 \
      || as_pg psql -h 127.0.0.1 -p "$port" -U postgres -qc "CREATE DATABASE torqued_test" postgres >/dev/null
    echo "export TORQUED_TEST_POSTGRES_URL=postgres://postgres@127.0.0.1:$port/torqued_test"
    ;;
  stop)
    as_pg "$bindir/pg_ctl" -D "$dir/data" -m fast -w stop >/dev/null
    ;;
  *)
    echo "usage: $0 start|stop DIR" >&2
    exit 2
    ;;
esac
