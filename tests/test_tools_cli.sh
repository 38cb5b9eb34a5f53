#!/bin/sh
# The C tools' flags: every bad value is refused with one
# line on stderr and exit 2, within seconds, and sizes are checked against
# the daemon's Info before anything is allocated; --help and --version exit
# 0; every program answers --help, --version and an unknown flag alike.
# Ends with "N passed, N failed" for tests/run_tests.sh.
BUILD=${BUILD:-build}
passed=0
failed=0
tmp=$(mktemp -d /tmp/raytree-cli-XXXXXX)
pid=""
cleanup() {
  [ -n "$pid" ] && kill "$pid" 2>/dev/null && wait "$pid" 2>/dev/null
  rm -rf "$tmp"
}
trap cleanup EXIT

ok() { echo "ok   $1"; passed=$((passed + 1)); }
fail() { echo "FAIL $1"; printf '%s\n' "$2" | sed 's/^/     /'; failed=$((failed + 1)); }

# expect CODE LABEL CMD...: CMD exits CODE within 10 s; for CODE 2 its
# stderr is one line naming the tool; for 0 it printed something.
expect() {
  code=$1 label=$2
  shift 2
  start=$(date +%s)
  timeout 10 "$@" >"$tmp/out" 2>"$tmp/err"
  rc=$?
  took=$(($(date +%s) - start))
  lines=$(wc -l <"$tmp/err")
  if [ "$rc" != "$code" ]; then
    fail "$label: exit $rc after ${took}s, want $code" "$(cat "$tmp/err")"
  elif [ "$code" = 2 ] && { [ "$lines" != 1 ] ||
    ! grep -q "^raytree-" "$tmp/err"; }; then
    fail "$label: $lines lines on stderr, want one error line" "$(cat "$tmp/err")"
  elif [ "$code" = 0 ] && ! [ -s "$tmp/out" ]; then
    fail "$label: printed nothing" ""
  else
    ok "$label (exit $rc: $(head -c 100 "$tmp/err" "$tmp/out" 2>/dev/null |
      tr '\n' ' ' | sed 's/==> [^ ]* <==//g' | cut -c1-90))"
  fi
}

# every_program PROG: --help exits 0 with the usage on stdout, --version
# exits 0 printing "PROG VERSION" (include/raytree/version.h), an unknown
# flag exits 2 with one line on stderr that names it.
version=$(sed -n 's/^#define RT_VERSION "\(.*\)"/\1/p' include/raytree/version.h)
every_program() {
  prog=$1
  timeout 10 "$BUILD/$prog" --help >"$tmp/out" 2>"$tmp/err"
  rc=$?
  if [ "$rc" = 0 ] && head -1 "$tmp/out" | grep -q "^usage: $prog"; then
    ok "$prog --help"
  else
    fail "$prog --help: exit $rc, want 0 and the usage" "$(head -3 "$tmp/out" "$tmp/err")"
  fi
  timeout 10 "$BUILD/$prog" --version >"$tmp/out" 2>"$tmp/err"
  rc=$?
  if [ "$rc" = 0 ] && [ "$(cat "$tmp/out")" = "$prog $version" ]; then
    ok "$prog --version"
  else
    fail "$prog --version: exit $rc, want 0 and '$prog $version'" "$(cat "$tmp/out" "$tmp/err")"
  fi
  timeout 10 "$BUILD/$prog" --no-such-flag 5 >"$tmp/out" 2>"$tmp/err"
  rc=$?
  if [ "$rc" = 2 ] && [ "$(wc -l <"$tmp/err")" = 1 ] &&
    grep -q "^$prog: .*--no-such-flag" "$tmp/err"; then
    ok "$prog --no-such-flag ($(cat "$tmp/err"))"
  else
    fail "$prog --no-such-flag: exit $rc, want 2 and one line naming it" "$(cat "$tmp/err")"
  fi
}
# Every installed program and the engine-side tools; the Embree demos
# raytree-ao and raytree-pt where they are built (Embree 3 installed).
for prog in raytreed raytree-load raytree-ping raytree-overlap \
  raytree-example raytree-classify raytree-reference; do
  every_program "$prog"
done
for prog in raytree-ao raytree-pt; do
  if [ -x "$BUILD/$prog" ]; then
    every_program "$prog"
  else
    echo "skip $prog: not built (it needs Embree 3)"
  fi
done

"$BUILD/raytreed" --socket "$tmp/rt.sock" --warm-rays 0 --log-level warn \
  2>"$tmp/d.log" &
pid=$!
i=0
until grep -q "raytreed: ready" "$tmp/d.log" || [ $i -gt 1200 ]; do
  i=$((i + 1))
  sleep 0.1
done
S="--socket $tmp/rt.sock"

expect 0 "raytree-overlap --help" "$BUILD/raytree-overlap" --help
expect 0 "raytree-overlap --version" "$BUILD/raytree-overlap" --version
# Over the daemon's max_rays (16M by default): refused before a region.
expect 2 "raytree-overlap --rays 60000000" "$BUILD/raytree-overlap" $S \
  --rays 60000000
expect 2 "raytree-overlap --rays 2147483648" "$BUILD/raytree-overlap" $S \
  --rays 2147483648
expect 2 "raytree-overlap --rays 0" "$BUILD/raytree-overlap" $S --rays 0
expect 2 "raytree-overlap --rays 12abc" "$BUILD/raytree-overlap" $S --rays 12abc
expect 2 "raytree-overlap --batches -1" "$BUILD/raytree-overlap" $S \
  --batches -1
expect 2 "raytree-overlap --bogus" "$BUILD/raytree-overlap" --bogus
expect 0 "raytree-overlap runs" "$BUILD/raytree-overlap" $S --rays 1000 \
  --batches 2
expect 2 "raytree-load --rate 1e-300 --requests 1" "$BUILD/raytree-load" $S \
  --rays 64 --rate 1e-300 --requests 1
expect 2 "raytree-load --timeout 1e-300" "$BUILD/raytree-load" $S \
  --rays 64 --requests 1 --timeout 1e-300
# A slow rate with a few requests ends once they are answered.
expect 0 "raytree-load --rate 0.001 --requests 1" "$BUILD/raytree-load" $S \
  --rays 64 --rate 0.001 --requests 1 --connections 4
expect 2 "raytree-ping --timeout 1e-300" "$BUILD/raytree-ping" $S \
  --timeout 1e-300
expect 2 "raytree-ping --timeout abc" "$BUILD/raytree-ping" $S --timeout abc
expect 0 "raytree-ping --version" "$BUILD/raytree-ping" --version
expect 2 "raytree-ping --socket and --tcp" "$BUILD/raytree-ping" $S --tcp 1
expect 2 "raytree-ping --tcp x:y" "$BUILD/raytree-ping" --tcp x:y
expect 2 "raytree-ping --socket (no value)" "$BUILD/raytree-ping" --socket
expect 2 "raytree-load --shm --tcp" "$BUILD/raytree-load" --tcp 1 --shm
expect 2 "raytree-load --distribution nope" "$BUILD/raytree-load" $S \
  --distribution nope
expect 2 "raytree-load --max-depth 12" "$BUILD/raytree-load" $S --max-depth 12
expect 2 "raytree-load --json=1" "$BUILD/raytree-load" $S --json=1
expect 2 "raytree-overlap --tcp (shared memory needs the socket)" \
  "$BUILD/raytree-overlap" --tcp 1
expect 0 "raytree-overlap --timeout 5 runs" "$BUILD/raytree-overlap" $S \
  --timeout 5 --rays 1000 --batches 2
expect 2 "raytree-example --rays -1" "$BUILD/raytree-example" $S --rays -1
expect 2 "raytree-example --timeout 0" "$BUILD/raytree-example" $S --timeout 0
expect 0 "raytree-example --rays=1000 --timeout=5 runs" \
  "$BUILD/raytree-example" --socket="$tmp/rt.sock" --rays=1000 --timeout=5
expect 2 "raytree-classify --rays 12abc" "$BUILD/raytree-classify" --rays 12abc
expect 2 "raytree-classify --repeat 0" "$BUILD/raytree-classify" --repeat 0
expect 2 "raytree-classify --leaf-order keys" "$BUILD/raytree-classify" \
  --leaf-order keys
expect 2 "raytree-reference without RAYS" "$BUILD/raytree-reference" \
  --leaf-size 4
expect 2 "raytree-reference --want nodes,bogus" "$BUILD/raytree-reference" \
  "$tmp/none.rays" --want nodes,bogus
expect 2 "raytree-reference --uv-bounds wide" "$BUILD/raytree-reference" \
  "$tmp/none.rays" --uv-bounds wide
# The Embree demos, where built: the checks across flags, and a tiny run
# each through --timeout (and pt's --tcp refused with --socket).
if [ -x "$BUILD/raytree-ao" ]; then
  expect 2 "raytree-ao --shm --tcp" "$BUILD/raytree-ao" --tcp 1 --shm
  expect 2 "raytree-ao --leaf-order depth" "$BUILD/raytree-ao" --leaf-order depth
  expect 2 "raytree-ao --reps 32" "$BUILD/raytree-ao" --reps 32
  expect 0 "raytree-ao --timeout=5 runs" "$BUILD/raytree-ao" $S --timeout=5 \
    --size 8 --width 16 --height 16 --spp 2 --reps 1
fi
if [ -x "$BUILD/raytree-pt" ]; then
  expect 2 "raytree-pt --orders tree_key,bogus" "$BUILD/raytree-pt" \
    --orders tree_key,bogus
  expect 2 "raytree-pt --leaf-orders key,depth" "$BUILD/raytree-pt" \
    --leaf-orders key,depth
  expect 2 "raytree-pt --group-trace beams" "$BUILD/raytree-pt" \
    --group-trace beams
  expect 2 "raytree-pt 2^31 paths" "$BUILD/raytree-pt" --width 16384 \
    --height 16384 --spp 16
  expect 2 "raytree-pt --socket and --tcp" "$BUILD/raytree-pt" $S --tcp 1
  expect 0 "raytree-pt --timeout=5 runs" "$BUILD/raytree-pt" $S --timeout=5 \
    --size 8 --width 16 --height 16 --spp 1 --bounces 1 --reps 1
fi

echo "$passed passed, $failed failed"
[ "$failed" = 0 ]
