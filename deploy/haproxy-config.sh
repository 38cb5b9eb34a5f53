#!/bin/sh
# Writes an HAProxy config for daemons on the given TCP ports.
# usage: haproxy-config.sh FRONT_PORT DAEMON_PORT... > haproxy.cfg
set -e
here=$(dirname "$0")
front=$1
shift
servers=""
i=1
for p in "$@"; do
  servers="$servers    server raytreed$i 127.0.0.1:$p check inter 200ms fall 2 rise 2
"
  i=$((i + 1))
done
awk -v port="$front" -v servers="$servers" \
  '{ gsub("@PORT@", port); if ($0 == "@SERVERS@") printf "%s", servers; else print }' \
  "$here/haproxy.cfg.in"
