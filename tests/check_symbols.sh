#!/bin/sh
# libraytree_client.a exports exactly what its public headers declare: no
# internal rt_* function and none of protobuf-c's generated raytree__*
# (they are local to its one object), and every declared function is
# there. Prints "N passed, N failed" for tests/run_tests.sh.
cd "$(dirname "$0")/.."
BUILD=${BUILD:-build}
lib=$BUILD/libraytree_client.a
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
sh scripts/public_symbols.sh include/raytree/client.h include/raytree/tree.h \
  include/raytree/error.h include/raytree/version.h >"$tmp/declared"
nm -g --defined-only "$lib" | awk 'NF == 3 { print $3 }' | sort -u >"$tmp/defined"
passed=0
failed=0
extra=$(comm -13 "$tmp/declared" "$tmp/defined")
missing=$(comm -23 "$tmp/declared" "$tmp/defined")
if [ -z "$extra" ]; then
  passed=$((passed + 1))
  echo "ok   $lib exports nothing its headers do not declare"
else
  failed=$((failed + 1))
  echo "FAIL $lib exports undeclared symbols:" $extra
fi
if [ -z "$missing" ] && [ -s "$tmp/declared" ]; then
  passed=$((passed + 1))
  echo "ok   $lib defines all $(wc -l <"$tmp/declared") declared functions"
else
  failed=$((failed + 1))
  echo "FAIL $lib lacks declared functions:" $missing
fi
echo "$passed passed, $failed failed"
