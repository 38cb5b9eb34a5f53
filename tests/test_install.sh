#!/bin/sh
# make install into a temporary DESTDIR, warm a kernel cache there as the
# image does, then run the installed daemon from another folder (it must
# not need the source tree's kernels) and, against it, the installed ping
# and an example compiled from the installed header, library and raytree.pc
# (and the tools' flags module).
# Prints "N passed, N failed" for tests/run_tests.sh's tally.
set -u
BUILD=${BUILD:-build}
top=$(pwd)
tmp=$(mktemp -d /tmp/raytree-install-XXXXXX)
pid=""
cleanup() {
  [ -n "$pid" ] && kill -TERM "$pid" 2>/dev/null && wait "$pid" 2>/dev/null
  rm -rf "$tmp"
}
trap cleanup EXIT
passed=0
failed=0
check() { # check NAME COMMAND...
  name=$1
  shift
  if "$@" >"$tmp/out" 2>&1; then
    passed=$((passed + 1))
    echo "ok   $name"
  else
    failed=$((failed + 1))
    echo "FAIL $name"
    tail -20 "$tmp/out"
  fi
}
root=$tmp/root
check "make install" make -s --no-print-directory BUILD="$BUILD" install \
  DESTDIR="$root" PREFIX=/usr
for f in usr/bin/raytreed usr/bin/raytree-load usr/bin/raytree-ping \
  usr/include/raytree/raytree_client.h usr/include/raytree/client.h \
  usr/include/raytree/raytree.h usr/lib/libraytree_client.a \
  usr/lib/pkgconfig/raytree.pc usr/share/raytree/kernels/keys.cl \
  usr/lib/systemd/system/raytreed.service usr/lib/sysusers.d/raytree.conf \
  usr/share/doc/raytree/LICENSE usr/share/doc/raytree/TREE.md \
  usr/share/doc/raytree/USING.md usr/share/doc/raytree/PROTOCOL.md \
  usr/share/raytree/raytree.proto usr/include/raytree_client.h; do
  check "installed $f" test -s "$root/$f"
done
check "unit runs the installed daemon" grep -q "ExecStart=/usr/bin/raytreed" \
  "$root/usr/lib/systemd/system/raytreed.service"
if command -v systemd-analyze >/dev/null 2>&1; then
  sed "s|/usr/bin/raytreed|$root/usr/bin/raytreed|" \
    "$root/usr/lib/systemd/system/raytreed.service" >"$tmp/raytreed.service"
  # Problems in the unit file itself are reported as FILE:LINE: ...
  check "systemd-analyze verify" sh -c \
    "systemd-analyze verify '$tmp/raytreed.service' 2>&1 | grep -E 'raytreed.service:[0-9]+:' && exit 1 || exit 0"
fi
# The image's runtime packages provide every library the daemon links.
libs_ok() {
  ldd "$root/usr/bin/raytreed" | awk '/=> \// { print $3 }' | while read -r lib; do
    pkg=$(dpkg -S "$(readlink -f "$lib")" 2>/dev/null || dpkg -S "$lib" 2>/dev/null)
    pkg=${pkg%%:*}
    grep -qx "$pkg" docker/runtime-packages.txt || { echo "$lib is from $pkg"; exit 1; }
  done
}
check "runtime packages provide the daemon's libraries" libs_ok
check "warm the kernel cache" make -s --no-print-directory BUILD="$BUILD" \
  warm-cache DESTDIR="$root" PREFIX=/usr CACHE="$tmp/cache"
check "the cache holds kernels" sh -c "find '$tmp/cache' -name '*.so' | grep -q ."

# The installed daemon, from /, with the warm cache.
(cd / && POCL_CACHE_DIR="$tmp/cache" "$root/usr/bin/raytreed" \
  --socket "$tmp/rt.sock" --log-level warn 2>"$tmp/daemon.log") &
pid=$!
i=0
until grep -q "raytreed: ready" "$tmp/daemon.log" 2>/dev/null || [ $i -gt 600 ]; do
  i=$((i + 1))
  sleep 0.1
done
check "installed daemon gets ready" grep -q "raytreed: ready" "$tmp/daemon.log"
check "installed raytree-ping" "$root/usr/bin/raytree-ping" --socket "$tmp/rt.sock"
# The example's flags come from the tools' flags module (client/tools/
# flags.c, with proto/util.c's address parser), compiled beside it.
check "compile against raytree.pc" sh -c "cc -o '$tmp/example' '$top/client/tools/example.c' '$top/client/tools/flags.c' '$top/proto/util.c' -I'$top' \$(PKG_CONFIG_SYSROOT_DIR='$root' PKG_CONFIG_PATH='$root/usr/lib/pkgconfig' pkg-config --cflags --libs raytree)"
check "C++ links the installed library through raytree.pc" sh -c "c++ -std=c++11 -Wall -Werror -o '$tmp/cxx' '$top/tests/cxx_link.cpp' \$(PKG_CONFIG_SYSROOT_DIR='$root' PKG_CONFIG_PATH='$root/usr/lib/pkgconfig' pkg-config --cflags --libs raytree) && '$tmp/cxx' | grep -q 'from C++: BUSY'"
# The installed docs stand alone: none sends the reader to a file that is
# neither installed nor in the project.
check "installed docs name no file outside the project" sh -c \
  "! grep -n 'shared/\\|SPEC\\.md\\|SPEC section' '$root'/usr/share/doc/raytree/*.md"
check "the short include works with raytree.pc's flags" sh -c "printf '#include <raytree_client.h>\\nint main(void){rt_client_close(0);return 0;}\\n' | cc -x c - -o '$tmp/short' \$(PKG_CONFIG_SYSROOT_DIR='$root' PKG_CONFIG_PATH='$root/usr/lib/pkgconfig' pkg-config --cflags --libs raytree)"
check "every public header compiles alone as C" sh -c "for h in '$root'/usr/include/raytree/*.h; do printf '#include \"%s\"\\nint main(void){return 0;}\\n' \"\$h\" | cc -std=c99 -Wall -Werror -x c - -o /dev/null || exit 1; done"
check "example against the installed daemon" sh -c \
  "'$tmp/example' --socket '$tmp/rt.sock' --rays 20000 | grep -q 'rays            20000'"
kill -TERM "$pid"
wait "$pid"
status=$?
pid=""
check "daemon exits 0 on SIGTERM" test "$status" -eq 0
check "socket file removed" test ! -e "$tmp/rt.sock"
echo "$passed passed, $failed failed"
[ "$failed" -eq 0 ]
