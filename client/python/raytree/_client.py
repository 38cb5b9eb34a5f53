"""The raytree client: requests and their answers over a Unix socket or
TCP (docs/PROTOCOL.md); the wire, the tree and shared memory are their
own modules."""

from __future__ import annotations

import array
import operator
import os
import socket as _socket
import time
from dataclasses import dataclass, replace
from collections import deque
from typing import (Any, Deque, Dict, Iterable, List, Optional, Sequence,
                    Tuple, Union)

import numpy as np

from . import _schema, _validate
from ._errors import (InvalidRequestError, ProtocolError, RaytreeError,
                      RaytreeIOError, error, out_of_memory)
# The client's parts, by concept (as redis-py splits connection, client and
# exceptions); their names stay reachable from here as before.
from ._shm import MAX_REGIONS, _align64, _Region, max_nodes, shm_out_bytes
from ._tree import (_ALIGN, _NODE_ARRAYS, _PLAIN_DTYPES, _WANTS, ARRAYS,
                    MAX_TRAILING_DATA, Tree, _decode_tree, _in_index_order,
                    _parse_response, decode_tree, max_data_bytes)
from ._wire import (BUILD_REQUEST, BUILD_RESPONSE, BUILD_SHM_REQUEST,
                    BUILD_SHM_RESPONSE, DEFAULT_SOCKET, DEFAULT_TIMEOUT,
                    ERROR, HEADER, INFO, INFO_REQUEST, MAGIC, MAX_META_BYTES,
                    MAX_TIMEOUT, PING, PONG, PROTOCOL_VERSION, REGION,
                    REGISTER_REGION, STATS, STATS_REQUEST, UNREGISTER_REGION,
                    _text, check_timeout)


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


@dataclass
class _Pending:
    """A build in flight: what its answer must fit."""

    n: int  # rays sent
    region: Optional[_Region]  # of a shared-memory build
    out_offset: int
    out_size: int
    index: bool  # leaf_order="index"
    max_depth: int
    wants: Tuple[str, ...]
    invalid: str
    leaf_size: int

    def first_bytes(self) -> int:
        """What the data section of an honest answer takes at most, by the
        daemon's own estimate: allocated up front; a larger one grows as
        its bytes arrive."""
        return (shm_out_bytes(self.n, self.leaf_size,
                              "node_bounds" in self.wants) +
                4 * self.n + MAX_TRAILING_DATA)


class Client:
    """A connection to raytreed.

        with raytree.Client() as c:   # socket=PATH, or host=..., port=...
            t = c.build(origins, directions, leaf_size=64)

    ``timeout`` is a deadline: each call, its send and its whole answer,
    completes within that many seconds of its start (None: no limit), as
    in the C client. Not thread-safe: one connection, used by one thread at a time.
    Several requests can be in flight with send_build() and recv_tree():
    answers come in request order, and each answer's request id is checked
    against the request it answers. A failure in the middle of a frame (a
    timeout, a daemon that hung up, a foreign answer) breaks the connection:
    later calls raise RaytreeIOError instead of reading on, so a stale answer
    is never taken for a later request's.

    With ``shm=True`` (Unix socket only) every build goes through shared
    memory (docs/PROTOCOL.md section 12): the rays are written into a
    registered memfd region and the answer comes back in it, so no ray or
    result array crosses the socket, and the Tree's arrays are numpy views
    of the mapping (read-only to numpy's eyes as far as raytree cares; a
    region is reused only when no array of its last tree is alive).
    """

    def __init__(self, socket: Optional[str] = None, host: Optional[str] = None,
                 port: Optional[int] = None,
                 timeout: Optional[float] = DEFAULT_TIMEOUT, *,
                 shm: bool = False):
        if shm and host is not None:
            raise InvalidRequestError("INVALID_ARGUMENT", "shm=True needs the "
                                      "Unix socket (socket=PATH): descriptors "
                                      "cannot travel over TCP")
        if socket is not None and host is not None:
            raise InvalidRequestError("INVALID_ARGUMENT",
                                      "give socket=PATH or host=..., port=..., "
                                      "not both")
        if socket is None and host is None:
            socket = DEFAULT_SOCKET
        self._setup(timeout, shm)
        timeout = self.timeout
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

    def _setup(self, timeout: Optional[float], shm: bool) -> None:
        self.shm = bool(shm)
        self._regions: List[_Region] = []
        self.timeout = check_timeout(timeout)
        self._broken: Optional[str] = None
        self._next_id = 1
        self._expect = 1  # id of the oldest request not yet answered
        # The builds in flight, oldest first.
        self._rays: Deque[_Pending] = deque()
        self._deadline: Optional[float] = None

    @classmethod
    def _adopt(cls, sock: _socket.socket,
               timeout: Optional[float] = DEFAULT_TIMEOUT,
               shm: bool = False) -> "Client":
        """A Client over a socket already connected to a daemon (or to a
        test's or fuzzer's stand-in for one)."""
        self = cls.__new__(cls)
        self._setup(timeout, shm)
        self._sock = sock
        sock.settimeout(self.timeout)
        return self

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self._sock.close()  # the daemon unmaps the regions with it
        for g in self._regions:
            g.close()
        self._regions = []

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

    def _break_on(self, e: BaseException, what: str) -> BaseException:
        """Breaks the connection for a failure in the middle of a frame:
        a RaytreeError as it is, a MemoryError or any other Exception as a
        RaytreeError (what the caller should raise); KeyboardInterrupt and
        the like break it too and are raised as they are."""
        if isinstance(e, RaytreeError):
            return self._break(e)
        if isinstance(e, MemoryError):
            return self._break(out_of_memory(what))
        if isinstance(e, Exception):
            return self._break(ProtocolError(
                "PROTOCOL", f"{what}: {type(e).__name__}: {e}"))
        self._break(RaytreeIOError("IO", f"interrupted {what} "
                                   f"({type(e).__name__})"))
        return e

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
              data: Sequence[np.ndarray] = (), fd: Optional[int] = None) -> int:
        """Sends one frame (with descriptor fd on its first bytes, when
        given); everything that can fail before the first byte is done
        before it, and a failure after it breaks the connection."""
        rid = self._next_id
        parts = [d.reshape(-1).view(np.uint8) for d in data]
        data_len = sum(p.nbytes for p in parts)
        head = HEADER.pack(MAGIC, PROTOCOL_VERSION, mtype, rid, len(meta),
                           data_len) + meta
        try:
            self._settimeout()
            if fd is not None:
                sent = self._sock.sendmsg(
                    [head], [(_socket.SOL_SOCKET, _socket.SCM_RIGHTS,
                              array.array("i", [fd]))])
                head = head[sent:]
            self._sock.sendall(head)
            for p in parts:
                if p.nbytes:
                    self._settimeout()
                    self._sock.sendall(p)
        except OSError as e:
            what = (f"the call did not complete within its timeout of "
                    f"{self.timeout} s" if isinstance(e, _socket.timeout)
                    else str(e))
            raise self._break(RaytreeIOError(
                "IO", f"sending to raytreed: {what}")) from e
        except BaseException as e:  # KeyboardInterrupt half-way
            raise self._break_on(e, "sending to raytreed") from e
        self._next_id = (rid + 1) & 0xFFFFFFFF or 1
        return rid

    def _recv_exact(self, n: int, first: Optional[int] = None) -> bytearray:
        """n bytes. With first, at most that many (but 64 KiB) are
        allocated before they arrive; the buffer doubles as bytes come, so
        a header that claims more than is sent costs no more memory."""
        buf = bytearray(n if first is None else min(n, max(first, 1 << 16)))
        got = 0
        try:
            while got < n:
                if got == len(buf):
                    buf.extend(bytes(min(n, 2 * got) - got))
                self._settimeout()
                with memoryview(buf) as whole, whole[got:] as view:
                    k = self._sock.recv_into(view, len(view))
                if k == 0:
                    raise RaytreeIOError("IO", "raytreed closed the "
                                         "connection")
                got += k
        except _socket.timeout as e:
            raise RaytreeIOError("IO", "no whole answer from raytreed "
                                 "within the call's timeout of "
                                 f"{self.timeout} s") from e
        except OSError as e:
            if isinstance(e, RaytreeError):
                raise
            raise RaytreeIOError("IO", f"reading from raytreed: {e}") from e
        return buf

    def _recv(self, pending: Optional[_Pending] = None
              ) -> Tuple[int, int, bytearray, bytearray]:
        """The answer to the oldest request in flight (the build pending,
        when it is one): its type, id, meta and data. A refusal raises its
        error; the connection stays usable unless the frame was not whole
        or not the one due. Any failure in the middle of the frame (a
        MemoryError too) is a RaytreeError that breaks the connection."""
        try:
            mtype, rid, meta, data = self._recv_frame(pending)
        except BaseException as e:
            raise self._break_on(e, "reading an answer from raytreed") from e
        self._expect = (self._expect + 1) & 0xFFFFFFFF or 1
        if mtype == ERROR:
            e = _schema.Error()
            try:
                e.ParseFromString(bytes(meta))
                if not e.IsInitialized():
                    raise ValueError("it lacks code or message")
            except Exception as x:  # protobuf's DecodeError, or a missing
                raise self._break(ProtocolError(   # required field
                    "PROTOCOL", f"cannot decode an Error frame: {x}")) from x
            err = error(_text(e.code), _text(e.message))
            if rid == 0:  # it refuses the connection; the daemon closes
                raise self._break(err)
            raise err
        return mtype, rid, meta, data

    def _recv_frame(self, pending: Optional[_Pending]
                    ) -> Tuple[int, int, bytearray, bytearray]:
        """One whole frame, or an exception (the caller breaks)."""
        magic, version, mtype, rid, meta_len, data_len = HEADER.unpack(
            self._recv_exact(HEADER.size))
        if magic != MAGIC or version != PROTOCOL_VERSION:
            raise ProtocolError("PROTOCOL", f"bad frame from raytreed: "
                                f"magic {magic!r}, version {version}")
        # An Error with id 0 refuses the connection itself.
        if rid != self._expect and not (mtype == ERROR and rid == 0):
            raise ProtocolError(
                "PROTOCOL", f"an answer to request {rid} came where the "
                f"answer to request {self._expect} was due")
        if meta_len > MAX_META_BYTES:
            raise ProtocolError("PROTOCOL", f"an answer's meta of "
                                f"{meta_len} bytes is over 1 MiB")
        if mtype != BUILD_RESPONSE and data_len > MAX_META_BYTES:
            raise ProtocolError("PROTOCOL", f"a type {mtype} answer with "
                                f"{data_len} bytes of data")
        # A shared-memory build's tree that did not fit its output area
        # comes inline (docs/PROTOCOL.md section 12.3).
        if mtype == BUILD_RESPONSE and pending is None:
            raise ProtocolError("PROTOCOL", "a BuildResponse where none was "
                                "due")
        meta = self._recv_exact(meta_len)
        first = None
        # The request bounds the counts in the meta, and they bound the
        # data: no allocation of a size only the header claims.
        if mtype == BUILD_RESPONSE:
            r = _parse_response(meta)
            _validate.check_counts(r, pending.n, pending.max_depth)
            if data_len > max_data_bytes(r):
                raise ProtocolError(
                    "PROTOCOL", f"an answer with {data_len} bytes of data, "
                    "more than its arrays need: this is not a raytreed "
                    "answer")
            first = pending.first_bytes()
        return mtype, rid, meta, self._recv_exact(data_len, first)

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

    def _send_build(self, *args: Any) -> int:
        """Sends a build; a MemoryError before its first byte is a
        RaytreeError that leaves the connection as it was (after it, _send
        breaks the connection)."""
        try:
            return self._send_build_of(*args)
        except MemoryError as e:
            raise out_of_memory("preparing a build request") from e

    def _send_build_of(self, origins, directions, leaf_size, max_depth,
                       uv_bounds, invalid, want, leaf_order="key") -> int:
        # None is the option's default, as a missing field is on the wire
        # and NULL options are in the C client.
        leaf_size = 64 if leaf_size is None else leaf_size
        max_depth = 11 if max_depth is None else max_depth
        uv_bounds = "tight" if uv_bounds is None else uv_bounds
        invalid = "reject" if invalid is None else invalid
        want = ("nodes", "leaves") if want is None else want
        leaf_order = "key" if leaf_order is None else leaf_order
        o, d = _rays("origins", origins), _rays("directions", directions)
        if o.shape != d.shape:
            raise InvalidRequestError(
                "INVALID_ARGUMENT", f"origins {o.shape} and directions "
                f"{d.shape} must have the same shape")
        if o.shape[0] > 0xFFFFFFFF:
            raise InvalidRequestError(
                "TOO_LARGE", f"{o.shape[0]} rays: a batch holds at most "
                "2^32 - 1 (and the daemon's max_rays)")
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
        shm_need = (_align64(24 * o.shape[0]) +
                    shm_out_bytes(o.shape[0], _uint32("leaf_size", leaf_size),
                                  "node_bounds" in wants))
        region = self._region_for(shm_need) if self.shm else None
        if region is not None:
            req = _schema.ShmBuildRequest(
                region=region.id, n_rays=o.shape[0], origins_offset=0,
                directions_offset=12 * o.shape[0],
                out_offset=_align64(24 * o.shape[0]),
                out_size=region.size - _align64(24 * o.shape[0]))
        else:
            req = _schema.BuildRequest(n_rays=o.shape[0])
        opt = req.options
        opt.leaf_size = _uint32("leaf_size", leaf_size)
        opt.max_depth = _uint32("max_depth", max_depth)
        opt.uv_bounds = 1 if uv_bounds == "full" else 0
        opt.invalid = 1 if invalid == "separate" else 0
        opt.want_nodes = "nodes" in wants
        opt.want_leaves = "leaves" in wants
        opt.want_node_bounds = "node_bounds" in wants
        index = leaf_order == "index"
        if index:  # the default stays off the wire
            opt.leaf_order = 1
        if region is not None:
            n = o.shape[0]
            rays = np.frombuffer(region.mm, dtype="<f4", count=6 * n)
            rays[:3 * n] = o.reshape(-1)  # the one copy: into the region
            rays[3 * n:] = d.reshape(-1)
            del rays
            rid = self._send(BUILD_SHM_REQUEST, req.SerializeToString())
            region.busy = True
            self._rays.append(_Pending(
                n, region, req.out_offset, req.out_size, index, opt.max_depth,
                wants, invalid, opt.leaf_size))
            return rid
        rid = self._send(BUILD_REQUEST, req.SerializeToString(), (o, d))
        self._rays.append(_Pending(o.shape[0], None, 0, 0, index,
                                   opt.max_depth, wants, invalid,
                                   opt.leaf_size))
        return rid

    def _region_for(self, need: int) -> Optional[_Region]:
        """A free registered region of at least need bytes: one that fits,
        else a new one (in place of a free one that is too small). None
        when every region is in use and no more may be made, or when
        registering would have to wait behind builds in flight: the build
        then goes inline."""
        fits = [g for g in self._regions if g.free() and g.size >= need]
        if fits:
            return min(fits, key=lambda g: g.size)
        if self.in_flight:
            return None
        if len(self._regions) >= MAX_REGIONS:
            small = [g for g in self._regions if g.free()]
            if not small:
                return None
            self._unregister(small[0])
        size = max(1 << 20, 1 << (need - 1).bit_length())
        g = _Region(size)
        try:
            reg = _schema.RegisterRegion(size=size)
            self._send(REGISTER_REGION, reg.SerializeToString(), fd=g.fd)
            os.close(g.fd)  # the daemon has its own; the mapping stays
            g.fd = None
            got, _, meta, _ = self._recv()
        except BaseException:
            g.close()
            raise
        if got != REGION:
            g.close()
            raise self._break(ProtocolError(
                "PROTOCOL", f"expected a Region answer, got type {got}"))
        m = _schema.Region()
        m.ParseFromString(bytes(meta))
        g.id = m.region
        self._regions.append(g)
        return g

    def _unregister(self, g: _Region) -> None:
        m = _schema.UnregisterRegion(region=g.id)
        self._send(UNREGISTER_REGION, m.SerializeToString())
        self._regions.remove(g)
        got, _, _, _ = self._recv()
        g.close()
        if got != REGION:
            raise self._break(ProtocolError(
                "PROTOCOL", f"expected a Region answer, got type {got}"))

    def recv_tree(self) -> Tree:
        """Receives the answer to the oldest request in flight."""
        self._begin()
        return self._recv_tree()

    def _recv_tree(self) -> Tree:
        if not self.in_flight:
            raise InvalidRequestError("INVALID_ARGUMENT", "no build request is "
                                      "in flight: call send_build() first")
        # Whatever comes answers the oldest.
        p = self._rays.popleft()
        region = p.region
        try:
            mtype, _, meta, data = self._recv(p)
        finally:
            if region is not None:
                region.busy = False
        want = BUILD_SHM_RESPONSE if region is not None else BUILD_RESPONSE
        if mtype not in (want, BUILD_RESPONSE) or (mtype != BUILD_RESPONSE
                                                   and len(data)):
            raise self._break(ProtocolError(
                "PROTOCOL", f"expected a frame of type {want}, got type "
                f"{mtype}"))
        if mtype == BUILD_RESPONSE:  # inline: the area was too small
            p = replace(p, region=None)
        try:
            t = self._answer_tree(p, meta, data)
        except BaseException as e:
            raise self._break_on(e, "decoding an answer") from e
        return t

    def _answer_tree(self, p: _Pending, meta: bytearray,
                     data: bytearray) -> Tree:
        """The tree of build p's answer, or an exception: it must be a
        tree (decode_tree) and the one asked for."""
        r = _parse_response(meta)
        _validate.check_counts(r, p.n, p.max_depth)
        if p.region is not None:
            if not r.HasField("region") or r.region != p.region.id:
                raise ProtocolError(
                    "PROTOCOL", "a shared-memory answer for another region: "
                    "this is not a raytreed answer")
            if p.out_offset + p.out_size > p.region.size:
                raise ProtocolError("PROTOCOL", "the output area lies "
                                    "outside the region")
            t = decode_tree(meta, p.region.answer_bytes(), p.out_offset,
                            p.out_offset + p.out_size)
        else:
            t = decode_tree(meta, data)
        asked = {"nodes": t.first, "leaves": t.leaves,
                 "node_bounds": t.node_bounds}
        lacks = [w for w in p.wants if asked[w] is None]
        if lacks:
            raise ProtocolError("PROTOCOL", f"the answer lacks the "
                                f"{', '.join(lacks)} asked for")
        if p.invalid == "reject" and len(t.invalid):
            raise ProtocolError("PROTOCOL", f"{len(t.invalid)} invalid rays "
                                "listed under invalid='reject'")
        if p.index and not _in_index_order(t):
            raise ProtocolError(
                "PROTOCOL", "leaf_order='index' was asked for but the rays "
                "of a leaf came in key order: this daemon does not know "
                "leaf_order (see 'leaf_order' in info()['options']); ask for "
                "leaf_order='key' or upgrade raytreed")
        return t

    def build(self, origins: Any, directions: Any, leaf_size: int = 64,
              max_depth: int = 11, uv_bounds: str = "tight",
              invalid: str = "reject",
              want: Union[str, Iterable[str]] = ("nodes", "leaves"),
              leaf_order: str = "key") -> Tree:
        """Classifies one batch: origins and directions, shape (n, 3). The
        send and the answer share one timeout; no builds may be in flight
        (their answers would come first).

        With leaf_order="index" an answer whose nodes and leaves came is
        checked (O(n)) to hold each leaf's rays in index order: a daemon
        that predates leaf_order ignores it and answers in key order, and
        that raises ProtocolError. Without nodes or leaves there is nothing
        to check: look for "leaf_order" in info()["options"] first."""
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
                "latency_sum_ms": (m.latency_sum_ms
                                   if m.HasField("latency_sum_ms") else None),
                "uptime_s": m.uptime_s}
