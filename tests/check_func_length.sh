#!/bin/sh
# No C function is longer than 80 lines, signature to closing brace (a
# function a reader takes in at once): every .c and .h under server/,
# proto/, client/ and tests/. Prints each one over the limit and "N passed,
# N failed" for tests/run_tests.sh.
cd "$(dirname "$0")/.."
LIMIT=${LIMIT:-80}
files=$(find server proto client tests -name '*.[ch]' | sort)
long=$(for f in $files; do
  awk -v limit="$LIMIT" -v file="$f" '
    # A definition starts on a column-0 line that is not a comment, a
    # preprocessor line or a brace, and opens its body at depth 0.
    depth == 0 && /^[A-Za-z_]/ && !/;[ \t]*$/ { if (!sig) { sig = NR; name = $0 } }
    depth == 0 && /^(#|\/\*| \*|$)/ { sig = 0 }
    {
      line = $0
      gsub(/"([^"\\]|\\.)*"/, "", line)
      gsub(/'\''([^'\''\\]|\\.)*'\''/, "", line)
      opens = gsub(/\{/, "{", line); closes = gsub(/\}/, "}", line)
      if (depth == 0 && opens > closes && sig && name ~ /\(/) start = sig
      depth += opens - closes
      if (depth == 0 && start) {
        if (NR - start + 1 > limit)
          printf "%s:%d: %d lines: %s\n", file, start, NR - start + 1, name
        start = 0
      }
      if (depth == 0 && /[;}][ \t]*$/) sig = 0
    }' "$f"
done)
if [ -z "$long" ]; then
  echo "ok   no function is over $LIMIT lines in $(echo "$files" | wc -l)" \
    "files of server/, proto/, client/ and tests/"
  echo "1 passed, 0 failed"
else
  printf '%s\n' "$long"
  echo "FAIL functions over $LIMIT lines"
  echo "0 passed, 1 failed"
  exit 1
fi
