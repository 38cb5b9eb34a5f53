"""BuildResponse answers made by hand: a tree's arrays laid out the way
raytreed lays them out (docs/PROTOCOL.md section 4.2), for fake daemons to
send, and a Client over one end of a socket pair for answers that fit in
the socket's buffer."""

import socket as socketlib
import threading

import numpy as np

import raytree
from raytree import _client

ORDER = ("perm", "first", "count", "child_first", "child_count", "level",
         "cell", "leaves", "invalid", "node_bounds")


def arrays_of(t):
    """The arrays of a decoded Tree, by wire name (None: not there)."""
    out = {name: getattr(t, name, None) for name in ORDER}
    if t.node_bounds is not None:
        out["node_bounds"] = t.node_bounds.reshape(-1)
    if t.invalid is not None and not len(t.invalid):
        out["invalid"] = t.invalid
    return out


def encode(arrays, n_rays, n_nodes=None, n_leaves=None, depth=None,
           root_bounds=None, base=0, region=None, fields=None):
    """(meta, data) of a BuildResponse of these arrays (name -> numpy
    array, None for absent): each at a multiple of 8 from base, padded.
    The counts default to what the arrays say; fields overrides any."""
    arrays = {k: v for k, v in arrays.items() if v is not None}
    perm = arrays.get("perm", np.zeros(0, "<u4"))
    inv = arrays.get("invalid", np.zeros(0, "<u4"))
    if n_nodes is None:
        if "first" in arrays:
            n_nodes = len(arrays["first"])
        elif "node_bounds" in arrays:
            n_nodes = len(arrays["node_bounds"]) // 10
        else:
            n_nodes = 0
    if depth is None:
        depth = int(arrays["level"].max()) if n_nodes and "level" in \
            arrays else 0
    r = _client._schema.BuildResponse(
        n_rays=n_rays, n_valid=len(perm), n_nodes=n_nodes,
        n_leaves=len(arrays.get("leaves", ())) if n_leaves is None
        else n_leaves, n_invalid=len(inv), depth=depth)
    if region is not None:
        r.region = region
    rb = np.zeros(60, "<f4") if root_bounds is None else root_bounds
    r.root_bounds.extend(np.asarray(rb, "<f4").reshape(-1).tolist())
    t = r.timings.add()
    t.phase, t.seconds = "total", 0.001
    data = bytearray()
    for name in ORDER:
        if name not in arrays:
            continue
        dtype = _client.ARRAYS[name][0]
        a = np.ascontiguousarray(arrays[name], dtype)
        e = r.arrays.add()
        e.name, e.dtype, e.offset, e.count = name, dtype, base + len(data), \
            a.size
        data += a.tobytes()
        data += b"\0" * (-len(data) % 8)
    for k, v in (fields or {}).items():
        setattr(r, k, v)
    return r.SerializeToString(), bytes(data)


def six_roots(n, leaf_of=0):
    """A tree of n rays in one root leaf (root leaf_of), perm 0 .. n-1."""
    first = np.zeros(6, "<u4")
    first[leaf_of + 1:] = n
    count = np.zeros(6, "<u4")
    count[leaf_of] = n
    arrays = {"perm": np.arange(n, dtype="<u4"), "first": first,
              "count": count, "child_first": np.zeros(6, "<u4"),
              "child_count": np.zeros(6, "<u1"),
              "level": np.zeros(6, "<u1"),
              "cell": np.arange(6, dtype="<u8"),
              "leaves": np.array([leaf_of] if n else [], "<u4")}
    return arrays


def client_over(wire, timeout=5.0, **kw):
    """A Client whose daemon is one end of a socket pair that holds wire
    (whole frames, at most the socket's buffer) and then hangs up; a
    thread drops what the client sends."""
    a, b = socketlib.socketpair(socketlib.AF_UNIX, socketlib.SOCK_STREAM)
    b.sendall(wire)
    b.shutdown(socketlib.SHUT_WR)
    threading.Thread(target=_drain, args=(b,), daemon=True).start()
    c = raytree.Client._adopt(a, timeout=timeout, **kw)
    return c, b


def _drain(sock):
    """Reads and drops what the client sends, until it hangs up."""
    try:
        while sock.recv(1 << 16):
            pass
    except OSError:
        pass


def frame(mtype, rid, meta=b"", data=b"", data_len=None):
    return _client.HEADER.pack(
        _client.MAGIC, 1, mtype, rid, len(meta),
        len(data) if data_len is None else data_len) + meta + data
