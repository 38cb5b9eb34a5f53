#!/bin/sh
# raytree-pt (client/examples/pt) against a real raytreed, small and fast:
# a tiny terrain and the bunny room, three bounces, the stream cut into
# many chunks so the overlapped pipeline runs. Asserts that every order
# gives the same hit for every ray and the same image, that the JSON has
# the fields docs/bench/pt.md is made from (and that net_speedup is what
# it says), that the stream tracer's orders (libraytree_trace) agree with
# Embree on every ray with every disagreement classified, that the check
# catches a wrong hit, and that the tracer fails
# with a clear error when no daemon is listening or an option is wrong.
# Prints "N passed, N failed" for tests/run_tests.sh's tally.
set -u
BUILD=${BUILD:-build}
PT="$BUILD/raytree-pt"
tmp=$(mktemp -d /tmp/raytree-pt-XXXXXX)
pid=""
cleanup() {
  [ -n "$pid" ] && kill -TERM "$pid" 2>/dev/null && wait "$pid" 2>/dev/null
  rm -rf "$tmp"
}
trap cleanup EXIT
passed=0
failed=0
ok() { passed=$((passed + 1)); echo "ok   $1"; }
fail() { failed=$((failed + 1)); echo "FAIL $1"; [ -n "${2:-}" ] && echo "$2"; }
if [ ! -x "$PT" ]; then
  echo "$PT is not built (it needs Embree 3: scripts/install-deps.sh)"
  echo "0 passed, 1 failed"
  exit 1
fi

# No daemon yet: a clear error naming the socket, exit status 1.
out=$("$PT" --socket "$tmp/none.sock" --size 8 --width 8 --height 8 2>&1)
rc=$?
if [ $rc = 1 ] && printf '%s' "$out" | grep -q "cannot reach raytreed at $tmp/none.sock"; then
  ok "no daemon: exit 1 with a message naming the socket"
else
  fail "no daemon: exit $rc" "$out"
fi
out=$("$PT" --socket "$tmp/none.sock" --spp 0 2>&1)
rc=$?
if [ $rc = 2 ] && printf '%s' "$out" | grep -q -- "--spp takes a number in 1 "; then
  ok "a bad option: exit 2 saying what to change"
else
  fail "a bad option: exit $rc" "$out"
fi

"$BUILD/raytreed" --socket "$tmp/rt.sock" --log-level warn 2>"$tmp/d.log" &
pid=$!
i=0
until grep -q "raytreed: ready" "$tmp/d.log" || [ $i -gt 600 ]; do
  i=$((i + 1))
  sleep 0.1
done

# check_json FILE LABEL: the schema, the checks, and the arithmetic.
check_json() {
  python3 - "$1" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
for k in ("triangles", "rays_per_bounce", "identical", "bounces",
          "leaf_order_source", "hit_differences", "image_differences"):
    assert k in r, f"no {k}"
assert r["identical"] is True, "orders disagree"
assert r["hit_differences"] == 0 and r["image_differences"] == 0
assert r["leaf_order_source"] == "server"  # this daemon knows leaf_order
assert r["triangles"] > 0 and len(r["bounces"]) == len(r["rays_per_bounce"])
assert len(r["bounces"]) >= 3, "fewer than 3 bounces traced"
want = {"natural", "natural_packets", "tree_key", "tree_index", "morton",
        "shuffled", "stream_natural", "stream_tree"}
# The stream tracer's hits against Embree's, over every ray of every
# bounce of both stream orders (stream_tree twice: serial and overlapped).
ag = r["agreement"]
assert ag["rays"] == 3 * sum(r["rays_per_bounce"]), ag
assert ag["unexplained"] == 0, ag
assert ag["same_primitive"] + ag["near_ties"] + ag["shared_edges"] == ag["rays"]
assert ag["same_primitive"] >= 0.99 * ag["rays"], ag
assert r["stream"]["group_size"] >= 1
for b, n in zip(r["bounces"], r["rays_per_bounce"]):
    for k in ("bounce", "rays", "natural_ms", "orders", "best_order",
              "net_speedup"):
        assert k in b, f"bounce without {k}"
    assert b["rays"] == n > 0
    assert set(b["orders"]) == want, sorted(b["orders"])
    for name, o in b["orders"].items():
        for k in ("trace_ms", "classify_ms", "net_ms_serial",
                  "net_ms_overlapped", "trace_ratio_median", "net_ratio_median"):
            assert o[k] >= 0, f"{name} {k}"
        assert abs(o["net_ms_serial"] - o["trace_ms"] - o["classify_ms"]) \
            <= 1e-3 + 1e-6 * o["net_ms_serial"] or name.startswith("tree") \
            or name == "morton", name
    assert b["orders"]["tree_key"]["classify_ms"] > 0
    assert b["orders"]["stream_tree"]["classify_ms"] > 0
    assert b["orders"]["stream_natural"]["classify_ms"] == 0
    best = b["orders"][b["best_order"]]["net_ms_overlapped"]
    assert b["best_order"] != "shuffled"
    assert abs(b["net_speedup"] - b["natural_ms"] / best) < 1e-3 * b["net_speedup"]
    assert b["net_speedup"] >= 1.0 - 1e-9, "the policy lost to natural"
# Rays only die: each bounce traces no more rays than the one before.
assert all(a >= c for a, c in zip(r["rays_per_bounce"], r["rays_per_bounce"][1:]))
PY
}

run() { # run LABEL ARGS...: raytree-pt --json into $tmp/LABEL.json
  label=$1
  shift
  "$PT" --socket "$tmp/rt.sock" --json --reps 1 "$@" >"$tmp/$label.json" \
    2>"$tmp/$label.err"
}

if run terrain --size 20 --width 48 --height 32 --spp 2 --bounces 3 \
  --chunk-rays 700 --png "$tmp/terrain.png" &&
  msg=$(check_json "$tmp/terrain.json" 2>&1); then
  ok "terrain: every order gives the same hits and image; the JSON adds up"
else
  fail "terrain" "$(cat "$tmp/terrain.err") ${msg:-}"
fi
if [ ! -r ../shared/data/bunny.obj ]; then
  echo "skip bunny room: ../shared/data/bunny.obj is not here"
elif run room --obj ../shared/data/bunny.obj --width 32 --height 24 --spp 4 \
  --bounces 3 --threads 2 --chunk-rays 1000 &&
  msg=$(check_json "$tmp/room.json" 2>&1); then
  ok "bunny room on 2 threads: the same hits and image in every order"
else
  fail "bunny room" "$(cat "$tmp/room.err") ${msg:-}"
fi
# The stream tracer with small groups, the beam and the axis child order,
# on 2 threads: still every hit agreeing with Embree's.
if run stream --size 20 --width 48 --height 32 --spp 2 --bounces 3 \
  --chunk-rays 700 --threads 2 --stream-group 64 --stream-beam 1 \
  --stream-child 1 --stream-single 0 &&
  msg=$(check_json "$tmp/stream.json" 2>&1); then
  ok "stream orders with G 64, beam, axis order, 2 threads agree with Embree"
else
  fail "stream orders, other settings" "$(cat "$tmp/stream.err") ${msg:-}"
fi
# --shm: the tree orders' chunks through a shared-memory region, three
# slots in turn while two chunks are at raytreed: the same hits, and the
# same trees as over the socket (the orders' steps from ray to ray match
# the terrain run's, made of the same rays).
same_trees() {
  python3 - "$1" "$2" <<'PY'
import json, sys
a, b = (json.load(open(f)) for f in sys.argv[1:3])
assert b["shm"] is True and a["shm"] is False
assert a["rays_per_bounce"] == b["rays_per_bounce"]
for x, y in zip(a["bounces"], b["bounces"]):
    for name in ("tree_key", "tree_index", "stream_tree"):
        for k in ("origin_step", "direction_step_deg"):
            assert x["orders"][name][k] == y["orders"][name][k], (name, k)
PY
}
if run shm --size 20 --width 48 --height 32 --spp 2 --bounces 3 \
  --chunk-rays 700 --shm &&
  msg=$(check_json "$tmp/shm.json" 2>&1) &&
  msg=$(same_trees "$tmp/terrain.json" "$tmp/shm.json" 2>&1); then
  ok "--shm: the same trees as over the socket, and the same hits"
else
  fail "--shm" "$(cat "$tmp/shm.err") ${msg:-}"
fi
out=$("$PT" --tcp 1 --shm 2>&1)
rc=$?
if [ $rc = 2 ] && printf '%s' "$out" | grep -q -- "--shm needs the Unix socket"; then
  ok "--shm over TCP: exit 2 saying why"
else
  fail "--shm over TCP: exit $rc" "$out"
fi
# Light tracing: photons from the terrain's area light and the room's
# ceiling light, every bounce in every order, hits checked the same way.
if run light --size 20 --width 48 --height 32 --spp 2 --bounces 3 \
  --chunk-rays 700 --light &&
  msg=$(check_json "$tmp/light.json" 2>&1) &&
  grep -q '"mode": "light"' "$tmp/light.json"; then
  ok "--light on the terrain: every order and tracer agrees"
else
  fail "--light terrain" "$(cat "$tmp/light.err") ${msg:-}"
fi
if [ -r ../shared/data/bunny.obj ] && run lroom --obj ../shared/data/bunny.obj \
  --width 32 --height 24 --spp 4 --bounces 3 --chunk-rays 1000 --light &&
  msg=$(check_json "$tmp/lroom.json" 2>&1); then
  ok "--light in the bunny room: every order and tracer agrees"
elif [ -r ../shared/data/bunny.obj ]; then
  fail "--light room" "$(cat "$tmp/lroom.err") ${msg:-}"
fi
# The image: a PNG of the asked size that is not one flat colour.
if python3 - "$tmp/terrain.png" <<'PY'
import struct, sys, zlib
b = open(sys.argv[1], "rb").read()
assert b[:8] == b"\x89PNG\r\n\x1a\n"
w, h = struct.unpack(">II", b[16:24])
assert (w, h) == (48, 32) and b[25] == 2  # RGB
i, data = 8, b""
while i < len(b):
    n, = struct.unpack(">I", b[i:i + 4])
    if b[i + 4:i + 8] == b"IDAT":
        data += b[i + 8:i + 8 + n]
    i += 12 + n
raw = zlib.decompress(data)
assert len(raw) == h * (3 * w + 1)
pixels = {raw[y * (3 * w + 1) + 1 + x] for y in range(h) for x in range(3 * w)}
assert len(pixels) > 20, "a flat image"
PY
then
  ok "the image is a 48 x 32 RGB PNG with detail"
else
  fail "the image"
fi
# The check must bite: one hit moved by one float step in one order.
"$PT" --socket "$tmp/rt.sock" --json --reps 1 --size 20 --width 48 \
  --height 32 --spp 2 --bounces 3 --inject-fault >"$tmp/fault.json" 2>&1
rc=$?
if [ $rc = 1 ] && grep -q '"identical": false' "$tmp/fault.json" &&
  python3 -c "import json,sys; a=json.load(open(sys.argv[1]))['agreement']; sys.exit(a['unexplained'] < 1)" "$tmp/fault.json"; then
  ok "a wrong hit in one order is caught: identical false, a stream hit unexplained, exit 1"
else
  fail "the fault was not caught (exit $rc)" "$(head -c 400 "$tmp/fault.json")"
fi
echo "$passed passed, $failed failed"
[ $failed = 0 ]
