"""Fixtures: the real raytreed on a socket in a fresh temporary directory
(started once for the session), and the reference builder behind
build/raytree-reference."""

import os
import signal
import subprocess
import tempfile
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


@pytest.fixture(scope="session")
def daemon():
    d = Daemon("--queue-depth", "256")
    yield d
    assert d.stop() == 0
    assert not os.path.exists(d.socket)


@pytest.fixture
def client(daemon):
    with raytree.Client(socket=daemon.socket) as c:
        yield c


def reference(origins, directions, leaf_size=64, max_depth=11,
              uv_bounds="tight", invalid="reject", want=("nodes", "leaves")):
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
             "--want", ",".join(want) or "none"],
            check=True, capture_output=True).stdout
    magic, version, mtype, rid, meta_len, data_len = _client.HEADER.unpack(
        out[:24])
    meta = out[24:24 + meta_len]
    if mtype == _client.ERROR:
        e = raytree._client._schema.Error()
        e.ParseFromString(meta)
        raise raytree.RaytreeError(e.code, e.message)
    return raytree.decode_tree(meta, out[24 + meta_len:])
