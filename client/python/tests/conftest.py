"""Fixtures: the real raytreed on a socket in a fresh temporary directory
(started once for the session), and the reference builder behind
build/raytree-reference."""

import os
import shutil
import signal
import socket as socketlib
import subprocess
import tempfile
import threading
import time

import numpy as np
import pytest

import raytree
from raytree import _client

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
BUILD = os.environ.get("RAYTREE_BUILD", os.path.join(ROOT, "build"))


class Daemon:
    def __init__(self, *extra: str):
        self.dir = tempfile.mkdtemp(prefix="raytree-py-")
        self.socket = os.path.join(self.dir, "rt.sock")
        self.log = open(os.path.join(self.dir, "stderr"), "w+")
        self.proc = subprocess.Popen(
            [os.path.join(BUILD, "raytreed"), "--socket", self.socket,
             "--tcp", "127.0.0.1:0", *extra],
            stdout=self.log, stderr=self.log)
        deadline = time.time() + 120
        while time.time() < deadline:
            self.log.seek(0)
            text = self.log.read()
            if "raytreed: ready" in text:
                tcp = text.split(" tcp=")[1].split()[0]
                self.port = int(tcp.rsplit(":", 1)[1])
                return
            if self.proc.poll() is not None:
                raise RuntimeError("raytreed exited:\n" + text)
            time.sleep(0.01)
        raise RuntimeError("raytreed did not get ready")

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=60)

    def close(self) -> None:
        """Removes the temporary directory (after stop)."""
        self.log.close()
        shutil.rmtree(self.dir, ignore_errors=True)


@pytest.fixture(scope="session")
def daemon():
    d = Daemon("--queue-depth", "256")
    yield d
    assert d.stop() == 0
    assert not os.path.exists(d.socket)
    d.close()


@pytest.fixture
def client(daemon):
    with raytree.Client(socket=daemon.socket) as c:
        yield c


def reference(origins, directions, leaf_size=64, max_depth=11,
              uv_bounds="tight", invalid="reject", want=("nodes", "leaves"),
              leaf_order="key"):
    """The reference builder's tree, decoded like a daemon answer."""
    o = np.ascontiguousarray(np.asarray(origins, "<f4"))
    d = np.ascontiguousarray(np.asarray(directions, "<f4"))
    with tempfile.NamedTemporaryFile(suffix=".rays") as f:
        f.write(o.tobytes() + d.tobytes())
        f.flush()
        out = subprocess.run(
            [os.path.join(BUILD, "raytree-reference"), f.name,
             "--leaf-size", str(leaf_size), "--max-depth", str(max_depth),
             "--uv-bounds", uv_bounds, "--invalid", invalid,
             "--want", ",".join(want) or "none", "--leaf-order", leaf_order],
            check=True, capture_output=True).stdout
    magic, version, mtype, rid, meta_len, data_len = _client.HEADER.unpack(
        out[:24])
    meta = out[24:24 + meta_len]
    if mtype == _client.ERROR:
        e = raytree._client._schema.Error()
        e.ParseFromString(meta)
        raise raytree.RaytreeError(e.code, e.message)
    return raytree.decode_tree(meta, out[24 + meta_len:])


class Fake:
    """A fake daemon: a Unix socket in a fresh temporary directory whose
    first connection a thread serves with serve(conn)."""

    def __init__(self, serve):
        self.dir = tempfile.mkdtemp(prefix="raytree-fake-")
        self.socket = os.path.join(self.dir, "fake.sock")
        self._listener = socketlib.socket(socketlib.AF_UNIX,
                                          socketlib.SOCK_STREAM)
        self._listener.bind(self.socket)
        self._listener.listen(4)
        self._thread = threading.Thread(target=self._main, args=(serve,),
                                        daemon=True)
        self._thread.start()

    def _main(self, serve):
        conn, _ = self._listener.accept()
        with conn:
            try:
                serve(conn)
            except OSError:
                pass

    def close(self):
        self._thread.join(timeout=10)
        self._listener.close()
        os.unlink(self.socket)
        os.rmdir(self.dir)


def read_request(conn):
    """One whole request frame: (type, request id)."""
    head = b""
    while len(head) < _client.HEADER.size:
        got = conn.recv(_client.HEADER.size - len(head))
        if not got:
            raise OSError("client gone")
        head += got
    _, _, mtype, rid, meta_len, data_len = _client.HEADER.unpack(head)
    left = meta_len + data_len
    while left:
        got = conn.recv(min(left, 1 << 16))
        if not got:
            raise OSError("client gone")
        left -= len(got)
    return mtype, rid


def frame(mtype, rid, meta=b"", data=b""):
    return _client.HEADER.pack(_client.MAGIC, 1, mtype, rid, len(meta),
                               len(data)) + meta + data


def wait_hangup(conn):
    while conn.recv(4096):
        pass


@pytest.fixture
def fake():
    made = []

    def start(serve):
        f = Fake(serve)
        made.append(f)
        return f
    yield start
    for f in made:
        f.close()
