"""The Python client's API where a new user could trip: None options are
the defaults, the tree carries the counts the C struct has, everything the
docs name imports from raytree, and a call's timeout is a deadline."""

import socket as socketlib
import threading
import time

import numpy as np
import pytest

import raytree
from raytree.cli import generate


def test_none_options_are_the_defaults(client):
    o, d = generate("uniform", 5000, seed=4)
    default = client.build(o, d)
    nones = client.build(o, d, leaf_size=None, max_depth=None,
                         uv_bounds=None, invalid=None, want=None,
                         leaf_order=None)
    for name in ("perm", "first", "count", "leaves", "cell"):
        assert np.array_equal(getattr(default, name), getattr(nones, name))


def test_tree_counts_as_in_c(client):
    o, d = generate("uniform", 3000, seed=5)
    d[7] = 0  # one invalid ray
    t = client.build(o, d, invalid="separate")
    assert t.n_valid == len(t.perm) == 2999
    assert t.n_leaves == len(t.leaves) > 0
    bare = client.build(o, d, invalid="separate", want=())
    assert bare.n_leaves == 0 and bare.n_valid == 2999


def test_docs_names_import_from_raytree():
    for name in ("Client", "RaytreeError", "InvalidRequestError",
                 "RaytreeIOError", "ProtocolError", "Tree", "decode_tree",
                 "shm_out_bytes", "DEFAULT_SOCKET", "DEFAULT_TIMEOUT"):
        assert hasattr(raytree, name), name
        assert name in raytree.__all__, name
    assert raytree.shm_out_bytes(1000) >= 4 * 1000


def test_timeout_is_a_deadline(tmp_path):
    """A daemon that answers a byte every 0.2 s makes progress all the
    time; a 1 s timeout still ends the call about 1 s after its start."""
    path = str(tmp_path / "slow.sock")
    server = socketlib.socket(socketlib.AF_UNIX, socketlib.SOCK_STREAM)
    server.bind(path)
    server.listen(1)

    def trickle():
        conn, _ = server.accept()
        conn.recv(1 << 16)
        pong = raytree._client.HEADER.pack(raytree._client.MAGIC, 1, 9, 1, 0,
                                           0)
        for byte in pong[:-1]:  # never the whole header
            try:
                conn.sendall(bytes([byte]))
            except OSError:
                break
            time.sleep(0.2)
        conn.close()

    t = threading.Thread(target=trickle, daemon=True)
    t.start()
    with raytree.Client(socket=path, timeout=1.0) as c:
        t0 = time.monotonic()
        with pytest.raises(raytree.RaytreeIOError, match="timeout of 1.0 s"):
            c.ping()
        assert time.monotonic() - t0 < 2.5
    server.close()


def test_small_output_area_answered_inline(daemon, monkeypatch):
    """A shared-memory build whose tree does not fit its output area comes
    back inline, the same tree as an inline build's: never lost."""
    from raytree import _client
    monkeypatch.setattr(_client, "shm_out_bytes",
                        lambda n, *a, **k: 4 * n + 8)  # perm alone fits
    # Regions are at least 1 MiB: an answer of node bounds at leaf_size 1
    # for 20000 rays (about 2 MB) does not fit beside the rays.
    o, d = generate("uniform", 20000, seed=6)
    want = ("nodes", "leaves", "node_bounds")
    with raytree.Client(socket=daemon.socket, shm=True) as c:
        before = c.stats()["counters"]["shm_answered_inline"]
        t = c.build(o, d, leaf_size=1, want=want)
        assert c.stats()["counters"]["shm_answered_inline"] == before + 1
    with raytree.Client(socket=daemon.socket) as c:
        ref = c.build(o, d, leaf_size=1, want=want)
    assert np.array_equal(t.node_bounds, ref.node_bounds)
    for name in ("perm", "first", "count", "leaves", "cell"):
        assert np.array_equal(getattr(t, name), getattr(ref, name)), name


def test_shm_out_bytes_holds_every_answer(daemon):
    """The bound is the C client's, and a region sized by it takes the
    answer in place (type BUILD_SHM_RESPONSE: no inline fallback)."""
    o, d = generate("uniform", 30000, seed=7)
    assert raytree.shm_out_bytes(30000) >= 4 * 30000
    with raytree.Client(socket=daemon.socket, shm=True) as c:
        before = c.stats()["counters"]["shm_answered_inline"]
        t = c.build(o, d, leaf_size=1, want=("nodes", "leaves",
                                              "node_bounds"))
        assert c.stats()["counters"]["shm_answered_inline"] == before
    assert len(t.perm) == 30000
