"""The raytree client: frames (docs/PROTOCOL.md) over a Unix socket or TCP."""

from __future__ import annotations

import operator
import socket as _socket
import struct
import time
from dataclasses import dataclass, field
from collections import deque
from typing import (Any, Deque, Dict, Iterable, Optional, Sequence, Tuple,
                    Union)

import numpy as np

from . import _schema

MAGIC = b"RTRE"
PROTOCOL_VERSION = 1
HEADER = struct.Struct("<4sHHIIQ")  # magic, version, type, id, meta, data
BUILD_REQUEST, BUILD_RESPONSE, ERROR = 1, 2, 3
INFO_REQUEST, INFO, STATS_REQUEST, STATS, PING, PONG = 4, 5, 6, 7, 8, 9
MAX_META_BYTES = 1 << 20  # the daemon's own limit

_WANTS = ("nodes", "leaves", "node_bounds")
_NODE_ARRAYS = ("first", "count", "child_first", "child_count", "level", "cell")


#: Where raytreed listens unless told otherwise; RT_DEFAULT_SOCKET in
#: include/raytree/client.h, the systemd unit and the Docker images agree.
DEFAULT_SOCKET = "/run/raytree/raytree.sock"
#: Seconds a call may take unless Client(timeout=...) says otherwise: the C
#: client's RT_CLIENT_TIMEOUT_MS.
DEFAULT_TIMEOUT = 30.0


class RaytreeError(Exception):
    """A refused request or a failed connection.

    ``code`` is the daemon's short upper-case name (INVALID_RAY, TOO_LARGE,
    INVALID_ARGUMENT, BUSY, DEVICE_ERROR, SHUTTING_DOWN, PROTOCOL, ...), or
    IO when the connection failed; ``message`` says what to change. Invalid
    input raises InvalidRequestError (also a ValueError), a failed
    connection RaytreeIOError (also an OSError).
    """

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class InvalidRequestError(RaytreeError, ValueError):
    """The request itself is wrong (INVALID_ARGUMENT, INVALID_RAY,
    TOO_LARGE): change it before sending it again."""


class RaytreeIOError(RaytreeError, OSError):
    """The connection failed or timed out (IO): connect again."""


class ProtocolError(RaytreeError):
    """What came back is not a raytreed answer (PROTOCOL)."""


_KINDS = {"INVALID_ARGUMENT": InvalidRequestError,
          "INVALID_RAY": InvalidRequestError,
          "TOO_LARGE": InvalidRequestError,
          "IO": RaytreeIOError, "PROTOCOL": ProtocolError}


def error(code: str, message: str) -> RaytreeError:
    """The exception of a code: the right subclass of RaytreeError."""
    return _KINDS.get(code, RaytreeError)(code, message)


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
            raise InvalidRequestError(
                "INVALID_ARGUMENT", "leaf_rays needs want=('nodes', 'leaves')")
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
            raise ProtocolError("PROTOCOL",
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
        raise InvalidRequestError(
            "INVALID_ARGUMENT", f"{name} must have shape (n, 3), got "
            f"{arr.shape}")
    return arr


def _uint32(name: str, value: Any) -> int:
    """value as an unsigned 32-bit whole number, or InvalidRequestError:
    1.5 is not a leaf size, and neither is True."""
    try:
        if isinstance(value, (bool, np.bool_)):
            raise TypeError
        v = operator.index(value)
    except TypeError:
        raise InvalidRequestError(
            "INVALID_ARGUMENT", f"{name} must be a whole number, got "
            f"{value!r}") from None
    if not 0 <= v < 2**32:
        raise InvalidRequestError(
            "INVALID_ARGUMENT", f"{name} must be in 0 .. 2^32 - 1, got {v}")
    return v


class Client:
    """A connection to raytreed.

        with raytree.Client() as c:   # socket=PATH, or host=..., port=...
            t = c.build(origins, directions, leaf_size=64)

    Every call waits at most ``timeout`` seconds (None: for ever) for its
    answer. Not thread-safe: one connection, used by one thread at a time.
    Several requests can be in flight with send_build() and recv_tree():
    answers come in request order, and each answer's request id is checked
    against the request it answers. A failure in the middle of a frame (a
    timeout, a daemon that hung up, a foreign answer) breaks the connection:
    later calls raise RaytreeIOError instead of reading on, so a stale answer
    is never taken for a later request's.
    """

    def __init__(self, socket: Optional[str] = None, host: Optional[str] = None,
                 port: Optional[int] = None,
                 timeout: Optional[float] = DEFAULT_TIMEOUT):
        if socket is not None and host is not None:
            raise InvalidRequestError("INVALID_ARGUMENT",
                                      "give socket=PATH or host=..., port=..., "
                                      "not both")
        if socket is None and host is None:
            socket = DEFAULT_SOCKET
        if timeout is not None and not timeout > 0:
            raise InvalidRequestError("INVALID_ARGUMENT", "timeout must be "
                                      f"seconds > 0 or None, got {timeout!r}")
        self.timeout = timeout
        self._broken: Optional[str] = None
        self._next_id = 1
        self._expect = 1  # id of the oldest request not yet answered
        self._rays: Deque[int] = deque()  # ray counts of the builds in flight
        self._deadline: Optional[float] = None
        where = socket if socket is not None else f"{host}:{port}"
        try:
            if socket is not None:
                self._sock = _socket.socket(_socket.AF_UNIX,
                                            _socket.SOCK_STREAM)
                self._sock.settimeout(timeout)
                try:
                    self._sock.connect(socket)
                except OSError:
                    self._sock.close()
                    raise
            else:
                if port is None:
                    raise InvalidRequestError("INVALID_ARGUMENT",
                                              "host= needs port=")
                self._sock = _socket.create_connection((host, port), timeout)
                self._sock.setsockopt(_socket.IPPROTO_TCP,
                                      _socket.TCP_NODELAY, 1)
        except OSError as e:
            raise RaytreeIOError("IO", f"cannot connect to raytreed at "
                                 f"{where}: {e} (is raytreed running "
                                 "there?)") from e

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self._sock.close()

    def fileno(self) -> int:
        """The socket's descriptor, for select() before recv_tree()."""
        return self._sock.fileno()

    @property
    def in_flight(self) -> int:
        """Builds sent whose answers have not been received."""
        return len(self._rays)

    # -- frames ----------------------------------------------------------
    def _begin(self) -> None:
        """Starts a call: refuses a broken connection, sets the deadline."""
        if self._broken is not None:
            raise RaytreeIOError("IO", f"the connection broke earlier "
                                 f"({self._broken}): close it and connect "
                                 "again")
        self._deadline = (None if self.timeout is None
                          else time.monotonic() + self.timeout)

    def _break(self, e: RaytreeError) -> RaytreeError:
        self._broken = f"{e.code}: {e.message}"
        try:
            self._sock.shutdown(_socket.SHUT_RDWR)
        except OSError:
            pass
        return e

    def _settimeout(self) -> None:
        if self._deadline is None:
            self._sock.settimeout(None)
            return
        left = self._deadline - time.monotonic()
        if left <= 0:
            raise _socket.timeout("timed out")
        self._sock.settimeout(left)

    def _send(self, mtype: int, meta: bytes = b"",
              data: Sequence[np.ndarray] = ()) -> int:
        """Sends one frame; everything that can fail before the first byte
        is done before it, and a failure after it breaks the connection."""
        rid = self._next_id
        parts = [d.reshape(-1).view(np.uint8) for d in data]
        data_len = sum(p.nbytes for p in parts)
        head = HEADER.pack(MAGIC, PROTOCOL_VERSION, mtype, rid, len(meta),
                           data_len) + meta
        try:
            self._settimeout()
            self._sock.sendall(head)
            for p in parts:
                if p.nbytes:
                    self._settimeout()
                    self._sock.sendall(p)
        except OSError as e:
            what = ("no progress within the timeout of "
                    f"{self.timeout} s" if isinstance(e, _socket.timeout)
                    else str(e))
            raise self._break(RaytreeIOError(
                "IO", f"sending to raytreed: {what}")) from e
        self._next_id = (rid + 1) & 0xFFFFFFFF or 1
        return rid

    def _recv_exact(self, n: int) -> bytearray:
        buf = bytearray(n)
        view = memoryview(buf)
        got = 0
        try:
            while got < n:
                self._settimeout()
                k = self._sock.recv_into(view[got:], n - got)
                if k == 0:
                    raise RaytreeIOError("IO", "raytreed closed the "
                                         "connection")
                got += k
        except _socket.timeout as e:
            raise RaytreeIOError("IO", "no answer from raytreed within the "
                                 f"timeout of {self.timeout} s") from e
        except OSError as e:
            if isinstance(e, RaytreeError):
                raise
            raise RaytreeIOError("IO", f"reading from raytreed: {e}") from e
        return buf

    def _recv(self) -> Tuple[int, int, bytearray, bytearray]:
        """The answer to the oldest request in flight: its type, id, meta
        and data. A refusal raises its error; the connection stays usable
        unless the frame was not whole or not the one due."""
        try:
            magic, version, mtype, rid, meta_len, data_len = HEADER.unpack(
                self._recv_exact(HEADER.size))
            if magic != MAGIC or version != PROTOCOL_VERSION:
                raise ProtocolError("PROTOCOL", f"bad frame from raytreed: "
                                    f"magic {magic!r}, version {version}")
            # An Error with id 0 refuses the connection itself; the daemon
            # closes after it.
            farewell = mtype == ERROR and rid == 0
            if rid != self._expect and not farewell:
                raise ProtocolError(
                    "PROTOCOL", f"an answer to request {rid} came where the "
                    f"answer to request {self._expect} was due")
            if meta_len > MAX_META_BYTES:
                raise ProtocolError("PROTOCOL", f"an answer's meta of "
                                    f"{meta_len} bytes is over 1 MiB")
            if mtype != BUILD_RESPONSE and data_len > MAX_META_BYTES:
                raise ProtocolError("PROTOCOL", f"a type {mtype} answer with "
                                    f"{data_len} bytes of data")
            meta = self._recv_exact(meta_len)
            data = self._recv_exact(data_len)
        except RaytreeError as e:
            self._break(e)
            raise
        self._expect = (self._expect + 1) & 0xFFFFFFFF or 1
        if mtype == ERROR:
            e = _schema.Error()
            try:
                e.ParseFromString(bytes(meta))
            except Exception as x:  # protobuf's DecodeError, or a missing
                raise self._break(ProtocolError(   # required field
                    "PROTOCOL", f"cannot decode an Error frame: {x}")) from x
            err = error(e.code, e.message)
            if farewell:
                raise self._break(err)
            raise err
        return mtype, rid, meta, data

    def _round_trip(self, mtype: int, answer: int, meta: bytes = b""):
        self._begin()
        if self.in_flight:
            raise InvalidRequestError(
                "INVALID_ARGUMENT", f"{self.in_flight} builds are in flight: "
                "receive their answers with recv_tree() first")
        self._send(mtype, meta)
        got, _, meta, _ = self._recv()
        if got != answer:
            raise self._break(ProtocolError(
                "PROTOCOL", f"expected an answer of type {answer}, got "
                f"type {got}"))
        return meta

    # -- requests --------------------------------------------------------
    def send_build(self, origins: Any, directions: Any, leaf_size: int = 64,
                   max_depth: int = 11, uv_bounds: str = "tight",
                   invalid: str = "reject",
                   want: Union[str, Iterable[str]] = ("nodes", "leaves"),
                   leaf_order: str = "key") -> int:
        """Sends one build request; returns its request id. A batch of 0
        rays is a valid request."""
        self._begin()
        return self._send_build(origins, directions, leaf_size, max_depth,
                                uv_bounds, invalid, want, leaf_order)

    def _send_build(self, origins, directions, leaf_size, max_depth,
                    uv_bounds, invalid, want, leaf_order="key") -> int:
        o, d = _rays("origins", origins), _rays("directions", directions)
        if o.shape != d.shape:
            raise InvalidRequestError(
                "INVALID_ARGUMENT", f"origins {o.shape} and directions "
                f"{d.shape} must have the same shape")
        if uv_bounds not in ("tight", "full"):
            raise InvalidRequestError("INVALID_ARGUMENT", "uv_bounds must be "
                                      f"'tight' or 'full', got {uv_bounds!r}")
        if leaf_order not in ("key", "index"):
            raise InvalidRequestError("INVALID_ARGUMENT", "leaf_order must be "
                                      "'key' or 'index', got "
                                      f"{leaf_order!r}")
        if invalid not in ("reject", "separate"):
            raise InvalidRequestError("INVALID_ARGUMENT", "invalid must be "
                                      "'reject' or 'separate', got "
                                      f"{invalid!r}")
        wants = (want,) if isinstance(want, str) else tuple(want)
        for w in wants:
            if w not in _WANTS:
                raise InvalidRequestError("INVALID_ARGUMENT", "want may hold "
                                          f"{', '.join(_WANTS)}; got {w!r}")
        req = _schema.BuildRequest(n_rays=o.shape[0])
        opt = req.options
        opt.leaf_size = _uint32("leaf_size", leaf_size)
        opt.max_depth = _uint32("max_depth", max_depth)
        opt.uv_bounds = 1 if uv_bounds == "full" else 0
        opt.invalid = 1 if invalid == "separate" else 0
        opt.want_nodes = "nodes" in wants
        opt.want_leaves = "leaves" in wants
        opt.want_node_bounds = "node_bounds" in wants
        if leaf_order == "index":  # the default stays off the wire
            opt.leaf_order = 1
        rid = self._send(BUILD_REQUEST, req.SerializeToString(), (o, d))
        self._rays.append(o.shape[0])
        return rid

    def recv_tree(self) -> Tree:
        """Receives the answer to the oldest request in flight."""
        self._begin()
        return self._recv_tree()

    def _recv_tree(self) -> Tree:
        if not self.in_flight:
            raise InvalidRequestError("INVALID_ARGUMENT", "no build request is "
                                      "in flight: call send_build() first")
        sent = self._rays.popleft()  # whatever comes answers the oldest
        mtype, _, meta, data = self._recv()
        if mtype != BUILD_RESPONSE:
            raise self._break(ProtocolError(
                "PROTOCOL", f"expected a BuildResponse, got type {mtype}"))
        try:
            t = decode_tree(meta, data)
        except RaytreeError as e:
            self._break(e)
            raise
        if t.n_rays != sent:
            raise self._break(ProtocolError(
                "PROTOCOL", f"an answer for {t.n_rays} rays to a request of "
                f"{sent} rays: this is not the answer to that request"))
        return t

    def build(self, origins: Any, directions: Any, leaf_size: int = 64,
              max_depth: int = 11, uv_bounds: str = "tight",
              invalid: str = "reject",
              want: Union[str, Iterable[str]] = ("nodes", "leaves"),
              leaf_order: str = "key") -> Tree:
        """Classifies one batch: origins and directions, shape (n, 3). The
        send and the answer share one timeout; no builds may be in flight
        (their answers would come first)."""
        self._begin()
        if self.in_flight:
            raise InvalidRequestError(
                "INVALID_ARGUMENT", f"{self.in_flight} builds are in flight: "
                "receive their answers with recv_tree() first")
        self._send_build(origins, directions, leaf_size, max_depth, uv_bounds,
                         invalid, want, leaf_order)
        return self._recv_tree()

    def ping(self, payload: bytes = b"") -> bytes:
        """A round trip with no work; returns the echoed payload."""
        p = _schema.Ping(payload=payload) if payload else _schema.Ping()
        meta = self._round_trip(PING, PONG, p.SerializeToString())
        got = _schema.Ping()
        got.ParseFromString(bytes(meta))
        return got.payload

    def info(self) -> Dict[str, Any]:
        """The daemon's version, device, limits and options."""
        m = _schema.Info()
        m.ParseFromString(bytes(self._round_trip(INFO_REQUEST, INFO)))
        return {"version": m.version, "protocol_version": m.protocol_version,
                "device_name": m.device_name, "device_type": m.device_type,
                "limits": {x.name: x.value for x in m.limits},
                "options": list(m.options)}

    def stats(self) -> Dict[str, Any]:
        """The daemon's counters, queue depth and latency histogram."""
        m = _schema.Stats()
        m.ParseFromString(bytes(self._round_trip(STATS_REQUEST, STATS)))
        return {"counters": {c.name: c.value for c in m.counters},
                "queue_depth": m.queue_depth, "connections": m.connections,
                "latency_bounds_ms": list(m.latency_bounds_ms),
                "latency_counts": list(m.latency_counts),
                "uptime_s": m.uptime_s}
