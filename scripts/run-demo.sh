#!/bin/sh
# The main job of `make run`: start raytreed on a socket in a temporary
# folder, wait until it is ready, classify a default batch with the example
# client, stop the daemon with SIGTERM.
set -e
BUILD=${BUILD:-build}
RAYS=${RAYS:-1048576}
dir=$(mktemp -d /tmp/raytree-run-XXXXXX)
trap 'kill -TERM $pid 2>/dev/null; wait $pid 2>/dev/null; rm -rf "$dir"' EXIT
"$BUILD/raytreed" --socket "$dir/rt.sock" 2>"$dir/log" &
pid=$!
i=0
until grep -q "raytreed: ready" "$dir/log"; do
  if ! kill -0 $pid 2>/dev/null || [ $i -gt 1200 ]; then
    cat "$dir/log" >&2
    echo "run-demo: raytreed did not start" >&2
    exit 1
  fi
  i=$((i + 1))
  sleep 0.1
done
grep "raytreed: ready" "$dir/log"
"$BUILD/raytree-example" --socket "$dir/rt.sock" --rays "$RAYS"
kill -TERM $pid
wait $pid
trap - EXIT
rm -rf "$dir"
