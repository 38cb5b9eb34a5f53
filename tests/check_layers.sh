#!/bin/sh
# The layering of docs/ARCHITECTURE.md, checked from the code's includes.
# Every quoted include names its header from the repository root
# ("proto/codec.h"), public headers as "raytree/...", so a rule is a list
# of path prefixes (a name ending in ".h" is one header, else a folder):
#   include/raytree  its own headers, by their bare names;
#   proto            public headers, its own (the generated schema too);
#   server/engine    public headers, proto/util.h and its own;
#   server/daemon    public headers, proto, its own, and of the engine only
#                    its interface server/engine/engine.h;
#   client/lib       public headers and proto;
#   client/rays      public headers and its own;
#   client/tools     public headers, proto/util.h, its own, client/rays;
#                    the engine-side tools (classify, reference) also the
#                    engine's interface and proto's codec;
#   client/trace     public headers and its own;
#   client/examples  public headers, proto/util.h, their own, common/.
# Prints "N passed, N failed" for tests/run_tests.sh.
cd "$(dirname "$0")/.."
passed=0
failed=0

# allowed "FILES" "PREFIX ..." : every quoted include of FILES starts with
# one of the prefixes.
allowed() {
  files=$1
  shift
  ok=1
  for f in $files; do
    [ -f "$f" ] || continue
    for h in $(sed -n 's/^#include "\([^"]*\)".*/\1/p' "$f"); do
      hit=0
      for p in "$@"; do
        case "$h" in
        "$p"*) hit=1 ;;
        esac
      done
      if [ $hit = 0 ]; then
        echo "FAIL $f includes \"$h\", which its layer may not"
        ok=0
      fi
    done
  done
  if [ $ok = 1 ]; then
    passed=$((passed + 1))
    echo "ok   $(echo "$files" | awk '{print $1}' | xargs dirname) keeps to its layer"
  else
    failed=$((failed + 1))
  fi
}
in_dir() { ls "$1"/*.[ch] 2>/dev/null | grep -v "$2" | tr '\n' ' '; }
public="raytree/"
engine_tools="client/tools/classify.c client/tools/reference.c"

allowed "$(in_dir include/raytree '^$')" \
  $(cd include/raytree && ls *.h)
allowed "$(in_dir proto '^$')" "$public" proto/
allowed "$(in_dir server/engine '^$')" "$public" proto/util.h server/engine/
allowed "$(in_dir server/daemon '^$')" "$public" proto/ server/daemon/ \
  server/engine/engine.h
allowed "$(in_dir client/lib '^$')" "$public" proto/
allowed "$(in_dir client/rays '^$')" "$public" client/rays/
allowed "$(in_dir client/tools 'classify.c\|reference.c')" "$public" \
  proto/util.h client/tools/ client/rays/
allowed "$engine_tools" "$public" proto/util.h proto/codec.h client/tools/ \
  client/rays/ server/engine/engine.h
allowed "$(in_dir client/trace '^$')" "$public" client/trace/
allowed "$(in_dir client/examples/common '^$')" "$public" \
  client/examples/common/
allowed "$(in_dir client/examples/ao '^$')" "$public" proto/util.h \
  client/examples/ao/ client/examples/common/ client/tools/flags.h
allowed "$(in_dir client/examples/pt '^$')" "$public" proto/util.h \
  client/examples/pt/ client/examples/common/ client/tools/flags.h

# Nothing outside the engine (and the tests, on purpose) includes its
# private headers; its interface engine.h is for the daemon and the
# engine-side tools.
leak=$(grep -l '#include "server/engine/' $(ls proto/*.[ch] server/daemon/*.[ch] \
  client/*/*.[ch] client/examples/*/*.[ch] 2>/dev/null) 2>/dev/null |
  xargs -r grep -l '#include "server/engine/[^"]*"' |
  while read -r f; do
    grep -o '#include "server/engine/[^"]*"' "$f" | grep -v 'engine\.h"' |
      sed "s|^|$f: |"
  done)
if [ -z "$leak" ]; then
  passed=$((passed + 1))
  echo "ok   the engine's private headers stay in server/engine"
else
  failed=$((failed + 1))
  echo "FAIL engine internals included from: $leak"
fi
echo "$passed passed, $failed failed"
[ "$failed" -eq 0 ]
