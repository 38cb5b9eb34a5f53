"""The Python client never hands back another request's answer: 0-ray
batches work, request ids are checked, and a connection that failed in the
middle of a frame (a timeout, a daemon that hung up, a foreign answer)
refuses later calls instead of reading on. Errors are also the built-in
kinds."""

import signal
import time

import numpy as np
import pytest

import raytree
from raytree import _client
from raytree.cli import generate

from conftest import Daemon, frame, read_request, reference, wait_hangup
from test_client import assert_same_tree


def test_zero_rays_then_more(client):
    """The issue's first report: after a 0-ray batch, the next build of 500
    rays must answer those 500 rays."""
    empty = np.zeros((0, 3), np.float32)
    t = client.build(empty, empty)
    assert t.n_rays == 0 and len(t.perm) == 0 and len(t.leaves) == 0
    assert_same_tree(t, reference(empty, empty))
    o, d = generate("uniform", 500, seed=5)
    t = client.build(o, d)
    assert t.n_rays == 500
    assert_same_tree(t, reference(o, d))
    o2, d2 = generate("camera", 700, seed=6)
    assert_same_tree(client.build(o2, d2), reference(o2, d2))


def test_zero_rays_pipelined(client):
    empty = np.zeros((0, 3))
    o, d = generate("clustered", 300)
    client.send_build(empty, empty)
    client.send_build(o, d)
    assert client.in_flight == 2
    assert client.recv_tree().n_rays == 0
    assert client.recv_tree().n_rays == 300
    assert client.in_flight == 0


def test_stopped_daemon_times_out_and_never_answers_stale():
    """The issue's second report: with the daemon stopped, a call times
    out; when it runs again, the next call must not return the timed-out
    request's answer."""
    d = Daemon()
    try:
        o, d1 = generate("uniform", 400, seed=1)
        with raytree.Client(socket=d.socket, timeout=1.0) as c:
            c.ping()
            d.proc.send_signal(signal.SIGSTOP)
            t0 = time.monotonic()
            with pytest.raises(raytree.RaytreeIOError) as e:
                c.build(o, d1)
            assert 0.9 < time.monotonic() - t0 < 5
            assert e.value.code == "IO" and "timeout of 1.0 s" in e.value.message
            assert isinstance(e.value, OSError)
            d.proc.send_signal(signal.SIGCONT)
            time.sleep(0.5)  # the stale answer arrives now
            o2, d2 = generate("camera", 900, seed=2)
            with pytest.raises(raytree.RaytreeIOError) as e:
                c.build(o2, d2)
            assert "broke earlier" in e.value.message
        with raytree.Client(socket=d.socket) as c:  # reconnecting works
            assert_same_tree(c.build(o, d1), reference(o, d1))
    finally:
        d.proc.send_signal(signal.SIGCONT)
        assert d.stop() == 0
        d.close()


def test_default_timeout_bounds_a_silent_daemon(fake):
    def silent(conn):
        read_request(conn)
        wait_hangup(conn)
    f = fake(silent)
    c = raytree.Client(socket=f.socket, timeout=0.3)
    assert raytree.Client.__init__.__defaults__[-1] == raytree.DEFAULT_TIMEOUT
    assert raytree.DEFAULT_TIMEOUT == 30.0
    t0 = time.monotonic()
    with pytest.raises(OSError):
        c.ping()
    assert time.monotonic() - t0 < 2
    c.close()


def test_wrong_request_id_refused(fake):
    def foreign(conn):
        _, rid = read_request(conn)
        conn.sendall(frame(_client.PONG, rid + 7) * 2)
        wait_hangup(conn)
    f = fake(foreign)
    with raytree.Client(socket=f.socket, timeout=5) as c:
        with pytest.raises(raytree.ProtocolError) as e:
            c.ping()
        assert e.value.code == "PROTOCOL"
        assert "answer to request 8 came where the answer to request 1" in \
            e.value.message
        with pytest.raises(raytree.RaytreeIOError):
            c.ping()  # not the second foreign Pong


def test_hang_up_mid_frame_breaks(fake):
    def half(conn):
        _, rid = read_request(conn)
        whole = frame(_client.PONG, rid, b"\x0a\x02hi")
        conn.sendall(whole[:-2])
        conn.shutdown(socketlib_shut_wr())
        wait_hangup(conn)
    f = fake(half)
    with raytree.Client(socket=f.socket, timeout=5) as c:
        with pytest.raises(raytree.RaytreeIOError) as e:
            c.ping()
        assert "closed the connection" in e.value.message
        with pytest.raises(raytree.RaytreeIOError) as e:
            c.ping()
        assert "broke earlier" in e.value.message


def socketlib_shut_wr():
    import socket
    return socket.SHUT_WR


def test_refusal_keeps_the_connection(fake):
    """A refusal (a whole Error frame with the right id) is not a broken
    connection; a hostile length is."""
    def script(conn):
        _, rid = read_request(conn)
        e = _client._schema.Error(code="BUSY", message="queue full")
        conn.sendall(frame(_client.ERROR, rid, e.SerializeToString()))
        _, rid = read_request(conn)
        conn.sendall(frame(_client.PONG, rid))
        _, rid = read_request(conn)
        conn.sendall(_client.HEADER.pack(_client.MAGIC, 1, _client.PONG, rid,
                                         0xFFFFFFFF, 0))
        wait_hangup(conn)
    f = fake(script)
    with raytree.Client(socket=f.socket, timeout=5) as c:
        with pytest.raises(raytree.RaytreeError) as e:
            c.ping()
        assert e.value.code == "BUSY"
        assert not isinstance(e.value, (ValueError, OSError))
        assert c.ping() == b""
        t0 = time.monotonic()
        with pytest.raises(raytree.ProtocolError):
            c.ping()
        assert time.monotonic() - t0 < 2  # refused, not read
        with pytest.raises(raytree.RaytreeIOError):
            c.ping()


def test_errors_are_builtin_kinds(client, daemon):
    o, d = generate("uniform", 100)
    with pytest.raises(ValueError) as e:
        client.build(o, d, leaf_size=1.5)
    assert e.value.code == "INVALID_ARGUMENT" and "1.5" in e.value.message
    with pytest.raises(ValueError):
        client.build(o, d, max_depth=True)
    with pytest.raises(ValueError) as e:
        client.build(o, d, max_depth=12)  # the daemon's refusal
    assert e.value.code == "INVALID_ARGUMENT"
    d[3] = 0
    with pytest.raises(ValueError) as e:
        client.build(o, d)
    assert e.value.code == "INVALID_RAY"
    with pytest.raises(OSError) as e:
        raytree.Client(socket=daemon.socket + ".missing")
    assert e.value.code == "IO"
    # the connection is still good after each refusal
    o, d = generate("uniform", 100)
    assert_same_tree(client.build(o, d, leaf_size=np.int64(32)),
                     reference(o, d, leaf_size=32))


def test_want_one_name(client):
    o, d = generate("hemisphere", 2000)
    t = client.build(o, d, want="nodes")
    assert t.first is not None and t.leaves is None
    assert_same_tree(t, reference(o, d, want=("nodes",)))
    with pytest.raises(ValueError):
        client.build(o, d, want="colours")


def test_recv_without_request(client):
    with pytest.raises(ValueError):
        client.recv_tree()
    assert client.ping(b"x") == b"x"


def test_build_waits_for_pipelined_answers_first(client):
    o, d = generate("uniform", 200)
    client.send_build(o, d)
    with pytest.raises(ValueError) as e:
        client.build(o, d)  # would have got the first request's answer
    assert "1 builds are in flight" in e.value.message
    assert client.recv_tree().n_rays == 200
    assert client.build(o[:50], d[:50]).n_rays == 50


def test_one_timeout_for_a_whole_build(fake):
    """build() is one call: the answer gets what the send left of the
    timeout, not a fresh one."""
    def slow(conn):
        read_request(conn)
        wait_hangup(conn)
    f = fake(slow)
    o, d = generate("uniform", 10)
    with raytree.Client(socket=f.socket, timeout=0.5) as c:
        t0 = time.monotonic()
        with pytest.raises(OSError):
            c.build(o, d)
        assert time.monotonic() - t0 < 1.5


def test_answer_for_another_batch_refused(fake):
    """A tree whose ray count is not the request's is not its answer."""
    def other(conn):
        _, rid = read_request(conn)
        r = _client._schema.BuildResponse(n_rays=0, n_valid=0, n_nodes=0,
                                          n_leaves=0, n_invalid=0, depth=0)
        r.root_bounds.extend([0.0] * 60)
        conn.sendall(frame(_client.BUILD_RESPONSE, rid, r.SerializeToString()))
        wait_hangup(conn)
    f = fake(other)
    o, d = generate("uniform", 10)
    with raytree.Client(socket=f.socket, timeout=5) as c:
        with pytest.raises(raytree.ProtocolError) as e:
            c.build(o, d)
        assert "answer for 0 rays to a request of 10" in e.value.message
        with pytest.raises(OSError):
            c.ping()
