#!/bin/sh
# The layering of docs/ARCHITECTURE.md, checked from the code's includes:
#   include/raytree  includes only its own headers and the C library;
#   proto            public headers, its own and the generated schema;
#   server/engine    public headers, proto/util.h and its own;
#   server/daemon    public headers, proto, its own, and of the engine only
#                    its interface server/engine/engine.h;
#   client/lib       public headers and proto;
#   client tools     public headers, proto/util.h, client/tools, tests/rays.h;
#   client/*.c       public headers and client/tools/flags.h.
# Prints "N passed, N failed" for tests/run_tests.sh.
cd "$(dirname "$0")/.."
passed=0
failed=0
# allowed DIR "HEADER ..." : every quoted include in DIR must be in the list
allowed() {
  dir=$1
  shift
  ok=1
  for f in $(find "$dir" -maxdepth 1 -name '*.[ch]'); do
    for h in $(sed -n 's/^#include "\([^"]*\)".*/\1/p' "$f"); do
      case " $* " in
      *" $h "*) ;;
      *)
        echo "FAIL $f includes \"$h\", which its layer may not"
        ok=0
        ;;
      esac
    done
  done
  if [ $ok = 1 ]; then
    passed=$((passed + 1))
    echo "ok   $dir keeps to its layer"
  else
    failed=$((failed + 1))
  fi
}
own() { (cd "$1" && ls *.h 2>/dev/null | tr '\n' ' '); }
public="raytree/client.h raytree/error.h raytree/tree.h raytree/version.h raytree/raytree.h raytree/trace.h"
allowed include/raytree "$(own include/raytree)"
allowed proto "$public $(own proto) raytree.pb-c.h"
allowed server/engine "$public util.h $(own server/engine)"
allowed server/daemon "$public $(own proto) raytree.pb-c.h engine.h $(own server/daemon)"
allowed client/lib "$public $(own proto) raytree.pb-c.h"
allowed client/tools "$public util.h $(own client/tools) rays.h"
# The programs in client/ (example, overlap) take their flags from the
# tools' flags module, client/tools/flags.h, and nothing else of the tools.
allowed client "$public ../include/raytree/client.h flags.h"
# The Embree demos' shared pieces; each demo includes them as ../common/.
demo_common=$(for h in $(own client/examples/common); do printf '../common/%s ' "$h"; done)
allowed client/examples/common "$public $(own client/examples/common)"
allowed client/examples/ao "$public util.h $demo_common"
allowed client/examples/pt "$public util.h $(own client/examples/pt) $demo_common"
# The engine's private headers are the engine's alone.
priv=$(cd server/engine && ls *.h | grep -v '^engine.h$')
leak=""
for h in $priv; do
  leak="$leak$(grep -l "#include \"$h\"" server/daemon/*.[ch] client/*.[ch] client/*/*.[ch] proto/*.[ch] 2>/dev/null)"
done
if [ -z "$leak" ]; then
  passed=$((passed + 1))
  echo "ok   the engine's private headers stay in server/engine"
else
  failed=$((failed + 1))
  echo "FAIL engine internals included from: $leak"
fi
echo "$passed passed, $failed failed"
[ "$failed" -eq 0 ]
