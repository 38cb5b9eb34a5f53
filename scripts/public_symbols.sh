#!/bin/sh
# The functions the given public headers declare, one a line, sorted: the
# client library's exports (the Makefile keeps exactly these global in
# libraytree_client.a; tests/check_symbols.sh checks it).
#   sh scripts/public_symbols.sh include/raytree/client.h ...
grep -hoE '^[A-Za-z][A-Za-z0-9_ *]*[ *](rt_[a-z0-9_]+)\(' "$@" |
  grep -v '^static' | sed -E 's/.*[ *](rt_[a-z0-9_]+)\($/\1/' | sort -u
