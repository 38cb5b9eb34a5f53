"""What an answer may make the Python client allocate: no more than its
request bounds (its ray count), and no more than has arrived (the buffer
grows as bytes come). Every failure in the middle of an answer, a
MemoryError included, is a RaytreeError that breaks the connection, so the
next call never reads the rest of that answer as a header."""

import json
import os
import resource
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

import raytree
from raytree import _client

from answers import client_over, encode, frame, six_roots


def run_limited(script, limit_mb):
    """script's last stdout line as JSON, run in a fresh interpreter under
    an address-space limit of limit_mb."""
    def limit():
        b = limit_mb << 20
        resource.setrlimit(resource.RLIMIT_AS, (b, b))
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", script], capture_output=True,
                       text=True, timeout=120, preexec_fn=limit, env=env)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


PRELUDE = r'''
import json, socket, threading
import numpy as np
import raytree
from raytree import _client

def fake(n, meta, data_len, send_data):
    """A socket pair: the far end reads the build request of n rays,
    answers with meta and a header claiming data_len, then sends
    send_data bytes of zeros (or until the client hangs up)."""
    a, b = socket.socketpair()
    def serve():
        try:
            left = 24 + 64 + 24 * n
            got = b.recv(65536)
            head = _client.HEADER.unpack(got[:24])
            left = 24 + head[4] + head[5] - len(got)
            while left > 0:
                left -= len(b.recv(min(left, 1 << 20)))
            b.sendall(_client.HEADER.pack(_client.MAGIC, 1,
                      _client.BUILD_RESPONSE, head[3], len(meta), data_len)
                      + meta)
            chunk, sent = bytes(1 << 20), 0
            while sent < send_data:
                k = min(len(chunk), send_data - sent)
                b.sendall(chunk[:k])
                sent += k
        except OSError:
            pass
    t = threading.Thread(target=serve, daemon=True)
    t.start()
    return raytree.Client._adopt(a, timeout=30), t

def outcome(c, n):
    o = np.ones((n, 3), np.float32)
    try:
        c.build(o, o, leaf_size=1, want=("nodes", "leaves", "node_bounds"))
        got = "tree"
    except raytree.RaytreeError as e:
        got = f"{type(e).__name__} {e.code}: {e.message}"
    except BaseException as e:
        got = f"bare {type(e).__name__}: {e}"
    try:
        c.ping()
        after = "usable"
    except raytree.RaytreeIOError as e:
        after = "broken"
    except BaseException as e:
        after = f"{type(e).__name__}: {e}"
    rss = int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0])
    return {"got": got, "after": after, "max_rss_mb": rss / 1024}
'''


def test_meta_claiming_2_32_nodes_refused_before_allocation():
    """A ~1 KB meta claiming n_nodes = 2^32 - 1 with a 3 GiB data section,
    under a 330 MB address-space limit: refused at once, no allocation."""
    out = run_limited(PRELUDE + r'''
r = _client._schema.BuildResponse(n_rays=1000, n_valid=1000,
    n_nodes=2**32 - 1, n_leaves=1000, n_invalid=0, depth=11)
r.root_bounds.extend([0.0] * 60)
for name, (dtype, _, per) in _client.ARRAYS.items():
    a = r.arrays.add()
    a.name, a.dtype, a.offset, a.count = name, dtype, 0, 0
meta = r.SerializeToString()
c, t = fake(1000, meta, 3 << 30, 1 << 20)
print(json.dumps(outcome(c, 1000)))
''', 330)
    assert out["got"].startswith("ProtocolError PROTOCOL: n_nodes "
                                 "4294967295"), out
    assert out["after"] == "broken", out
    assert out["max_rss_mb"] < 200, out


def test_large_answer_out_of_memory_breaks_the_connection():
    """An answer of counts the request allows (400k rays, leaf_size 1)
    whose bytes keep coming past what a 330 MB address space holds: a
    RaytreeError OUT_OF_MEMORY, the connection broken, not a bare
    MemoryError with the data section read as the next header."""
    out = run_limited(PRELUDE + r'''
n = 400000
r = _client._schema.BuildResponse(n_rays=n, n_valid=n, n_nodes=6 + 11 * n,
    n_leaves=n, n_invalid=0, depth=11)
r.root_bounds.extend([0.0] * 60)
meta = r.SerializeToString()
claim = _client.max_data_bytes(meta)
c, t = fake(n, meta, claim, claim)
print(json.dumps(dict(outcome(c, n), claim=claim)))
''', 330)
    assert out["claim"] > 250 << 20
    assert out["got"].startswith("RaytreeError OUT_OF_MEMORY: out of "
                                 "memory"), out
    assert out["after"] == "broken", out


def test_buffer_grows_as_bytes_come():
    """A header claiming all that 20000 rays allow, followed by 1 KB: the
    client allocates what an honest answer takes, not the claim."""
    n = 20000
    meta, _ = encode({"perm": np.zeros(n, "<u4")}, n,
                     fields={"n_nodes": 6 + 11 * n, "depth": 11})
    claim = _client.max_data_bytes(meta)
    c, peer = client_over(frame(_client.BUILD_RESPONSE, 1, meta,
                                bytes(1024), data_len=claim))
    o = np.ones((n, 3), np.float32)
    tracemalloc.start()
    try:
        with pytest.raises(raytree.RaytreeIOError) as e:
            c.build(o, o)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
        peer.close()
    assert "closed the connection" in e.value.message
    assert claim > 4 << 20 and peak < claim / 4, (claim, peak)
    with pytest.raises(raytree.RaytreeIOError):
        c.ping()
    c.close()


def test_memory_error_mid_answer_is_a_raytree_error(monkeypatch):
    """A MemoryError while the data section is read (here: a bytearray
    that cannot be had) breaks the connection and comes as RaytreeError
    OUT_OF_MEMORY."""
    n = 4000
    meta, data = encode(six_roots(n), n)
    real = bytearray

    def scarce(*a):
        if a and isinstance(a[0], int) and a[0] > 4096:
            raise MemoryError
        return real(*a)
    monkeypatch.setattr(_client, "bytearray", scarce, raising=False)
    c, peer = client_over(frame(_client.BUILD_RESPONSE, 1, meta, data) +
                          frame(_client.PONG, 2))
    o = np.ones((n, 3), np.float32)
    with pytest.raises(raytree.RaytreeError) as e:
        c.build(o, o)
    assert e.value.code == "OUT_OF_MEMORY", e.value
    with pytest.raises(raytree.RaytreeIOError) as e:
        c.ping()
    assert "OUT_OF_MEMORY" in e.value.message
    monkeypatch.undo()
    c.close()
    peer.close()


def test_memory_error_before_sending_leaves_the_connection(monkeypatch):
    """Out of memory while a request is still being made: nothing was
    sent, the connection stays as it was."""
    n = 10
    meta, data = encode(six_roots(n), n)
    c, peer = client_over(frame(_client.PONG, 1) +
                          frame(_client.BUILD_RESPONSE, 2, meta, data))

    def no_memory(*a, **kw):
        raise MemoryError
    with monkeypatch.context() as m:
        m.setattr(_client, "_rays", no_memory)
        with pytest.raises(raytree.RaytreeError) as e:
            c.build(np.ones((n, 3)), np.ones((n, 3)))
    assert e.value.code == "OUT_OF_MEMORY"
    assert c.ping() == b""
    o = np.ones((n, 3), np.float32)
    assert len(c.build(o, o).perm) == n
    c.close()
    peer.close()
