"""shm=True against the real daemon: the same trees as inline builds, the
arrays numpy views of the mapping that stay valid while they are alive,
and the refusals over TCP."""

import numpy as np
import pytest

import raytree
from raytree.cli import generate

from conftest import reference
from test_client import assert_same_tree


@pytest.mark.parametrize("want", [("nodes", "leaves"),
                                  ("nodes", "leaves", "node_bounds"),
                                  ()])
def test_shm_equals_reference(daemon, want):
    o, d = generate("hemisphere", 20000, 7)
    with raytree.Client(socket=daemon.socket, shm=True) as c:
        assert "shm" in c.info()["options"]
        t = c.build(o, d, leaf_size=8, want=want)
        ref = reference(o, d, leaf_size=8, want=want)
        assert_same_tree(t, ref)
        # The arrays are views of the region, not copies of a frame.
        assert not t.perm.flags.owndata
        assert c.stats()["counters"]["builds"] >= 1


def test_shm_views_stay_valid(daemon):
    o, d = generate("uniform", 30000, 3)
    o2, d2 = generate("camera", 5000, 4)
    with raytree.Client(socket=daemon.socket, shm=True) as c:
        t1 = c.build(o, d)
        keep = t1.perm[10:].copy(), t1.perm[10:]
        t2 = c.build(o2, d2)  # t1 is alive: it must not be overwritten
        assert np.array_equal(keep[0], keep[1])
        assert_same_tree(t1, reference(o, d))
        assert_same_tree(t2, reference(o2, d2))
        del t1, keep
        for _ in range(5):  # a freed region is reused: no new one each time
            assert c.build(o2, d2).n_rays == 5000
        assert len(c._regions) <= 2
        # Pipelined: every answer in order, all correct.
        ids = [c.send_build(o2, d2, leaf_size=4) for _ in range(3)]
        trees = [c.recv_tree() for _ in ids]
        for t in trees:
            assert_same_tree(t, reference(o2, d2, leaf_size=4))


def test_shm_refused_over_tcp(daemon):
    with pytest.raises(raytree.InvalidRequestError, match="Unix socket"):
        raytree.Client(host="127.0.0.1", port=daemon.port, shm=True)
