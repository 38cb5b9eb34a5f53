#!/bin/sh
# Every C file of the project is as clang-format makes it (.clang-format:
# LLVM's style, 2 spaces, 80 columns): `make format` applies it. Prints
# "N passed, N failed" for tests/run_tests.sh.
cd "$(dirname "$0")/.."
files=$(git ls-files '*.c' '*.h' '*.cpp' 2>/dev/null || find server proto client tests include -name '*.[ch]')
passed=0
failed=0
for f in $files; do
  [ -f "$f" ] || continue
  if clang-format --dry-run -Werror "$f" >/dev/null 2>&1; then
    passed=$((passed + 1))
  else
    failed=$((failed + 1))
    echo "FAIL $f is not as clang-format makes it: run make format"
  fi
done
echo "$passed passed, $failed failed"
[ "$failed" -eq 0 ]
