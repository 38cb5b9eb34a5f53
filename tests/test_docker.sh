#!/bin/sh
# make test-docker: builds docker/Dockerfile and docker/Dockerfile.nvidia
# and runs the CPU image: its daemon answers the host's clients through the
# socket in the volume, as the image's non-root user; its health check
# command succeeds; SIGTERM stops it cleanly (exit 0, socket removed). The
# NVIDIA image registers the driver's OpenCL library with the ICD loader
# (there is no GPU to run it on).
#
# With Docker where `docker info` answers, else with buildah (no daemon,
# --isolation chroot) on a debian:12 base made with `debootstrap --variant=
# minbase bookworm` from the machine's Debian mirror, kept in buildah's
# storage (the first run makes it; RT_DOCKER_ENGINE=docker|buildah picks
# one). Installs buildah and debootstrap when missing. Minutes, so not part
# of make test. The builds' logs stay in $BUILD/test-docker-*.log. Prints
# "N passed, N failed" like the other tests/*.sh.
set -u
BUILD=${BUILD:-build}
IMG=${RT_DOCKER_IMAGE:-raytree-test}
SOCK=/run/raytree/raytree.sock
tmp=$(mktemp -d /tmp/raytree-docker-XXXXXX)
SUDO=""
[ "$(id -u)" -ne 0 ] && SUDO=sudo
passed=0
failed=0
bpid=""
ctr=""
cleanup() {
  if [ -n "$bpid" ] && kill -0 "$bpid" 2>/dev/null; then
    [ "$engine" = buildah ] && [ -n "${dpid:-}" ] && $SUDO kill -KILL "$dpid" 2>/dev/null
    $SUDO kill -KILL "$bpid" 2>/dev/null
    wait "$bpid" 2>/dev/null
  fi
  [ -n "$ctr" ] && rm_ctr "$ctr"
  $SUDO rm -rf "$tmp"
}
trap cleanup EXIT
trap 'exit 1' HUP INT TERM PIPE # through the EXIT trap
ok() { passed=$((passed + 1)); echo "ok   $1"; }
fail() { failed=$((failed + 1)); echo "FAIL $1"; [ -n "${2:-}" ] && printf '%s\n' "$2" | tail -30; }
check() { # check NAME COMMAND...
  name=$1
  shift
  if out=$("$@" 2>&1); then ok "$name"; else fail "$name" "$out"; fi
}
finish() {
  echo "$passed passed, $failed failed"
  [ "$failed" -eq 0 ]
  exit
}
for t in raytree-ping raytree-load raytree-example; do
  [ -x "$BUILD/$t" ] || { fail "$BUILD/$t is built (make test-docker builds it)"; finish; }
done

# The engine: Docker if its daemon answers, else buildah.
engine=${RT_DOCKER_ENGINE:-}
if [ -z "$engine" ]; then
  if docker info >/dev/null 2>&1; then engine=docker; else engine=buildah; fi
fi
echo "engine: $engine"
if [ "$engine" = buildah ]; then
  need=""
  command -v buildah >/dev/null 2>&1 || need="$need buildah"
  command -v debootstrap >/dev/null 2>&1 || [ -x /usr/sbin/debootstrap ] || need="$need debootstrap"
  if [ -n "$need" ]; then
    echo "test-docker: installing$need"
    $SUDO apt-get update -qq &&
      DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $need >/dev/null
  fi
  B="$SUDO buildah"
  check "buildah is installed" $B --version
fi

# field A.B.C: that field of the JSON on stdin, as JSON.
field() {
  python3 -c '
import json, sys
d = json.load(sys.stdin)
for k in sys.argv[1].split("."):
    d = d[int(k)] if isinstance(d, list) else (d or {}).get(k)
print(json.dumps(d))' "$1"
}

# Engine verbs: build FILE TAG, cfg IMAGE FIELD (JSON of the image's config
# field), run1 IMAGE CMD... (in a throwaway container), rm_ctr CTR.
if [ "$engine" = docker ]; then
  build() { docker build -f "$1" -t "$2" .; }
  cfg() { docker image inspect "$1" | field "0.Config.$2"; }
  rm_ctr() { docker rm -f "$1" >/dev/null 2>&1; }
  run1() { # run1 IMAGE CMD...: a throwaway container
    img=$1
    shift
    docker run --rm "$img" "$@"
  }
else
  build() {
    $B bud --isolation chroot --pull=never --format docker --layers --force-rm \
      -f "$1" -t "$2" .
  }
  cfg() { $B inspect --type image "$1" | field "Docker.config.$2"; }
  rm_ctr() { $B rm "$1" >/dev/null 2>&1; }
  run1() {
    img=$1
    shift
    c=$($B from --pull=never "$img") || return 1
    $B run --isolation chroot "$c" -- "$@"
    rc=$?
    rm_ctr "$c"
    return $rc
  }
fi

# 1. The base (buildah): debian:12 from debootstrap, made once, then kept.
if [ "$engine" = buildah ] && ! $B inspect --type image debian:12 >/dev/null 2>&1; then
  mirror=$(sed -n 's/^URIs: *\([^ ]*\).*/\1/p' /etc/apt/sources.list.d/debian.sources 2>/dev/null | head -1)
  mirror=${mirror:-http://deb.debian.org/debian}
  root=$tmp/rootfs
  echo "test-docker: debootstrap --variant=minbase bookworm from $mirror (once)"
  if $SUDO debootstrap --variant=minbase bookworm "$root" "$mirror" >"$tmp/debootstrap.log" 2>&1; then
    # As the official image has it: no package cache, an empty /dev (the
    # runtime provides it), and bookworm, its updates and security.
    $SUDO sh -c "rm -rf '$root'/var/cache/apt/archives/*.deb '$root'/var/lib/apt/lists/* \
      '$root'/etc/apt/sources.list && find '$root/dev' -mindepth 1 -delete"
    printf 'Types: deb\nURIs: %s\nSuites: bookworm bookworm-updates\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n\nTypes: deb\nURIs: %s\nSuites: bookworm-security\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
      "$mirror" "${mirror%/debian}/debian-security" >"$tmp/debian.sources"
    $SUDO cp "$tmp/debian.sources" "$root/etc/apt/sources.list.d/debian.sources"
    check "base image debian:12 from debootstrap" sh -c "
      c=\$($B from scratch) && m=\$($B mount \$c) && cp -a '$root'/. \"\$m\"/ &&
      $B umount \$c && $B config --cmd '[\"bash\"]' \
        --label org.raytree.base=debootstrap-minbase-bookworm \$c &&
      $B commit -q --rm \$c localhost/debian:12"
    $SUDO rm -rf "$root"
  else
    fail "debootstrap bookworm" "$(tail -20 "$tmp/debootstrap.log")"
    finish
  fi
fi

# 2. Both images build.
t0=$(date +%s)
if build docker/Dockerfile "$IMG" >"$BUILD/test-docker-cpu.log" 2>&1; then
  ok "docker/Dockerfile builds ($(($(date +%s) - t0)) s)"
else
  fail "docker/Dockerfile builds" "$(tail -30 "$BUILD/test-docker-cpu.log")"
  finish
fi
t0=$(date +%s)
if build docker/Dockerfile.nvidia "$IMG:nvidia" >"$BUILD/test-docker-nvidia.log" 2>&1; then
  ok "docker/Dockerfile.nvidia builds ($(($(date +%s) - t0)) s)"
  nvidia=1
else
  fail "docker/Dockerfile.nvidia builds" "$(tail -30 "$BUILD/test-docker-nvidia.log")"
  nvidia=0
fi

# buildah keeps every build's layers: those of earlier builds that these two
# did not use go (the named images and the layers they were built on stay).
if [ "$engine" = buildah ]; then
  keep=$(sed -n 's/^--> \(Using cache \)\{0,1\}\([0-9a-f]\{11,\}\).*/\2/p' \
    "$BUILD/test-docker-cpu.log" "$BUILD/test-docker-nvidia.log" | cut -c1-11)
  for _ in 1 2 3 4 5 6 7 8; do
    gone=0
    for id in $($B images -a -q --no-trunc --filter dangling=true | sed 's/^sha256://'); do
      printf '%s\n' "$keep" | grep -qx "$(printf '%s' "$id" | cut -c1-11)" && continue
      $B rmi "$id" >/dev/null 2>&1 && gone=1
    done
    [ "$gone" = 0 ] && break
  done
fi

# 3. The CPU image: a non-root user, a health check.
user=$(cfg "$IMG" User 2>&1)
[ "$user" = '"raytree"' ] && ok "the image's USER is raytree" || fail "the image's USER is raytree" "$user"
uid=$(run1 "$IMG" id -u 2>&1)
case "$uid" in
'' | *[!0-9]* | 0) fail "the image runs as a non-root user (id -u)" "$uid" ;;
*) ok "the image runs as a non-root user (uid $uid)" ;;
esac
health=$(cfg "$IMG" Healthcheck.Test 2>&1)
health=$(printf '%s' "$health" | python3 -c '
import json, shlex, sys
t = json.load(sys.stdin)
assert t[0] == "CMD", t
print(shlex.join(t[1:]))' 2>&1) && ok "the image has a health check: $health" ||
  fail "the image has a HEALTHCHECK CMD [...]" "$health"
# The command a container runs: the image's ENTRYPOINT, then its CMD.
cmd=$( (cfg "$IMG" Entrypoint; cfg "$IMG" Cmd) | python3 -c '
import json, shlex, sys
print(shlex.join(sum((json.loads(l) or [] for l in sys.stdin), [])))')

# 4. Its command serves the volume, as raytree; the host's clients classify.
run=$tmp/run
mkdir "$run"
# A named volume starts as the image's /run/raytree (the raytree user's);
# this bind mount is made so.
$SUDO chown "$uid" "$run"
if [ "$engine" = docker ]; then
  ctr=$(docker run -d -v "$run:/run/raytree" "$IMG")
  docker logs -f "$ctr" >"$tmp/daemon.log" 2>&1 &
  bpid=$!
else
  ctr=$($B from --pull=never "$IMG")
  eval "set -- $cmd"
  $B run --isolation chroot -v "$run:/run/raytree" "$ctr" -- "$@" \
    </dev/null >"$tmp/daemon.log" 2>&1 &
  bpid=$!
fi
# The daemon's pid on this host: the container's PID 1 (Docker), or the
# raytreed below buildah run.
daemon_pid() {
  if [ "$engine" = docker ]; then
    docker inspect --format '{{.State.Pid}}' "$ctr"
    return
  fi
  for d in /proc/[0-9]*; do
    [ "$(cat "$d/comm" 2>/dev/null)" = raytreed ] || continue
    p=${d#/proc/}
    q=$p
    while [ "${q:-0}" -gt 1 ]; do
      q=$(sed 's/.*) //' "/proc/$q/stat" 2>/dev/null | cut -d' ' -f2)
      [ "$q" = "$bpid" ] && { echo "$p"; return 0; }
    done
  done
  return 1
}
ready=0
for _ in $(seq 1 240); do
  if grep -q 'raytreed: ready' "$tmp/daemon.log" 2>/dev/null && [ -S "$run/raytree.sock" ]; then
    ready=1
    break
  fi
  if [ "$engine" = buildah ]; then
    kill -0 "$bpid" 2>/dev/null || break
  else
    [ "$(docker inspect --format '{{.State.Running}}' "$ctr")" = true ] || break
  fi
  sleep 0.5
done
if [ "$ready" = 1 ]; then
  ok "the image's command serves $SOCK in the volume: $(grep -m1 'raytreed: ready' "$tmp/daemon.log")"
else
  fail "the image's command serves $SOCK in the volume" "$(cat "$tmp/daemon.log")"
  finish
fi
dpid=$(daemon_pid)
duid=$(sed -n 's/^Uid:[[:space:]]*\([0-9]*\).*/\1/p' "/proc/$dpid/status" 2>/dev/null)
if [ -n "$duid" ] && [ "$duid" != 0 ] && [ "$duid" = "$uid" ]; then
  ok "raytreed (pid $dpid) runs as raytree (uid $duid), not root"
else
  fail "raytreed runs as raytree (uid $uid)" "pid '$dpid' uid '$duid'"
fi
check "the socket in the volume has mode 0666 (--socket-mode)" sh -c "[ \"\$(stat -c %a '$run/raytree.sock')\" = 666 ]"
check "raytree-ping on the host through the volume" "$BUILD/raytree-ping" \
  --socket "$run/raytree.sock" --timeout 10
if out=$("$BUILD/raytree-example" --socket "$run/raytree.sock" --rays 262144 2>&1); then
  ok "raytree-example classifies 262144 AO rays: $(printf '%s\n' "$out" | grep '^tree' | tr -s ' ')"
else
  fail "raytree-example classifies through the volume" "$out"
fi
check "raytree-load: 16 builds on 2 connections, every answer checked" \
  "$BUILD/raytree-load" --socket "$run/raytree.sock" --connections 2 \
  --inflight 2 --rays 65536 --requests 16 --distribution camera

# 5. The health check command, in a second container on the same volume.
if [ "$engine" = docker ]; then
  eval "set -- $health"
  check "the health check command succeeds" docker exec "$ctr" "$@"
else
  eval "set -- $health"
  hc=$($B from --pull=never "$IMG")
  check "the health check command succeeds" \
    $B run --isolation chroot -v "$run:/run/raytree" "$hc" -- "$@"
  rm_ctr "$hc"
fi

# 6. SIGTERM (docker stop's) stops it: exit 0, the socket removed.
if [ "$engine" = docker ]; then
  docker stop -t 30 "$ctr" >/dev/null
  rc=$(docker inspect --format '{{.State.ExitCode}}' "$ctr")
  wait "$bpid" 2>/dev/null
else
  $SUDO kill -TERM "$dpid"
  for _ in $(seq 1 60); do
    kill -0 "$bpid" 2>/dev/null || break
    sleep 0.5
  done
  if kill -0 "$bpid" 2>/dev/null; then
    rc="still running 30 s after SIGTERM"
  else
    wait "$bpid"
    rc=$?
  fi
fi
bpid=""
if [ "$rc" = 0 ]; then ok "SIGTERM: raytreed exits 0"; else fail "SIGTERM: raytreed exits 0 (got $rc)" "$(tail -20 "$tmp/daemon.log")"; fi
check "SIGTERM: the socket is removed" sh -c "! [ -e '$run/raytree.sock' ]"
rm_ctr "$ctr"
ctr=""

# 7. The NVIDIA image: its ICD, its user, every library the daemon links.
if [ "$nvidia" = 1 ]; then
  icd=$(run1 "$IMG:nvidia" cat /etc/OpenCL/vendors/nvidia.icd 2>&1)
  [ "$icd" = libnvidia-opencl.so.1 ] && ok "nvidia.icd registers libnvidia-opencl.so.1" ||
    fail "nvidia.icd registers libnvidia-opencl.so.1" "$icd"
  nuid=$(run1 "$IMG:nvidia" id -un 2>&1)
  [ "$nuid" = raytree ] && ok "the NVIDIA image runs as raytree" ||
    fail "the NVIDIA image runs as raytree" "$nuid"
  check "the NVIDIA image's raytreed finds every library" run1 "$IMG:nvidia" \
    sh -c '! ldd /usr/bin/raytreed | grep "not found" && raytreed --version'
fi
finish
