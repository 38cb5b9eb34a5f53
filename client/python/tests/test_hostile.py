"""The Python client trusts nothing of an answer but what it can check:
each array's dtype, count and place, the size of the data section, and,
with leaf_order="index", that the leaves came in index order. Each refusal
is a ProtocolError and breaks the connection."""

import mmap
import os
import socket

import numpy as np
import pytest

import raytree
from raytree import _client
from raytree.cli import generate

import answers
from answers import encode, six_roots
from conftest import frame, read_request, wait_hangup


#: perm 0 .. 3, then zeros: the data the arrays below lie in.
DATA = np.arange(4, dtype="<u4").tobytes() + b"\0" * 48


def answer(arrays, n_rays=4, n_nodes=6, n_leaves=1, data=DATA,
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
    """A build against serve raises ProtocolError naming words and breaks
    the connection."""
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
        t = c.build(o, d, want=())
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
     "first holds 12 elements, expected 6"),
    ([("perm", "<u4", 0, 4), ("first", "<u4", 8, 6)], "overlap"),
    ([("perm", "<u4", 0, 4), ("perm", "<u4", 16, 4)], "comes twice"),
    ([("perm", "<u4", 56, 4)], "outside the data"),
    ([("perm", "<u4", 2, 4)], "outside the data"),  # misaligned
])
def test_bad_arrays_refused(fake, arrays, words):
    refused(fake, answer(arrays, n_nodes=0 if len(arrays) < 2 else 6,
                         n_leaves=0), words)


def test_unknown_array_skipped(fake):
    """An array of a name this client does not know, of any dtype, is no
    reason to refuse an answer; a plain one is kept in extra."""
    f = fake(answer([("perm", "<u4", 0, 4), ("future", "O", 16, 3),
                     ("later", "<u2", 16, 4)], n_nodes=0, n_leaves=0))
    o, d = generate("uniform", 4)
    with raytree.Client(socket=f.socket, timeout=5) as c:
        t = c.build(o, d, want=())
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
    """An answer of six roots, root 0 one leaf holding perm in the given
    order."""
    arrays = six_roots(len(perm))
    arrays["perm"] = np.asarray(perm, "<u4")
    meta, data = encode(arrays, len(perm))
    return serve_answer(meta, data)


def serve_answer(meta, data, data_len=None):
    """A server that answers one build with this BuildResponse."""
    def serve(conn):
        _, rid = read_request(conn)
        conn.sendall(answers.frame(_client.BUILD_RESPONSE, rid, meta, data,
                                   data_len))
        wait_hangup(conn)
    return serve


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


def read_fd(conn):
    """A REGISTER_REGION frame whole, and the memfd that came with it."""
    head, fds, _, _ = socket.recv_fds(conn, _client.HEADER.size, 1)
    while len(head) < _client.HEADER.size:
        head += conn.recv(_client.HEADER.size - len(head))
    _, _, mtype, rid, meta_len, _ = _client.HEADER.unpack(head)
    assert mtype == _client.REGISTER_REGION and len(fds) == 1
    while meta_len:
        meta_len -= len(conn.recv(meta_len))
    return rid, fds[0]


def shm_answer(arrays, region=7, write=b""):
    """A server that registers one region (as id 7) and answers one
    shared-memory build of 4 rays with these (name, dtype, offset, count)
    arrays, offsets counted from the region's start, after writing write
    at OUT in the region."""
    def serve(conn):
        rid, fd = read_fd(conn)
        with mmap.mmap(fd, 1 << 20) as mm:
            mm[OUT:OUT + len(write)] = write
        os.close(fd)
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
    f = fake(shm_answer([("perm", "<u4", OUT, 4)], write=DATA[:16]))
    o, d = generate("uniform", 4)
    with raytree.Client(socket=f.socket, timeout=5, shm=True) as c:
        t = c.build(o, d, want=())
        assert list(t.perm) == [0, 1, 2, 3]
        del t


@pytest.mark.parametrize("perm,words", [
    ([0, 1, 0xFFFFFFF0, 3], "perm[2] = 4294967280 is not a ray"),
    ([0, 1, 1, 3], "perm[2] = 1 repeats a ray"),
])
def test_nonsense_shm_answer_refused(fake, perm, words):
    """The region's bytes are checked like a socket answer's."""
    f = fake(shm_answer([("perm", "<u4", OUT, 4)],
                        write=np.asarray(perm, "<u4").tobytes()))
    o, d = generate("uniform", 4)
    with raytree.Client(socket=f.socket, timeout=5, shm=True) as c:
        with pytest.raises(raytree.ProtocolError) as e:
            c.build(o, d, want=())
        assert words in e.value.message
        with pytest.raises(raytree.RaytreeIOError):
            c.ping()


def test_error_frame_of_bytes_that_are_not_text(fake):
    """An Error whose code and message are not UTF-8 still raises a
    RaytreeError whose code and message are str."""
    def serve(conn):
        _, rid = read_request(conn)
        e = _client._schema.Error(code="BUSY", message="later")
        meta = e.SerializeToString().replace(b"BUSY", b"B\xffSY")
        conn.sendall(frame(_client.ERROR, rid, meta))
        wait_hangup(conn)
    f = fake(serve)
    o, d = generate("uniform", 4)
    with raytree.Client(socket=f.socket, timeout=5) as c:
        with pytest.raises(raytree.RaytreeError) as e:
            c.build(o, d)
        assert e.value.code == "B\ufffdSY" and e.value.message == "later"


def test_meta_without_required_fields_refused(fake):
    """A BuildResponse lacking its required counts is refused, whether or
    not the protobuf runtime's parser checks them."""
    r = _client._schema.BuildResponse(n_rays=4)
    refused(fake, serve_answer(r.SerializePartialToString(), b""),
            "lacks required fields")
