"""The raytree client: frames (docs/PROTOCOL.md) over a Unix socket or TCP."""

from __future__ import annotations

import socket as _socket
import struct
from dataclasses import dataclass, field
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from . import _schema

MAGIC = b"RTRE"
PROTOCOL_VERSION = 1
HEADER = struct.Struct("<4sHHIIQ")  # magic, version, type, id, meta, data
BUILD_REQUEST, BUILD_RESPONSE, ERROR = 1, 2, 3
INFO_REQUEST, INFO, STATS_REQUEST, STATS, PING, PONG = 4, 5, 6, 7, 8, 9

_WANTS = ("nodes", "leaves", "node_bounds")
_NODE_ARRAYS = ("first", "count", "child_first", "child_count", "level", "cell")


class RaytreeError(Exception):
    """A refused request or a failed connection.

    ``code`` is the daemon's short upper-case name (INVALID_RAY, TOO_LARGE,
    INVALID_ARGUMENT, BUSY, DEVICE_ERROR, SHUTTING_DOWN, PROTOCOL, ...), or
    IO when the connection failed; ``message`` says what to change.
    """

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


@dataclass
class Tree:
    """The 5D ray tree of SPEC section 8, as numpy arrays.

    Arrays not asked for are None; ``invalid`` is empty unless
    invalid="separate". Arrays view the received bytes without copying.
    """

    perm: np.ndarray
    first: Optional[np.ndarray]
    count: Optional[np.ndarray]
    child_first: Optional[np.ndarray]
    child_count: Optional[np.ndarray]
    level: Optional[np.ndarray]
    cell: Optional[np.ndarray]
    leaves: Optional[np.ndarray]
    invalid: np.ndarray
    root_bounds: np.ndarray  # (6, 2, 5): face, lo/hi, dimension
    node_bounds: Optional[np.ndarray]  # (n_nodes, 2, 5) or None
    timings: Dict[str, float]  # seconds per phase
    n_rays: int = 0
    n_nodes: int = 0
    depth: int = 0
    extra: Dict[str, np.ndarray] = field(default_factory=dict)

    def leaf_rays(self, leaf: int) -> np.ndarray:
        """The ray indices of leaf number ``leaf`` (an index into leaves)."""
        if self.leaves is None or self.first is None or self.count is None:
            raise RaytreeError("INVALID_ARGUMENT",
                               "leaf_rays needs want=('nodes', 'leaves')")
        node = int(self.leaves[leaf])
        start = int(self.first[node])
        return self.perm[start:start + int(self.count[node])]


def decode_tree(meta: bytes, data: Any) -> Tree:
    """A Tree from a BuildResponse's meta bytes and data section."""
    r = _schema.BuildResponse()
    r.ParseFromString(bytes(meta))
    buf = memoryview(data)
    arrays: Dict[str, np.ndarray] = {}
    for a in r.arrays:
        dtype = np.dtype(a.dtype)
        if a.offset + a.count * dtype.itemsize > len(buf):
            raise RaytreeError("PROTOCOL",
                               f"array {a.name} lies outside the data")
        arrays[a.name] = np.frombuffer(buf, dtype=dtype, count=a.count,
                                       offset=a.offset)
    nb = arrays.pop("node_bounds", None)
    known = {"perm", "leaves", "invalid", *_NODE_ARRAYS}
    return Tree(
        perm=arrays.pop("perm", np.zeros(0, np.uint32)),
        **{k: arrays.pop(k, None) for k in _NODE_ARRAYS},
        leaves=arrays.pop("leaves", None),
        invalid=arrays.pop("invalid", np.zeros(0, np.uint32)),
        root_bounds=np.array(r.root_bounds, dtype=np.float32).reshape(6, 2, 5),
        node_bounds=None if nb is None else nb.reshape(-1, 2, 5),
        timings={t.phase: t.seconds for t in r.timings},
        n_rays=r.n_rays,
        n_nodes=r.n_nodes,
        depth=r.depth,
        extra={k: v for k, v in arrays.items() if k not in known},
    )


def _rays(name: str, a: Any) -> np.ndarray:
    arr = np.ascontiguousarray(np.asarray(a, dtype="<f4"))
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise RaytreeError("INVALID_ARGUMENT",
                           f"{name} must have shape (n, 3), got {arr.shape}")
    return arr


class Client:
    """A connection to raytreed.

        with raytree.Client(socket="/run/raytree.sock") as c:   # or host=, port=
            t = c.build(origins, directions, leaf_size=64)

    Not thread-safe: one connection, used by one thread at a time. Several
    requests can be in flight with send_build() and recv_tree(): answers come
    in request order.
    """

    def __init__(self, socket: Optional[str] = None, host: Optional[str] = None,
                 port: Optional[int] = None, timeout: Optional[float] = None):
        if (socket is None) == (host is None):
            raise RaytreeError("INVALID_ARGUMENT",
                               "give socket=PATH or host=..., port=...")
        try:
            if socket is not None:
                self._sock = _socket.socket(_socket.AF_UNIX,
                                            _socket.SOCK_STREAM)
                self._sock.settimeout(timeout)
                self._sock.connect(socket)
            else:
                if port is None:
                    raise RaytreeError("INVALID_ARGUMENT",
                                       "host= needs port=")
                self._sock = _socket.create_connection((host, port), timeout)
                self._sock.setsockopt(_socket.IPPROTO_TCP,
                                      _socket.TCP_NODELAY, 1)
        except OSError as e:
            raise RaytreeError("IO", f"cannot connect to raytreed at "
                               f"{socket or f'{host}:{port}'}: {e}") from e
        self._next_id = 1

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self._sock.close()

    # -- frames ----------------------------------------------------------
    def _send(self, mtype: int, meta: bytes = b"",
              data: Sequence[Any] = ()) -> int:
        rid = self._next_id
        self._next_id = (self._next_id + 1) & 0xFFFFFFFF
        data_len = sum(memoryview(d).nbytes for d in data)
        try:
            self._sock.sendall(HEADER.pack(MAGIC, PROTOCOL_VERSION, mtype, rid,
                                           len(meta), data_len) + meta)
            for d in data:
                self._sock.sendall(memoryview(d).cast("B"))
        except OSError as e:
            raise RaytreeError("IO", f"sending to raytreed: {e}") from e
        return rid

    def _recv_exact(self, n: int) -> bytearray:
        buf = bytearray(n)
        view = memoryview(buf)
        got = 0
        try:
            while got < n:
                k = self._sock.recv_into(view[got:], n - got)
                if k == 0:
                    raise RaytreeError("IO", "raytreed closed the connection")
                got += k
        except OSError as e:
            raise RaytreeError("IO", f"reading from raytreed: {e}") from e
        return buf

    def _recv(self) -> Tuple[int, int, bytearray, bytearray]:
        magic, version, mtype, rid, meta_len, data_len = HEADER.unpack(
            self._recv_exact(HEADER.size))
        if magic != MAGIC or version != PROTOCOL_VERSION:
            raise RaytreeError("PROTOCOL", f"bad frame from raytreed: magic "
                               f"{magic!r}, version {version}")
        meta = self._recv_exact(meta_len)
        data = self._recv_exact(data_len)
        if mtype == ERROR:
            e = _schema.Error()
            e.ParseFromString(bytes(meta))
            raise RaytreeError(e.code, e.message)
        return mtype, rid, meta, data

    # -- requests --------------------------------------------------------
    def send_build(self, origins: Any, directions: Any, leaf_size: int = 64,
                   max_depth: int = 11, uv_bounds: str = "tight",
                   invalid: str = "reject",
                   want: Iterable[str] = ("nodes", "leaves")) -> int:
        """Sends one build request; returns its request id."""
        o, d = _rays("origins", origins), _rays("directions", directions)
        if o.shape != d.shape:
            raise RaytreeError("INVALID_ARGUMENT",
                               f"origins {o.shape} and directions {d.shape} "
                               "must have the same shape")
        if uv_bounds not in ("tight", "full"):
            raise RaytreeError("INVALID_ARGUMENT", "uv_bounds must be "
                               f"'tight' or 'full', got {uv_bounds!r}")
        if invalid not in ("reject", "separate"):
            raise RaytreeError("INVALID_ARGUMENT", "invalid must be "
                               f"'reject' or 'separate', got {invalid!r}")
        want = tuple(want)
        for w in want:
            if w not in _WANTS:
                raise RaytreeError("INVALID_ARGUMENT", "want may hold "
                                   f"{', '.join(_WANTS)}; got {w!r}")
        if not (0 <= int(leaf_size) < 2**32 and 0 <= int(max_depth) < 2**32):
            raise RaytreeError("INVALID_ARGUMENT",
                               "leaf_size and max_depth must be unsigned "
                               "32-bit numbers")
        req = _schema.BuildRequest(n_rays=o.shape[0])
        opt = req.options
        opt.leaf_size = int(leaf_size)
        opt.max_depth = int(max_depth)
        opt.uv_bounds = 1 if uv_bounds == "full" else 0
        opt.invalid = 1 if invalid == "separate" else 0
        opt.want_nodes = "nodes" in want
        opt.want_leaves = "leaves" in want
        opt.want_node_bounds = "node_bounds" in want
        return self._send(BUILD_REQUEST, req.SerializeToString(), (o, d))

    def recv_tree(self) -> Tree:
        """Receives the next answer, in request order."""
        mtype, _, meta, data = self._recv()
        if mtype != BUILD_RESPONSE:
            raise RaytreeError("PROTOCOL",
                               f"expected a BuildResponse, got type {mtype}")
        return decode_tree(meta, data)

    def build(self, origins: Any, directions: Any, leaf_size: int = 64,
              max_depth: int = 11, uv_bounds: str = "tight",
              invalid: str = "reject",
              want: Iterable[str] = ("nodes", "leaves")) -> Tree:
        """Classifies one batch: origins and directions, shape (n, 3)."""
        self.send_build(origins, directions, leaf_size, max_depth, uv_bounds,
                        invalid, want)
        return self.recv_tree()

    def ping(self, payload: bytes = b"") -> bytes:
        """A round trip with no work; returns the echoed payload."""
        p = _schema.Ping(payload=payload) if payload else _schema.Ping()
        self._send(PING, p.SerializeToString())
        mtype, _, meta, _ = self._recv()
        if mtype != PONG:
            raise RaytreeError("PROTOCOL", f"expected PONG, got type {mtype}")
        got = _schema.Ping()
        got.ParseFromString(bytes(meta))
        return got.payload

    def info(self) -> Dict[str, Any]:
        """The daemon's version, device, limits and options."""
        self._send(INFO_REQUEST)
        _, _, meta, _ = self._recv()
        m = _schema.Info()
        m.ParseFromString(bytes(meta))
        return {"version": m.version, "protocol_version": m.protocol_version,
                "device_name": m.device_name, "device_type": m.device_type,
                "limits": {x.name: x.value for x in m.limits},
                "options": list(m.options)}

    def stats(self) -> Dict[str, Any]:
        """The daemon's counters, queue depth and latency histogram."""
        self._send(STATS_REQUEST)
        _, _, meta, _ = self._recv()
        m = _schema.Stats()
        m.ParseFromString(bytes(meta))
        return {"counters": {c.name: c.value for c in m.counters},
                "queue_depth": m.queue_depth, "connections": m.connections,
                "latency_bounds_ms": list(m.latency_bounds_ms),
                "latency_counts": list(m.latency_counts),
                "uptime_s": m.uptime_s}
