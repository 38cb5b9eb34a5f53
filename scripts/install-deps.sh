#!/bin/sh
# Installs the Debian packages raytree needs, only those missing, so that
# `make` and `make test` work on a fresh Debian 12 machine.
set -e
PKGS="build-essential pocl-opencl-icd ocl-icd-opencl-dev opencl-headers clinfo
libcmocka-dev libuv1-dev libprotobuf-c-dev protobuf-c-compiler clang
libclang-rt-dev clang-format python3 python3-venv haproxy
libembree-dev zlib1g-dev pkg-config prometheus systemd"
[ -n "$RT_EXTRA_PKGS" ] && PKGS="$PKGS $RT_EXTRA_PKGS"
missing=""
for p in $PKGS; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" ||
    missing="$missing $p"
done
[ -z "$missing" ] && exit 0
echo "install-deps: installing$missing"
SUDO=""
[ "$(id -u)" -ne 0 ] && SUDO=sudo
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing >/dev/null
