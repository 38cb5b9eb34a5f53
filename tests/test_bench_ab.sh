#!/bin/sh
# bench_ab (tests/bench_ab.c), small and fast: the kernels against
# themselves give every phase's ratio and exit 0; a copy of the kernels
# with a wrong key (one dimension's bits shifted) makes B's trees differ,
# which it must say and exit 1 for; a folder without the kernels and a bad
# option are refused with a clear message. Prints "N passed, N failed" for
# tests/run_tests.sh's tally.
set -u
BUILD=${BUILD:-build}
AB="$BUILD/bench_ab"
tmp=$(mktemp -d /tmp/raytree-ab-XXXXXX)
trap 'rm -rf "$tmp"' EXIT
passed=0
failed=0
ok() { passed=$((passed + 1)); echo "ok   $1"; }
fail() { failed=$((failed + 1)); echo "FAIL $1"; [ -n "${2:-}" ] && echo "$2"; }
export POCL_CACHE_DIR="${POCL_CACHE_DIR:-$BUILD/pocl-cache}"

out=$("$AB" --a kernels --b kernels --rays 20000 --rounds 5 2>&1)
rc=$?
# The same kernels run the same work: their ratio is near 1 (a wide bound,
# for a noisy machine; a ratio of the wrong builds or of nothing is not).
total=$(printf '%s\n' "$out" | sed -n 's/^total  *\([0-9.]*\) .*/\1/p')
if [ $rc = 0 ] && printf '%s\n' "$out" | grep -qE '^classify +[0-9.]+ ' &&
  [ -n "$total" ] && awk -v t="$total" 'BEGIN { exit !(t > 0.2 && t < 5) }'; then
  ok "the same kernels: every phase's B/A ratio, total $total, exit 0"
else
  fail "the same kernels: exit $rc, total ratio '$total'" "$out"
fi

# B: the vector path of rt_keys puts a dimension's bits one place lower.
mkdir "$tmp/k"
cp kernels/*.cl "$tmp/k/"
sed 's/<< (ulong)(dbits - 1 - rank++);/<< (ulong)(dbits - 1 - rank++ + 1);/' \
  kernels/keys.cl >"$tmp/k/keys.cl"
if cmp -s kernels/keys.cl "$tmp/k/keys.cl"; then
  fail "the mutation of keys.cl no longer applies: update this test"
else
  # 20000 rays, and 500, which the engine would build on the host.
  for n in 20000 500; do
    out=$("$AB" --b "$tmp/k" --rays $n --rounds 3 2>&1)
    rc=$?
    if [ $rc = 1 ] && printf '%s\n' "$out" | grep -q "B's tree differs from A's"; then
      ok "wrong kernels, $n rays: says the trees differ, exit 1"
    else
      fail "wrong kernels, $n rays: exit $rc" "$out"
    fi
  done
fi

out=$("$AB" --b "$tmp/none" --rays 1000 --rounds 1 2>&1)
rc=$?
if [ $rc = 1 ] && printf '%s\n' "$out" | grep -q "bench_ab: kernels $tmp/none"; then
  ok "a folder without the kernels: exit 1 naming it"
else
  fail "a folder without the kernels: exit $rc" "$out"
fi

out=$("$AB" --rays 1000 2>&1)
rc=$?
if [ $rc = 2 ] && printf '%s\n' "$out" | grep -q "usage: bench_ab"; then
  ok "no --b: exit 2 with the usage"
else
  fail "no --b: exit $rc" "$out"
fi

echo "$passed passed, $failed failed"
[ "$failed" = 0 ]
