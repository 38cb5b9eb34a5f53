#!/bin/sh
# Two daemons behind HAProxy on loopback (deploy/haproxy.cfg.in), driven by
# the load harness through HAProxy: no errors and no wrong answers while
# both live; then one daemon stops mid-run: requests that were on it fail
# with a clear error at the client, none is answered wrongly, and later
# ones go to the live daemon. Bounded: about 15 s.
# Prints "N passed, N failed" for tests/run_tests.sh's tally.
set -u
BUILD=${BUILD:-build}
tmp=$(mktemp -d /tmp/raytree-haproxy-XXXXXX)
pids=""
cleanup() {
  for p in $pids; do kill -TERM "$p" 2>/dev/null; done
  wait 2>/dev/null
  [ -n "${KEEP:-}" ] && echo "kept $tmp" || rm -rf "$tmp"
}
trap cleanup EXIT
passed=0
failed=0
ok() { passed=$((passed + 1)); echo "ok   $1"; }
fail() { failed=$((failed + 1)); echo "FAIL $1"; [ -n "${2:-}" ] && echo "$2"; }
if ! command -v haproxy >/dev/null 2>&1; then
  echo "haproxy is not installed (scripts/install-deps.sh installs it)"
  echo "0 passed, 1 failed"
  exit 1
fi

start_daemon() { # start_daemon NAME: sets port_NAME and pid_NAME
  "$BUILD/raytreed" --socket "$tmp/$1.sock" --tcp 127.0.0.1:0 \
    --log-level warn 2>"$tmp/$1.log" &
  eval "pid_$1=$!"
  pids="$pids $!"
  i=0
  until grep -q "raytreed: ready" "$tmp/$1.log" || [ $i -gt 600 ]; do
    i=$((i + 1))
    sleep 0.1
  done
  eval "port_$1=$(sed -n 's/.* tcp=127.0.0.1:\([0-9]*\) .*/\1/p' "$tmp/$1.log")"
}
start_daemon a
start_daemon b
# A free front port: ask the kernel for one.
front=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
sh deploy/haproxy-config.sh "$front" "$port_a" "$port_b" >"$tmp/haproxy.cfg"
haproxy -f "$tmp/haproxy.cfg" -db >"$tmp/haproxy.log" 2>&1 &
pids="$pids $!"
i=0
until "$BUILD/raytree-ping" --tcp "127.0.0.1:$front" 2>/dev/null || [ $i -gt 100 ]; do
  i=$((i + 1))
  sleep 0.1
done
if haproxy -c -f "$tmp/haproxy.cfg" >/dev/null 2>&1; then
  ok "haproxy.cfg is valid"
else
  fail "haproxy.cfg is valid" "$(haproxy -c -f "$tmp/haproxy.cfg" 2>&1)"
fi

load() { # load SECONDS OUT: the harness through HAProxy, JSON to OUT
  "$BUILD/raytree-load" --tcp "127.0.0.1:$front" --connections 4 \
    --inflight 2 --rays 20000 --distribution hemisphere --duration "$1" \
    --json >"$2" 2>/dev/null
}
field() { sed -n "s/.*\"$1\": \([0-9]*\).*/\1/p" "$2"; }

# 1. Both daemons live: everything answered, and right.
load 3 "$tmp/both.json"
rc=$?
if [ $rc -eq 0 ] && grep -q '"errors": {}' "$tmp/both.json" &&
  [ "$(field wrong "$tmp/both.json")" = 0 ] &&
  [ "$(field requests "$tmp/both.json")" -gt 0 ]; then
  ok "two daemons: no errors, no wrong answers"
else
  fail "two daemons: no errors, no wrong answers" "$(cat "$tmp/both.json")"
fi

# 2. One daemon stops mid-run.
load 6 "$tmp/failover.json" &
loader=$!
sleep 2
kill -TERM "$pid_a"
wait "$pid_a"
status_a=$?
wait "$loader"
rc=$?
if [ "$status_a" -eq 0 ]; then ok "stopped daemon exits 0"; else fail "stopped daemon exits 0"; fi
if [ $rc -eq 0 ] && [ "$(field wrong "$tmp/failover.json")" = 0 ]; then
  ok "failover: no wrong answers"
else
  fail "failover: no wrong answers" "$(cat "$tmp/failover.json")"
fi
if grep -q '"errors": {}' "$tmp/failover.json" ||
  grep -q '"errors": {"IO": [0-9]*}' "$tmp/failover.json"; then
  ok "failover: the only errors are lost connections (IO)"
else
  fail "failover: the only errors are lost connections (IO)" "$(cat "$tmp/failover.json")"
fi

# 3. Later requests go to the live daemon.
sleep 1
load 2 "$tmp/after.json"
rc=$?
if [ $rc -eq 0 ] && grep -q '"errors": {}' "$tmp/after.json" &&
  [ "$(field requests "$tmp/after.json")" -gt 0 ]; then
  ok "after failover: all requests answered by the live daemon"
else
  fail "after failover: all requests answered by the live daemon" "$(cat "$tmp/after.json")"
fi
echo "$passed passed, $failed failed"
[ "$failed" -eq 0 ]
