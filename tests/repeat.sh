#!/bin/sh
# make test-repeat: runs the given test programs REPEAT times over
# (tests/run_tests.sh each round), with LOAD busy-looping processes beside
# them when LOAD is set (LOAD=1: one per CPU; LOAD=N: N), and ends with one
# line over every round, "N passed, N failed". A round that fails keeps its
# output in $OUT/round-K.log. The load is started here and stopped here,
# by its own process ids, however the script ends.
#   REPEAT=20 LOAD=1 OUT=build/repeat sh tests/repeat.sh PROGRAM...
REPEAT=${REPEAT:-20}
LOAD=${LOAD:-0}
OUT=${OUT:-build/repeat}
here=$(dirname "$0")
mkdir -p "$OUT"
rm -f "$OUT"/round-*.log

hogs=""
stop_load() {
  for p in $hogs; do kill "$p" 2>/dev/null; done
  for p in $hogs; do wait "$p" 2>/dev/null; done
  hogs=""
}
trap 'stop_load' EXIT
trap 'stop_load; exit 130' INT TERM
case "$LOAD" in
'' | 0) n_hogs=0 ;;
1) n_hogs=$(nproc 2>/dev/null || echo 2) ;;
*) n_hogs=$LOAD ;;
esac
i=0
while [ "$i" -lt "$n_hogs" ]; do
  sh -c 'while :; do :; done' &
  hogs="$hogs $!"
  i=$((i + 1))
done
[ "$n_hogs" -gt 0 ] && echo "load: $n_hogs busy processes beside the tests"

passed=0
failed=0
bad_rounds=""
round=1
while [ "$round" -le "$REPEAT" ]; do
  log="$OUT/round-$round.log"
  sh "$here/run_tests.sh" "$@" >"$log" 2>&1
  last=$(tail -1 "$log")
  p=$(printf '%s\n' "$last" | sed -n 's/^\([0-9][0-9]*\) passed, [0-9]* failed$/\1/p')
  f=$(printf '%s\n' "$last" | sed -n 's/^[0-9]* passed, \([0-9][0-9]*\) failed$/\1/p')
  [ -z "$f" ] && f=1 # no summary: the round did not finish
  passed=$((passed + ${p:-0}))
  failed=$((failed + f))
  if [ "$f" -gt 0 ]; then
    bad_rounds="$bad_rounds $round"
    echo "round $round: $last (output in $log)"
    grep -E '^\[  (FAILED|ERROR) +\] [a-z_]|^did not finish|^raytreed exit status' "$log" | sort -u
  else
    echo "round $round: $last"
    rm -f "$log"
  fi
  round=$((round + 1))
done
stop_load
[ -n "$bad_rounds" ] && echo "rounds that failed:$bad_rounds"
echo "$passed passed, $failed failed"
[ "$failed" -eq 0 ]
