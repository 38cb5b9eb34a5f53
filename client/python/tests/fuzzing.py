"""The Python client's answer decoder under mutated answers: the target
both test_fuzz.py (a few seconds, deterministic, in every pytest run) and
fuzz_answers.py (atheris, as long as one likes) drive.

The corpus (corpus/*.frame, with corpus/seeds.json naming the request
each answers) holds whole answer frames of raytree-reference; run this
file with RAYTREE_BUILD set to remake them:

    RAYTREE_BUILD=build python client/python/tests/fuzzing.py
"""

import json
import os
import random
import socket as socketlib
import subprocess
import sys
import tempfile

import numpy as np

import raytree
from raytree import _client, _validate

HERE = os.path.dirname(os.path.abspath(__file__))
CORPUS = os.path.join(HERE, "corpus")

#: name: (rays: distribution, n, rays made invalid (every k-th), options)
SEEDS = {
    "empty": ("uniform", 0, 0, {}),
    "one": ("uniform", 1, 0, {}),
    "nodes-bounds": ("clustered", 40, 0,
                     {"leaf_size": 4,
                      "want": ["nodes", "leaves", "node_bounds"]}),
    "separate-index": ("hemisphere", 60, 7,
                       {"leaf_size": 2, "invalid": "separate",
                        "leaf_order": "index"}),
    "leaves-only": ("uniform", 30, 0, {"leaf_size": 3, "want": ["leaves"]}),
    "bounds-only": ("uniform", 30, 0, {"leaf_size": 3,
                                       "want": ["node_bounds"]}),
    "shallow": ("camera", 100, 0, {"leaf_size": 8, "max_depth": 3,
                                   "uv_bounds": "full"}),
    "deep": ("directional", 50, 0, {"leaf_size": 1}),
    "refused": ("uniform", 20, 5, {}),  # an Error frame: INVALID_RAY
}


def rays(seed):
    from raytree.cli import generate
    dist, n, every, _ = SEEDS[seed]
    o, d = generate(dist, n)
    if every:
        d[::every] = 0
    return o, d


def options(seed):
    opts = dict(SEEDS[seed][3])
    if "want" in opts:
        opts["want"] = tuple(opts["want"])
    return opts


def make_corpus(build):
    """Writes corpus/NAME.frame for each seed from raytree-reference."""
    os.makedirs(CORPUS, exist_ok=True)
    for name in SEEDS:
        o, d = rays(name)
        opts = options(name)
        with tempfile.NamedTemporaryFile(suffix=".rays") as f:
            f.write(np.ascontiguousarray(o, "<f4").tobytes() +
                    np.ascontiguousarray(d, "<f4").tobytes())
            f.flush()
            out = subprocess.run(
                [os.path.join(build, "raytree-reference"), f.name,
                 "--leaf-size", str(opts.get("leaf_size", 64)),
                 "--max-depth", str(opts.get("max_depth", 11)),
                 "--uv-bounds", opts.get("uv_bounds", "tight"),
                 "--invalid", opts.get("invalid", "reject"),
                 "--want", ",".join(opts.get("want", ("nodes", "leaves")))
                 or "none",
                 "--leaf-order", opts.get("leaf_order", "key")],
                check=True, capture_output=True).stdout
        # The answer to a connection's first request: request id 1.
        head = list(_client.HEADER.unpack(out[:24]))
        head[3] = 1
        with open(os.path.join(CORPUS, name + ".frame"), "wb") as f:
            f.write(_client.HEADER.pack(*head) + out[24:])


def load_corpus():
    """{name: frame bytes}."""
    out = {}
    for name in SEEDS:
        with open(os.path.join(CORPUS, name + ".frame"), "rb") as f:
            out[name] = f.read()
    return out


class Unexpected(AssertionError):
    """The decoder did something other than a good tree or RaytreeError."""


def check_outcome(seed, wire, o, d):
    """Feeds wire to a Client as the answer to seed's build: it must give
    a tree that passes validation (every leaf's rays inside the batch) or
    raise RaytreeError; anything else raises Unexpected. Then decodes the
    frame's meta and data with decode_tree directly, to the same rule.
    Returns "tree" or the error's code."""
    a, b = socketlib.socketpair(socketlib.AF_UNIX, socketlib.SOCK_STREAM)
    try:
        b.sendall(wire)
        b.shutdown(socketlib.SHUT_WR)
        c = raytree.Client._adopt(a, timeout=2)
        try:
            t = c.build(o, d, **options(seed))
        except raytree.RaytreeError as e:
            if not isinstance(e.code, str) or not isinstance(e.message, str):
                raise Unexpected(f"an error of code {e.code!r}, message "
                                 f"{e.message!r}: not text") from e
            got = e.code if e.code in ("PROTOCOL", "IO", "OUT_OF_MEMORY") \
                else "refused"
        except Exception as e:
            raise Unexpected(f"build raised {type(e).__name__}: {e}") from e
        else:
            _accepted(t, len(o))
            got = "tree"
        finally:
            c.close()
    finally:
        b.close()
    _decode_alone(wire)
    return got


def _accepted(t, n):
    try:
        _validate.check_tree(t)
    except raytree.RaytreeError as e:
        raise Unexpected(f"a tree was returned that fails validation: "
                         f"{e}") from e
    if t.n_rays != n:
        raise Unexpected(f"a tree of {t.n_rays} rays for {n}")
    if t.leaves is not None and t.first is not None:
        for leaf in range(len(t.leaves)):
            r = t.leaf_rays(leaf)
            if len(r) and int(r.max()) >= n:
                raise Unexpected(f"leaf {leaf} names ray {int(r.max())}")


def _decode_alone(wire):
    if len(wire) < 24:
        return
    _, _, mtype, _, meta_len, _ = _client.HEADER.unpack(wire[:24])
    if mtype != _client.BUILD_RESPONSE:
        return
    meta, data = wire[24:24 + meta_len], wire[24 + meta_len:]
    try:
        t = raytree.decode_tree(meta, data)
    except raytree.RaytreeError:
        return
    except Exception as e:
        raise Unexpected(f"decode_tree raised {type(e).__name__}: "
                         f"{e}") from e
    _accepted(t, t.n_rays)


# -- mutations -----------------------------------------------------------
INTERESTING = [0, 1, 2, 5, 6, 7, 8, 31, 32, 33, 255, 256, 2**31 - 1, 2**31,
               2**32 - 16, 2**32 - 1]
_COUNTS = ("n_rays", "n_valid", "n_nodes", "n_leaves", "n_invalid", "depth")


def _flip(rng, w):
    w = bytearray(w)
    for _ in range(rng.randint(1, 8)):
        w[rng.randrange(len(w))] ^= rng.randint(1, 255)
    return bytes(w)


def _truncate(rng, w):
    return w[:rng.randrange(len(w))]


def _lengths(rng, w):
    head = list(_client.HEADER.unpack(w[:24]))
    k = rng.choice((4, 5))
    choices = [0, head[k] - 1, head[k] + 1, head[k] + 8, head[k] * 2,
               2**32 - 1, rng.randrange(2**16)]
    if k == 5:
        choices += [2**63, 3 << 30]
    head[k] = max(0, rng.choice(choices)) % (2**32 if k == 4 else 2**64)
    return _client.HEADER.pack(*head) + w[24:]


def _split(w):
    _, _, mtype, _, meta_len, _ = _client.HEADER.unpack(w[:24])
    return w[:24], w[24:24 + meta_len], w[24 + meta_len:]


def _rejoin(head, meta, data):
    h = list(_client.HEADER.unpack(head))
    h[4], h[5] = len(meta), len(data)
    return _client.HEADER.pack(*h) + meta + data


def _meta_field(rng, w):
    """A count, or an array's offset, count, dtype or name, changed."""
    head, meta, data = _split(w)
    r = _client._schema.BuildResponse()
    try:
        r.ParseFromString(meta)
    except Exception:
        return _flip(rng, w)
    if r.arrays and rng.random() < 0.5:
        a = rng.choice(r.arrays)
        what = rng.choice(("offset", "count", "dtype", "name", "drop",
                           "twice"))
        if what in ("offset", "count"):
            v = getattr(a, what)
            setattr(a, what, rng.choice([v + 4, v - 4, v + 8, v * 2, 0,
                                         2**40, 2**64 - 1]) % 2**64)
        elif what == "dtype":
            a.dtype = rng.choice(("<u4", "<u8", "<u1", "<f4", ">u4", "O"))
        elif what == "name":
            a.name = rng.choice(list(_client.ARRAYS) + ["future"])
        elif what == "drop":
            r.arrays.remove(a)
        else:
            r.arrays.add().CopyFrom(a)
    else:
        f = rng.choice(_COUNTS)
        v = getattr(r, f)
        setattr(r, f, rng.choice(INTERESTING + [v + 1, max(v - 1, 0)]))
    return _rejoin(head, r.SerializePartialToString(), data)


def _data_value(rng, w):
    """A 32-bit value inside the data section set to an edge."""
    head, meta, data = _split(w)
    if len(data) < 4:
        return _flip(rng, w)
    data = bytearray(data)
    at = rng.randrange(len(data) // 4) * 4
    data[at:at + 4] = rng.choice(INTERESTING).to_bytes(4, "little")
    return head + meta + bytes(data)


MUTATIONS = (_flip, _truncate, _lengths, _meta_field, _meta_field,
             _data_value, _data_value)


def mutate(rng, wire):
    """wire with 1 to 3 mutations."""
    for _ in range(rng.choice((1, 1, 1, 2, 3))):
        if len(wire) < 24:
            break
        wire = rng.choice(MUTATIONS)(rng, wire)
    return wire


if __name__ == "__main__":
    make_corpus(os.environ.get("RAYTREE_BUILD",
                               os.path.join(HERE, "..", "..", "..", "build")))
    print(f"wrote {len(SEEDS)} frames to {CORPUS}", file=sys.stderr)
