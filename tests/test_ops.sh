#!/bin/sh
# What an operator installs, checked without systemd or Docker running:
# the unit's `systemd-analyze security` exposure (at most 3.0), readiness
# by notify, the group its socket promises (the sysusers.d file creates it
# in a scratch root), the .dockerignore that keeps host build outputs out of
# the image, and the CPU image's command, which serves TCP only when
# RAYTREE_TCP asks for it. Prints "N passed, N failed" for
# tests/run_tests.sh's tally.
set -u
tmp=$(mktemp -d /tmp/raytree-ops-XXXXXX)
trap 'rm -rf "$tmp"' EXIT
trap 'exit 1' HUP INT TERM PIPE # through the EXIT trap
passed=0
failed=0
ok() { passed=$((passed + 1)); echo "ok   $1"; }
fail() { failed=$((failed + 1)); echo "FAIL $1"; [ -n "${2:-}" ] && printf '%s\n' "$2" | tail -20; }
check() { # check NAME COMMAND...
  name=$1
  shift
  if out=$("$@" 2>&1); then ok "$name"; else fail "$name" "$out"; fi
}

unit="$tmp/raytreed.service"
sed 's|@BINDIR@|/usr/bin|' deploy/raytreed.service >"$unit"

# 1. Exposure at most 3.0 (it was 8.3 EXPOSED).
if command -v systemd-analyze >/dev/null 2>&1; then
  report=$(systemd-analyze security --offline=true "$unit" 2>&1)
  score=$(printf '%s\n' "$report" | sed -n 's/.*Overall exposure level for .*: \([0-9.]*\) .*/\1/p')
  if [ -n "$score" ] && awk "BEGIN { exit !($score <= 3.0) }"; then
    ok "systemd-analyze security: $score <= 3.0"
  else
    fail "systemd-analyze security <= 3.0 (got '${score}')" "$(printf '%s\n' "$report" | grep '✗')"
  fi
else
  fail "systemd-analyze is missing (make deps installs systemd)"
fi

# 2. The unit's promises: ready by notify, every client's socket path, a
# group that exists, and the GPU device nodes still reachable.
check "Type=notify" grep -qx 'Type=notify' "$unit"
socket=$(sed -n 's/^#define RT_DEFAULT_SOCKET "\(.*\)"/\1/p' include/raytree/client.h)
check "the unit serves RT_DEFAULT_SOCKET ($socket)" grep -q -- "--socket $socket " "$unit"
check "GPU device nodes allowed" sh -c "grep -qx 'DeviceAllow=char-nvidia\* rw' '$unit' && grep -qx 'DeviceAllow=char-drm rw' '$unit' && ! grep -q '^PrivateDevices=yes' '$unit'"
mkdir -p "$tmp/root/etc"
if command -v systemd-sysusers >/dev/null 2>&1 &&
  systemd-sysusers --root="$tmp/root" "$(pwd)/deploy/raytree.sysusers" >/dev/null 2>&1 &&
  grep -q '^raytree:' "$tmp/root/etc/group" &&
  gid=$(sed -n 's/^raytree:x:\([0-9]*\):.*/\1/p' "$tmp/root/etc/group") &&
  grep -q "^raytree:x:[0-9]*:$gid:" "$tmp/root/etc/passwd"; then
  ok "sysusers.d creates the user raytree and the group raytree"
else
  fail "sysusers.d creates the user raytree and the group raytree" "$(ls -R "$tmp/root" 2>&1)"
fi
check "the unit's group is the sysusers group" grep -qx 'Group=raytree' "$unit"

# 3. Host build outputs stay out of the image.
check ".dockerignore keeps build/ and objects out" sh -c \
  "grep -qx 'build/' .dockerignore && grep -qx '\*\*/\*.o' .dockerignore && grep -qx '.git' .dockerignore"

# 4. The CPU image's command, run with a stand-in raytreed: no TCP unless
# RAYTREE_TCP is set, then exactly that address.
cmd=$(python3 -c '
import json, re, sys
text = open("docker/Dockerfile").read()
cmd = json.loads(re.findall(r"^CMD (\[.*\])$", text, re.M)[-1])
assert cmd[:2] == ["sh", "-c"], cmd
print(cmd[2])')
mkdir -p "$tmp/bin"
printf '#!/bin/sh\necho "$@"\n' >"$tmp/bin/raytreed"
chmod +x "$tmp/bin/raytreed"
args=$(env -u RAYTREE_TCP PATH="$tmp/bin:$PATH" sh -c "$cmd")
case "$args" in
*--tcp*) fail "the image serves no TCP by default" "$args" ;;
*"--socket $socket "*) ok "the image serves no TCP by default" ;;
*) fail "the image serves $socket" "$args" ;;
esac
args=$(RAYTREE_TCP=0.0.0.0:7000 PATH="$tmp/bin:$PATH" sh -c "$cmd")
case "$args" in
*"--tcp 0.0.0.0:7000") ok "RAYTREE_TCP turns TCP on" ;;
*) fail "RAYTREE_TCP turns TCP on" "$args" ;;
esac
check "the image documents publishing on loopback" grep -q -- '-p 127.0.0.1:7000:7000' docker/Dockerfile

# 5. promtool is there for the Prometheus tests (client/python/tests).
check "promtool is installed" sh -c "command -v promtool"
echo "$passed passed, $failed failed"
[ "$failed" -eq 0 ]
