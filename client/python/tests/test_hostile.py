"""The Python client trusts nothing of an answer but what it can check:
each array's dtype, count and place, the size of the data section, and,
with leaf_order="index", that the leaves came in index order. Each refusal
is a ProtocolError and breaks the connection."""

import numpy as np
import pytest

import raytree
from raytree import _client
from raytree.cli import generate

from conftest import frame, read_request, wait_hangup


def answer(arrays, n_rays=4, n_nodes=1, n_leaves=1, data=b"\0" * 64,
           data_len=None):
    """A server that answers one build with a BuildResponse of these
    (name, dtype, offset, count) arrays over data (of length data_len as
    the header claims it, when given)."""
    def serve(conn):
        _, rid = read_request(conn)
        r = _client._schema.BuildResponse(
            n_rays=n_rays, n_valid=n_rays, n_nodes=n_nodes,
            n_leaves=n_leaves, n_invalid=0, depth=1)
        r.root_bounds.extend([0.0] * 60)
        for name, dtype, offset, count in arrays:
            a = r.arrays.add()
            a.name, a.dtype, a.offset, a.count = name, dtype, offset, count
        meta = r.SerializeToString()
        claimed = len(data) if data_len is None else data_len
        head = _client.HEADER.pack(_client.MAGIC, 1, _client.BUILD_RESPONSE,
                                   rid, len(meta), claimed) + meta
        conn.sendall(head + data)
        wait_hangup(conn)
    return serve


def refused(fake, serve, words, n=4, **kw):
    f = fake(serve)
    o, d = generate("uniform", n)
    with raytree.Client(socket=f.socket, timeout=5) as c:
        with pytest.raises(raytree.ProtocolError) as e:
            c.build(o, d, **kw)
        assert words in e.value.message
        with pytest.raises(raytree.RaytreeIOError):  # broken
            c.ping()


def test_sane_answer_accepted(fake):
    """The yardstick for the refusals below: the same server, honest."""
    f = fake(answer([("perm", "<u4", 0, 4)], n_nodes=0, n_leaves=0))
    o, d = generate("uniform", 4)
    with raytree.Client(socket=f.socket, timeout=5) as c:
        t = c.build(o, d)
        assert t.perm.dtype == np.dtype("<u4") and len(t.perm) == 4


@pytest.mark.parametrize("arrays,words", [
    ([("perm", "<u4", 0, 1)], "perm holds 1 elements, expected 4"),
    ([("perm", "<f4", 0, 4)], "perm has dtype '<f4'"),
    ([("perm", ">u8", 0, 4)], "perm has dtype '>u8'"),
    ([("perm", "O", 0, 4)], "perm has dtype 'O'"),
    ([("perm", "V0", 0, 4)], "perm has dtype 'V0'"),
    ([("perm", "zz", 0, 4)], "perm has dtype 'zz'"),
    ([], "lacks array perm"),
    ([("perm", "<u4", 0, 4), ("first", "<u4", 16, 12)],
     "first holds 12 elements, expected 1"),
    ([("perm", "<u4", 0, 4), ("first", "<u4", 8, 1)], "overlap"),
    ([("perm", "<u4", 0, 4), ("perm", "<u4", 16, 4)], "comes twice"),
    ([("perm", "<u4", 56, 4)], "outside the data"),
    ([("perm", "<u4", 2, 4)], "outside the data"),  # misaligned
])
def test_bad_arrays_refused(fake, arrays, words):
    refused(fake, answer(arrays, n_nodes=0 if len(arrays) < 2 else 1,
                         n_leaves=0), words)


def test_unknown_array_skipped(fake):
    """An array of a name this client does not know, of any dtype, is no
    reason to refuse an answer; a plain one is kept in extra."""
    f = fake(answer([("perm", "<u4", 0, 4), ("future", "O", 16, 3),
                     ("later", "<u2", 16, 4)], n_nodes=0, n_leaves=0))
    o, d = generate("uniform", 4)
    with raytree.Client(socket=f.socket, timeout=5) as c:
        t = c.build(o, d)
        assert len(t.perm) == 4 and "future" not in t.extra
        assert t.extra["later"].dtype == np.dtype("<u2")
        assert c.in_flight == 0


@pytest.mark.parametrize("claimed", [1 << 62, 6 << 30, 4 * 4 + 8 + 4097])
def test_huge_data_len_refused_before_allocation(fake, claimed):
    """The counts bound the data section: a header claiming more is refused
    before a byte of it is allocated (no MemoryError, no 6 GiB buffer)."""
    refused(fake, answer([("perm", "<u4", 0, 4)], n_nodes=0, n_leaves=0,
                         data=b"", data_len=claimed), "bytes of data")


def test_undecodable_meta_refused(fake):
    def serve(conn):
        _, rid = read_request(conn)
        conn.sendall(frame(_client.BUILD_RESPONSE, rid, b"\xff\xff\xff"))
        wait_hangup(conn)
    refused(fake, serve, "cannot decode a BuildResponse")


def one_leaf(perm):
    """An answer of one leaf (the root) holding perm in the given order."""
    n = len(perm)
    data = (np.asarray(perm, "<u4").tobytes() + b"\0" * (-4 * n % 8) +
            np.asarray([0, n, 0], "<u4").tobytes() + b"\0" * 4 +
            bytes([0, 0]) + b"\0" * 6 + np.zeros(1, "<u8").tobytes() +
            np.zeros(1, "<u4").tobytes())
    at = (4 * n + 7) // 8 * 8
    arrays = [("perm", "<u4", 0, n), ("first", "<u4", at, 1),
              ("count", "<u4", at + 4, 1), ("child_first", "<u4", at + 8, 1),
              ("child_count", "<u1", at + 16, 1), ("level", "<u1", at + 17, 1),
              ("cell", "<u8", at + 24, 1), ("leaves", "<u4", at + 32, 1)]
    return answer(arrays, n_rays=n, n_nodes=1, n_leaves=1, data=data)


def test_index_order_ignored_by_daemon_refused(fake):
    """A daemon without leaf_order ignores field 8 and answers in key
    order: with leaf_order="index" that is a ProtocolError, not a tree."""
    refused(fake, one_leaf([2, 0, 3, 1]), "does not know leaf_order",
            leaf_order="index")


def test_index_order_answer_accepted(fake):
    f = fake(one_leaf([0, 1, 2, 3]))
    o, d = generate("uniform", 4)
    with raytree.Client(socket=f.socket, timeout=5) as c:
        t = c.build(o, d, leaf_order="index")
        assert list(t.leaf_rays(0)) == [0, 1, 2, 3]


def test_key_order_answer_not_checked(fake):
    """leaf_order="key" asks for no index order: the same answer is fine."""
    f = fake(one_leaf([2, 0, 3, 1]))
    o, d = generate("uniform", 4)
    with raytree.Client(socket=f.socket, timeout=5) as c:
        assert list(c.build(o, d).leaf_rays(0)) == [2, 0, 3, 1]


def test_index_order_real_daemon(client):
    """The real daemon knows leaf_order: many leaves pass the check."""
    o, d = generate("uniform", 5000)
    t = client.build(o, d, leaf_size=16, leaf_order="index")
    assert len(t.leaves) > 10
    assert _client._in_index_order(t)


def shm_answer(arrays, region=7):
    """A server that registers one region (as id 7) and answers one
    shared-memory build of 4 rays with these (name, dtype, offset, count)
    arrays, offsets counted from the region's start."""
    def serve(conn):
        mtype, rid = read_request(conn)  # the descriptor is dropped
        assert mtype == _client.REGISTER_REGION
        m = _client._schema.Region(region=7, size=1 << 20)
        conn.sendall(frame(_client.REGION, rid, m.SerializeToString()))
        mtype, rid = read_request(conn)
        assert mtype == _client.BUILD_SHM_REQUEST
        r = _client._schema.BuildResponse(
            n_rays=4, n_valid=4, n_nodes=0, n_leaves=0, n_invalid=0, depth=0,
            region=region)
        r.root_bounds.extend([0.0] * 60)
        for name, dtype, offset, count in arrays:
            a = r.arrays.add()
            a.name, a.dtype, a.offset, a.count = name, dtype, offset, count
        conn.sendall(frame(_client.BUILD_SHM_RESPONSE, rid,
                           r.SerializeToString()))
        wait_hangup(conn)
    return serve


OUT = 128  # _align64(24 * 4): where the output area of 4 rays begins


@pytest.mark.parametrize("arrays,region,words", [
    ([("perm", "<u4", 0, 4)], 7, "outside the data"),  # in the rays
    ([("perm", "<u4", (1 << 20) - 8, 4)], 7, "outside the data"),
    ([("perm", "<u4", 1 << 40, 4)], 7, "outside the data"),
    ([("perm", "<u4", OUT, 9)], 7, "perm holds 9 elements"),
    ([("perm", "<f4", OUT, 4)], 7, "perm has dtype '<f4'"),
    ([], 7, "lacks array perm"),
    ([("perm", "<u4", OUT, 4)], 8, "another region"),
])
def test_bad_shm_answer_refused(fake, arrays, region, words):
    f = fake(shm_answer(arrays, region))
    o, d = generate("uniform", 4)
    with raytree.Client(socket=f.socket, timeout=5, shm=True) as c:
        with pytest.raises(raytree.ProtocolError) as e:
            c.build(o, d)
        assert words in e.value.message
        with pytest.raises(raytree.RaytreeIOError):
            c.ping()


def test_sane_shm_answer_accepted(fake):
    f = fake(shm_answer([("perm", "<u4", OUT, 4)]))
    o, d = generate("uniform", 4)
    with raytree.Client(socket=f.socket, timeout=5, shm=True) as c:
        t = c.build(o, d)
        assert len(t.perm) == 4
        del t
