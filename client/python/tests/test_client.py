"""The Python client against the real daemon: every answer equals the
reference builder's, byte for byte; refusals carry the right codes; the
console script's commands work."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import raytree
from raytree.cli import DISTRIBUTIONS, generate

from conftest import BUILD, reference

FIELDS = ("perm", "first", "count", "child_first", "child_count", "level",
          "cell", "leaves", "invalid")


def assert_same_tree(got, ref):
    for name in FIELDS:
        a, b = getattr(got, name), getattr(ref, name)
        assert (a is None) == (b is None), name
        if a is not None:
            assert a.dtype == b.dtype and np.array_equal(a, b), name
    # floats bit for bit: signed zeros and every ulp count
    assert got.root_bounds.tobytes() == ref.root_bounds.tobytes()
    if ref.node_bounds is None:
        assert got.node_bounds is None
    else:
        assert got.node_bounds.tobytes() == ref.node_bounds.tobytes()
    assert (got.n_rays, got.n_nodes, got.depth) == (ref.n_rays, ref.n_nodes,
                                                    ref.depth)


@pytest.mark.parametrize("dist", DISTRIBUTIONS)
def test_build_equals_reference(client, dist):
    o, d = generate(dist, 30000, seed=3)
    opts = dict(leaf_size=32, want=("nodes", "leaves", "node_bounds"))
    t = client.build(o, d, **opts)
    assert_same_tree(t, reference(o, d, **opts))
    assert t.perm.dtype == np.uint32 and t.cell.dtype == np.uint64
    assert t.root_bounds.shape == (6, 2, 5)
    assert t.node_bounds.shape == (t.n_nodes, 2, 5)
    assert t.timings["total"] > 0 and "server" in t.timings


@pytest.mark.parametrize("opts", [
    dict(),
    dict(uv_bounds="full", leaf_size=1, max_depth=3),
    dict(want=()),
    dict(want=("leaves",)),
    dict(max_depth=0),
    dict(leaf_order="index"),
    dict(leaf_order="index", leaf_size=7, want=("leaves", "node_bounds")),
])
def test_options_equal_reference(client, opts):
    o, d = generate("clustered", 5000, seed=9)
    assert_same_tree(client.build(o, d, **opts), reference(o, d, **opts))


def test_leaf_order_index(client):
    """Under leaf_order="index" the tree is the key order's with each leaf's
    rays in index order (SPEC section 5); a bad value is a ValueError."""
    o, d = generate("camera", 20000, seed=4)
    key = client.build(o, d, leaf_size=32)
    idx = client.build(o, d, leaf_size=32, leaf_order="index")
    for name in ("first", "count", "child_first", "cell", "leaves"):
        np.testing.assert_array_equal(getattr(key, name), getattr(idx, name))
    moved = 0
    for leaf in idx.leaves:
        a, n = idx.first[leaf], idx.count[leaf]
        np.testing.assert_array_equal(idx.perm[a:a + n],
                                      np.sort(key.perm[a:a + n]))
        moved += not np.array_equal(idx.perm[a:a + n], key.perm[a:a + n])
    assert moved > 0  # the two orders differ somewhere in this batch
    with pytest.raises(ValueError):
        client.build(o, d, leaf_order="random")


def test_invalid_rays(client):
    o, d = generate("uniform", 2000, seed=4)
    o[17, 1] = np.nan
    d[1500] = 0
    with pytest.raises(raytree.RaytreeError) as e:
        client.build(o, d)
    assert e.value.code == "INVALID_RAY"
    assert "2 rays are invalid; the first is ray 17" in e.value.message
    t = client.build(o, d, invalid="separate")
    assert list(t.invalid) == [17, 1500]
    assert_same_tree(t, reference(o, d, invalid="separate"))


def test_refusals_carry_codes(client, daemon):
    o, d = generate("uniform", 100)
    with pytest.raises(raytree.RaytreeError) as e:
        client.build(o, d, max_depth=12)
    assert e.value.code == "INVALID_ARGUMENT"
    assert "max_depth must be in 0 .. 11, got 12" in e.value.message
    with pytest.raises(raytree.RaytreeError) as e:
        client.build(o, d, leaf_size=0)
    assert e.value.code == "INVALID_ARGUMENT"
    with pytest.raises(raytree.RaytreeError) as e:
        client.build(o[:, :2], d)
    assert e.value.code == "INVALID_ARGUMENT" and "(n, 3)" in e.value.message
    with pytest.raises(raytree.RaytreeError) as e:
        client.build(o, d, uv_bounds="loose")
    assert e.value.code == "INVALID_ARGUMENT"
    with pytest.raises(raytree.RaytreeError) as e:
        client.build(o, d, want=("nodes", "colours"))
    assert e.value.code == "INVALID_ARGUMENT"
    with pytest.raises(raytree.RaytreeError) as e:
        raytree.Client(socket=daemon.socket + ".missing")
    assert e.value.code == "IO"
    assert client.ping(b"still here") == b"still here"


def test_arrays_view_the_wire_bytes(client):
    o, d = generate("hemisphere", 4000)
    t = client.build(o, d)
    for a in (t.perm, t.first, t.cell, t.leaves):
        assert not a.flags.owndata  # views of the received data section


def test_inputs_any_array_like(client):
    o, d = generate("camera", 500)
    ref = reference(o, d)
    assert_same_tree(client.build(o.astype(np.float64), d.tolist()), ref)
    assert_same_tree(client.build(np.asfortranarray(o), d), ref)


def test_pipelined_answers_in_order(client):
    batches = [generate(dist, 2000 + 100 * i, seed=i)
               for i, dist in enumerate(DISTRIBUTIONS)]
    ids = [client.send_build(o, d) for o, d in batches]
    assert ids == sorted(ids)
    for o, d in batches:
        assert_same_tree(client.recv_tree(), reference(o, d))


def test_tcp_info_stats(daemon):
    with raytree.Client(host="127.0.0.1", port=daemon.port) as c:
        o, d = generate("directional", 3000)
        assert_same_tree(c.build(o, d), reference(o, d))
        info = c.info()
        assert info["device_type"] in ("CPU", "GPU")
        assert info["limits"]["max_rays"] == 1 << 24
        assert "want_node_bounds" in info["options"]
        stats = c.stats()
        assert stats["counters"]["builds"] >= 1
        assert len(stats["latency_counts"]) == len(stats["latency_bounds_ms"]) + 1


def test_leaf_rays_tile_perm(client):
    o, d = generate("uniform", 10000)
    t = client.build(o, d)
    rays = np.concatenate([t.leaf_rays(i) for i in range(len(t.leaves))])
    assert np.array_equal(rays, t.perm)


def script(*args, check=True):
    return subprocess.run([sys.executable, "-m", "raytree.cli", *args],
                          capture_output=True, text=True, check=check)


def test_script_classify(daemon, tmp_path):
    out = script("--socket", daemon.socket, "--rays", "20000",
                 "--distribution", "hemisphere", "--json").stdout
    s = json.loads(out)
    assert s["rays"] == 20000 and s["valid"] == 20000
    assert s["nodes"] > 6 and s["leaves"] > 1 and s["depth"] >= 1
    assert 0 < s["cone_mean_deg"] <= s["cone_max_deg"] < 180
    text = script("--socket", daemon.socket, "--rays", "5000").stdout
    assert "tree " in text and "coherence" in text and "timings ms" in text


def test_script_reads_npy_and_npz(daemon, tmp_path):
    o, d = generate("clustered", 3000)
    np.save(tmp_path / "rays.npy", np.hstack([o, d]))
    np.savez(tmp_path / "rays.npz", origins=o, directions=d)
    ref = reference(o, d)
    for name in ("rays.npy", "rays.npz"):
        s = json.loads(script("--socket", daemon.socket,
                              str(tmp_path / name), "--json").stdout)
        assert s["nodes"] == ref.n_nodes and s["leaves"] == len(ref.leaves)
    np.save(tmp_path / "bad.npy", o)
    r = script("--socket", daemon.socket, str(tmp_path / "bad.npy"),
               check=False)
    assert r.returncode == 2 and "give (n, 6)" in r.stderr


def test_script_info_stats_and_errors(daemon):
    assert "device" in script("info", "--socket", daemon.socket).stdout
    assert "builds" in script("stats", "--socket", daemon.socket).stdout
    r = script("--socket", daemon.socket, "--rays", "100", "--max-depth",
               "12", check=False)  # a bad value: argparse's exit status
    assert r.returncode == 2 and "argument --max-depth" in r.stderr
    r = script("--socket", daemon.socket + ".nope", check=False)
    assert r.returncode == 1 and "IO" in r.stderr


def test_script_plot(daemon, tmp_path):
    pytest.importorskip("matplotlib")
    png = tmp_path / "leaves.png"
    script("--socket", daemon.socket, "--rays", "20000", "--distribution",
           "hemisphere", "--plot", str(png))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_c_example_against_daemon(daemon):
    out = subprocess.run([os.path.join(BUILD, "raytree-example"), "--socket",
                          daemon.socket, "--rays", "50000"],
                         capture_output=True, text=True, check=True).stdout
    assert "rays            50000" in out
    assert "leaves" in out and "coherence" in out


def test_stats_prometheus(daemon):
    out = script("stats", "--socket", daemon.socket, "--prometheus").stdout
    lines = out.splitlines()
    assert "# TYPE raytree_builds_total counter" in lines
    assert any(l.startswith("raytree_builds_total ") and int(l.split()[1]) >= 1
               for l in lines)
    buckets = [l for l in lines if l.startswith("raytree_latency_seconds_bucket")]
    counts = [int(l.split()[1]) for l in buckets]
    assert counts == sorted(counts) and 'le="+Inf"' in buckets[-1]
    # every sample line is NAME[{labels}] VALUE
    import re
    for l in lines:
        if not l.startswith("#"):
            assert re.fullmatch(r'[a-z_]+(\{[^}]*\})? [0-9.e+-]+', l), l


def test_ao_orders_agree(daemon, tmp_path):
    """The AO demo: all four trace orders (and the shuffled one) give the
    same occlusion for every ray; a small, bounded run."""
    png = tmp_path / "ao.png"
    out = subprocess.run(
        [os.path.join(BUILD, "raytree-ao"), "--socket", daemon.socket,
         "--size", "60", "--width", "96", "--height", "72", "--spp", "4",
         "--reps", "1", "--png", str(png), "--json"],
        capture_output=True, text=True, check=True).stdout
    r = json.loads(out)
    assert r["rays"] > 1000 and r["hits"] > 0
    assert 0 < r["occluded"] < r["rays"]
    assert r["differ"] == 0
    assert set(r["trace_s"]) == {"original", "perm", "leaf_packets", "morton",
                                 "shuffled", "leaf_packets_spatial"}
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_ao_shm_index(daemon):
    """The AO demo through a shared-memory region under leaf_order = index:
    the same tree as inline (leaves, occlusion), every order agreeing, over
    more than one build from the region."""
    runs = {}
    for extra in ([], ["--shm", "--leaf-order", "index"]):
        out = subprocess.run(
            [os.path.join(BUILD, "raytree-ao"), "--socket", daemon.socket,
             "--size", "40", "--width", "80", "--height", "60", "--spp", "4",
             "--reps", "2", "--json"] + extra,
            capture_output=True, text=True, check=True).stdout
        runs[bool(extra)] = json.loads(out)
    inline, shm = runs[False], runs[True]
    assert inline["shm"] is False and inline["leaf_order"] == "key"
    assert shm["shm"] is True and shm["leaf_order"] == "index"
    assert shm["differ"] == 0 and inline["differ"] == 0
    assert shm["leaves"] == inline["leaves"] > 1
    assert shm["occluded"] == inline["occluded"]
    # index order reached the daemon: every leaf in index order, where
    # key order leaves some leaves out of it
    assert shm["leaves_in_index_order"] == shm["leaves"]
    assert inline["leaves_in_index_order"] < inline["leaves"]
    bad = subprocess.run(
        [os.path.join(BUILD, "raytree-ao"), "--socket", daemon.socket,
         "--leaf-order", "depth"], capture_output=True, text=True)
    assert bad.returncode == 2 and "key or index" in bad.stderr


def test_ao_reads_obj(daemon):
    bunny = os.path.join(os.path.dirname(BUILD), "..", "shared", "data",
                         "bunny.obj")
    if not os.path.exists(bunny):
        pytest.skip("../shared/data/bunny.obj is not here")
    out = subprocess.run(
        [os.path.join(BUILD, "raytree-ao"), "--socket", daemon.socket,
         "--obj", bunny, "--width", "64", "--height", "64", "--spp", "2",
         "--reps", "1", "--json"],
        capture_output=True, text=True, check=True).stdout
    r = json.loads(out)
    assert r["triangles"] == 27864 and r["differ"] == 0
