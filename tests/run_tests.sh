#!/bin/sh
# Runs each cmocka test program given, prints its output, and ends with one
# summary line, "N passed, N failed", over all of them. Exits non-zero if
# any test failed or any program did not finish.
passed=0
failed=0
broken=""
for t in "$@"; do
  echo "== $t"
  case "$t" in
  *.sh) out=$(sh "$t" 2>&1) ;; # scripts end with "N passed, N failed"
  *) out=$("$t" 2>&1) ;;
  esac
  rc=$?
  printf '%s\n' "$out" | grep -vE '^\[ +(RUN|OK) +\]'
  p=$(printf '%s\n' "$out" | sed -n 's/^\[  PASSED  \] \([0-9]*\) test.*/\1/p')
  f=$(printf '%s\n' "$out" | sed -n 's/^\[  FAILED  \] \([0-9]*\) test.*/\1/p')
  case "$t" in
  *.sh)
    p=$(printf '%s\n' "$out" | sed -n 's/^\([0-9][0-9]*\) passed, [0-9]* failed$/\1/p' | tail -1)
    f=$(printf '%s\n' "$out" | sed -n 's/^[0-9]* passed, \([0-9][0-9]*\) failed$/\1/p' | tail -1)
    [ "$f" = 0 ] && [ "$rc" -ne 0 ] && f=""
    ;;
  esac
  passed=$((passed + ${p:-0}))
  failed=$((failed + ${f:-0}))
  if [ "$rc" -ne 0 ] && [ -z "$f" ]; then
    broken="$broken $t"
    failed=$((failed + 1))
  fi
done
# $PYTEST, when set, is a pytest command line: its counts join the total.
if [ -n "$PYTEST" ]; then
  echo "== $PYTEST"
  out=$($PYTEST 2>&1)
  rc=$?
  printf '%s\n' "$out" | tail -30
  last=$(printf '%s\n' "$out" | grep -E '(passed|failed|error)' | tail -1)
  p=$(printf '%s' "$last" | grep -oE '[0-9]+ passed' | cut -d' ' -f1)
  f=$(printf '%s' "$last" | grep -oE '[0-9]+ failed' | cut -d' ' -f1)
  e=$(printf '%s' "$last" | grep -oE '[0-9]+ errors?' | cut -d' ' -f1)
  passed=$((passed + ${p:-0}))
  failed=$((failed + ${f:-0} + ${e:-0}))
  if [ "$rc" -ne 0 ] && [ -z "$f$e" ]; then
    broken="$broken pytest"
    failed=$((failed + 1))
  fi
fi
[ -n "$broken" ] && echo "did not finish:$broken"
echo "$passed passed, $failed failed"
[ "$failed" -eq 0 ]
