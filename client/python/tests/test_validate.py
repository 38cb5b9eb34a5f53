"""Every tree the client returns holds together (raytree._validate): an
answer whose arrays are well placed but whose values are nonsense (perm
values 0xFFFFFFF0, leaves naming node 2^31-1, first beyond perm, count
2^32-1, children out of range, a perm that repeats a ray, ...) is a
ProtocolError that breaks the connection, never a tree whose leaf_rays
hands out index 4294967280. Every answer of the real daemon, under every
option, still passes."""

import numpy as np
import pytest

import raytree
from raytree import _client, _validate
from raytree.cli import generate

from answers import arrays_of, client_over, encode, frame
from conftest import reference

N = 300
WANT = ("nodes", "leaves", "node_bounds")


@pytest.fixture(scope="module")
def tree():
    """A real tree of 300 rays, leaf_size 4: splits at several levels."""
    o, d = generate("clustered", N)
    t = reference(o, d, leaf_size=4, want=WANT)
    assert t.n_nodes > 40 and t.depth >= 3 and len(t.leaves) > 20
    return t


def served(meta, data, n=N, **kw):
    """The outcome of a build of n rays answered with (meta, data)."""
    c, peer = client_over(frame(_client.BUILD_RESPONSE, 1, meta, data))
    o, d = generate("clustered", n)
    try:
        return c.build(o, d, **kw), c
    except raytree.RaytreeError as e:
        return e, c
    finally:
        peer.close()


def refused(meta, data, words, n=N, **kw):
    got, c = served(meta, data, n, **kw)
    assert isinstance(got, raytree.ProtocolError), got
    assert words in got.message, got.message
    with pytest.raises(raytree.RaytreeIOError):  # broken
        c.ping()
    c.close()


def split_node(t):
    return int(np.flatnonzero(t.child_count[6:])[0]) + 6


def leaf_node(t):
    return int(t.leaves[len(t.leaves) // 2])


def set_(name, index, value):
    def mutate(a, t):
        a[name] = a[name].copy()
        a[name][index(t) if callable(index) else index] = value
    return mutate


def nan_bounds(a, t):
    a["node_bounds"] = a["node_bounds"].copy()
    a["node_bounds"][7] = np.nan


def swap_leaves(a, t):
    a["leaves"] = a["leaves"].copy()
    a["leaves"][[3, 4]] = a["leaves"][[4, 3]]


def drop(name):
    def mutate(a, t):
        a[name] = None
    return mutate


def drop_leaf(a, t):
    a["leaves"] = a["leaves"][1:]


def leaf_is_split(a, t):
    a["leaves"] = a["leaves"].copy()
    a["leaves"][0] = split_node(t)


def shift_child(a, t):
    """A child's range moved by one: still inside perm, out of its
    parent's tiling."""
    j = int(t.child_first[split_node(t)]) + 1
    a["first"] = a["first"].copy()
    a["first"][j] += 1


NONSENSE = [
    ("perm value 0xFFFFFFF0", set_("perm", 5, 0xFFFFFFF0),
     "perm[5] = 4294967280 is not a ray of the 300 sent"),
    ("perm repeats a ray", lambda a, t: set_("perm", 9, int(t.perm[8]))(a, t),
     "perm[9] = "),
    ("a leaf names node 2^31-1", set_("leaves", 2, 2**31 - 1),
     "leaf 2 names node 2147483647"),
    ("first beyond perm", set_("first", leaf_node, N + 7), "outside perm"),
    ("count 2^32-1", set_("count", leaf_node, 2**32 - 1), "outside perm"),
    ("children out of range", set_("child_first", split_node, 10**6),
     "children 1000000"),
    ("33 children", set_("child_count", split_node, 33), "children"),
    ("a leaf with a child", set_("child_count", leaf_node, 1), "children"),
    ("a child out of its parent's range", shift_child, "does not continue"),
    ("a child a level off", lambda a, t: set_(
        "level", t.n_nodes - 1, int(t.level[-1]) - 1)(a, t),
     "does not continue"),
    ("a child of another cell", set_("cell", lambda t: t.n_nodes - 1, 1 << 60),
     "cell"),
    ("a root of another cell", set_("cell", 3, 2), "root 3 is not"),
    ("leaves out of order", swap_leaves, "no non-empty leaf continuing"),
    ("a split node listed as leaf", leaf_is_split, "no non-empty leaf"),
    ("a leaf left out", drop_leaf, "no non-empty leaf continuing"),
    ("node bounds NaN", nan_bounds, "lo > hi or NaN"),
    ("node arrays in part", drop("cell"), "lacks some node arrays"),
    ("nodes asked for, none came", lambda a, t: [a.update({k: None}) for k in
                                                 ("first", "count",
                                                  "child_first",
                                                  "child_count", "level",
                                                  "cell")],
     "lacks the nodes asked for"),
]


@pytest.mark.parametrize("name,mutate,words", NONSENSE,
                         ids=[x[0] for x in NONSENSE])
def test_nonsense_tree_refused(tree, name, mutate, words):
    a = arrays_of(tree)
    a["invalid"] = None
    mutate(a, tree)
    meta, data = encode(a, N, n_nodes=tree.n_nodes, depth=tree.depth)
    refused(meta, data, words, want=WANT)


def test_yardstick_accepted(tree):
    """The same tree, re-encoded unchanged, is taken: the refusals above
    are the mutations'."""
    a = arrays_of(tree)
    a["invalid"] = None
    t, c = served(*encode(a, N, depth=tree.depth), want=WANT)
    assert isinstance(t, raytree.Tree), t
    assert np.array_equal(t.perm, tree.perm)
    assert np.array_equal(t.leaf_rays(3), tree.leaf_rays(3))
    c.close()


@pytest.mark.parametrize("fields,words", [
    ({"n_nodes": 2**32 - 1}, "n_nodes 4294967295"),
    ({"n_valid": N - 1}, "n_valid 299 + n_invalid 0 is not n_rays 300"),
    ({"n_invalid": 1}, "is not n_rays"),
    ({"n_leaves": N + 1}, "301 leaves for 300 valid rays"),
    ({"depth": 12}, "depth 12 is over max_depth 11"),
    ({"n_rays": N + 1}, "an answer for 301 rays to a request of 300"),
])
def test_nonsense_counts_refused(tree, fields, words):
    a = arrays_of(tree)
    a["invalid"] = None
    refused(*encode(a, N, depth=tree.depth, fields=fields), words, want=WANT)


def test_depth_over_the_request_refused(tree):
    a = arrays_of(tree)
    a["invalid"] = None
    refused(*encode(a, N, depth=tree.depth), "over max_depth 2", want=WANT,
            max_depth=2)


def test_invalid_rays_checked():
    """Under invalid="separate" perm and invalid together name every ray
    once, invalid ascending."""
    o, d = generate("uniform", 50)
    d[[3, 17, 40]] = 0
    t = reference(o, d, invalid="separate", leaf_size=8)
    assert list(t.invalid) == [3, 17, 40]
    good = arrays_of(t)
    got, c = served(*encode(good, 50, depth=t.depth), n=50,
                    invalid="separate")
    assert isinstance(got, raytree.Tree) and list(got.invalid) == [3, 17, 40]
    for invalid, words in (([3, 40, 17], "invalid[2] = 17"),
                           ([3, 17, 17], "invalid[2] = 17"),
                           ([3, 17, 50], "invalid[2] = 50")):
        a = dict(good, invalid=np.array(invalid, "<u4"))
        refused(*encode(a, 50, depth=t.depth), words, n=50,
                invalid="separate")
    a = dict(good, invalid=good["invalid"].copy())
    a["invalid"][1] = good["perm"][0]  # a ray both valid and invalid
    refused(*encode(a, 50, depth=t.depth), "perm", n=50, invalid="separate")
    refused(*encode(good, 50, depth=t.depth), "invalid rays listed under "
            "invalid='reject'", n=50)


OPTIONS = [
    dict(),
    dict(leaf_size=1, want=WANT),
    dict(leaf_size=1, max_depth=0, want=WANT),
    dict(leaf_size=7, leaf_order="index", want=WANT),
    dict(leaf_size=3, uv_bounds="full", want=("leaves",)),
    dict(want=("node_bounds",)),
    dict(want=()),
    dict(leaf_size=2, invalid="separate", want=WANT),
]


@pytest.mark.parametrize("shm", [False, True])
@pytest.mark.parametrize("opts", OPTIONS)
def test_real_answers_pass(daemon, opts, shm):
    """Every answer of raytreed passes: invalid rays, index order, node
    bounds, shared memory, 0 and 1 rays, depth 0."""
    with raytree.Client(socket=daemon.socket, shm=shm) as c:
        for n in (0, 1, 2, 3000):
            o, d = generate("hemisphere", n)
            if opts.get("invalid") == "separate" and n > 2:
                d[::97] = 0
            t = c.build(o, d, **opts)
            _validate.check_tree(t)
            assert len(t.perm) + len(t.invalid) == n
            if t.leaves is not None and t.first is not None and len(t.leaves):
                assert len(t.leaf_rays(len(t.leaves) - 1)) > 0
            del t


def test_validation_is_cheap(client, monkeypatch):
    """What the checks add to a round trip of 1M rays: builds with and
    without them, alternately, and the checks alone (printed with -s)."""
    import time
    o, d = generate("uniform", 1 << 20)
    client.build(o, d)  # warm
    check = _validate.check_tree
    trips = {True: [], False: []}
    for k in range(10):
        on = k % 2 == 0
        monkeypatch.setattr(_validate, "check_tree",
                            check if on else lambda t: None)
        t0 = time.perf_counter()
        t = client.build(o, d)
        trips[on].append(time.perf_counter() - t0)
    monkeypatch.setattr(_validate, "check_tree", check)
    alone = []
    for _ in range(5):
        t0 = time.perf_counter()
        check(t)
        alone.append(time.perf_counter() - t0)
    base, cost = min(trips[False]), min(alone)
    print(f"\nvalidation of a 1M-ray tree ({t.n_nodes} nodes, "
          f"{len(t.leaves)} leaves): {cost * 1e3:.1f} ms, "
          f"{100 * cost / base:.1f} % of a {base * 1e3:.1f} ms round trip "
          f"without them (fastest with them {min(trips[True]) * 1e3:.1f} "
          "ms)")
    # Loose: the machine is shared, and what this guards against is a
    # check gone quadratic or into a Python loop (seconds, not ms).
    assert cost < 0.3 * base
