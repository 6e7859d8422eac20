#!/usr/bin/env bash
# Run a command with a throw-away Redis server (temp dir, free loopback port, no persistence), installing
# Debian's redis-server when it is missing. Exports CROWDSET_TEST_REDIS_URL for the command; stops the
# server and removes its directory afterwards.
set -euo pipefail
"$(dirname "$0")/ensure-packages.sh" redis-server:redis-server
dir=$(mktemp -d /tmp/crowdset-redis.XXXXXX)
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1]); s.close()')
pid=
cleanup() {
  if [ -n "$pid" ]; then kill "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true; fi
  rm -rf "$dir"
}
trap cleanup EXIT
redis-server --bind 127.0.0.1 --port "$port" --dir "$dir" --save '' --appendonly no \
  --logfile "$dir/redis.log" --protected-mode yes &
pid=$!
for _ in $(seq 100); do
  redis-cli -p "$port" ping >/dev/null 2>&1 && break
  sleep 0.05
done
redis-cli -p "$port" ping >/dev/null || { cat "$dir/redis.log" >&2; exit 1; }
export CROWDSET_TEST_REDIS_URL="redis://127.0.0.1:$port/0"
echo "with-redis: Redis $(redis-server --version | awk '{print $3}' | cut -d= -f2) on port $port" >&2
"$@"
