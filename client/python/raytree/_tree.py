"""The tree an answer holds (docs/TREE.md): its arrays as numpy views of
the received bytes, decoded and checked (docs/PROTOCOL.md section 4.2)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from . import _schema, _validate
from ._errors import (InvalidRequestError, ProtocolError, RaytreeError,
                      out_of_memory)

_WANTS = ("nodes", "leaves", "node_bounds")
_NODE_ARRAYS = ("first", "count", "child_first", "child_count", "level", "cell")


@dataclass
class Tree:
    """The 5D ray tree of docs/TREE.md section 8, as numpy arrays.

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

    @property
    def n_valid(self) -> int:
        """Valid rays: the length of perm (rt_tree_t.n_valid in C)."""
        return len(self.perm)

    @property
    def n_leaves(self) -> int:
        """Leaves with rays, 0 when leaves were not asked for."""
        return 0 if self.leaves is None else len(self.leaves)

    def leaf_rays(self, leaf: int) -> np.ndarray:
        """The ray indices of leaf number ``leaf`` (an index into leaves).
        Every tree the client returns passed _validate.check_tree, so the
        range lies inside perm."""
        if self.leaves is None or self.first is None or self.count is None:
            raise InvalidRequestError(
                "INVALID_ARGUMENT", "leaf_rays needs want=('nodes', 'leaves')")
        if not -len(self.leaves) <= leaf < len(self.leaves):
            raise IndexError(f"leaf {leaf} of {len(self.leaves)} leaves")
        node = int(self.leaves[leaf])
        start = int(self.first[node])
        return self.perm[start:start + int(self.count[node])]


#: Each array a BuildResponse may carry: its dtype, the count field of the
#: answer that sizes it and the elements per count (RT_TREE_ARRAY_MAP in
#: include/raytree/tree.h). Nothing else of an array is taken from the wire.
ARRAYS: Dict[str, Tuple[str, str, int]] = {
    "perm": ("<u4", "n_valid", 1),
    "first": ("<u4", "n_nodes", 1),
    "count": ("<u4", "n_nodes", 1),
    "child_first": ("<u4", "n_nodes", 1),
    "child_count": ("<u1", "n_nodes", 1),
    "level": ("<u1", "n_nodes", 1),
    "cell": ("<u8", "n_nodes", 1),
    "leaves": ("<u4", "n_leaves", 1),
    "invalid": ("<u4", "n_invalid", 1),
    "node_bounds": ("<f4", "n_nodes", 10),
}


#: Bytes of a data section past what the answer's arrays need (alignment
#: aside) that are still taken for a raytreed answer: the C client's
#: MAX_TRAILING_DATA. Arrays of names this client does not know must fit
#: in it.
MAX_TRAILING_DATA = 4096
#: Dtypes an array of an unknown name may have to be kept in Tree.extra;
#: any other unknown array is skipped.
_PLAIN_DTYPES = {"<u1", "<u2", "<u4", "<u8", "<i1", "<i2", "<i4", "<i8",
                 "<f4", "<f8", "|u1", "|i1"}


_ALIGN = 8  # RT_FRAME_ALIGN


def _parse_response(meta: Any) -> Any:
    r = _schema.BuildResponse()
    try:
        r.ParseFromString(bytes(meta))
    except Exception as x:  # DecodeError, a missing required field
        raise ProtocolError("PROTOCOL", "cannot decode a BuildResponse: "
                            f"{x}") from x
    # Not every protobuf runtime's parser refuses a missing required field.
    if not r.IsInitialized():
        raise ProtocolError("PROTOCOL", "cannot decode a BuildResponse: it "
                            "lacks required fields "
                            f"({', '.join(r.FindInitializationErrors())})")
    return r


def max_data_bytes(meta: Any) -> int:
    """The largest data section the BuildResponse meta can go with: its
    arrays' sizes by its own counts, padded, plus MAX_TRAILING_DATA. A
    header claiming more is refused before anything is allocated. (The
    client first bounds the counts by the request: _validate.check_counts.)"""
    r = meta if isinstance(meta, _schema.BuildResponse) else \
        _parse_response(meta)
    total = MAX_TRAILING_DATA
    for dtype, count_field, per in ARRAYS.values():
        n = per * getattr(r, count_field) * np.dtype(dtype).itemsize
        total += (n + _ALIGN - 1) // _ALIGN * _ALIGN
    return total


def decode_tree(meta: bytes, data: Any, lo: int = 0,
                hi: Optional[int] = None) -> Tree:
    """A Tree from a BuildResponse's meta bytes and data section (or, for a
    shared-memory answer, the region, each array inside [lo, hi)).

    Nothing is trusted: each known array must have its dtype of ARRAYS and
    the count the answer's counts call for, lie inside [lo, hi) aligned to
    its elements and overlap no other; perm must come whenever there are
    valid rays. Arrays of unknown names are skipped (kept in ``extra``
    as they are when their dtype is a plain number). The tree must then
    hold together (_validate.check_tree: perm a permutation, every index
    and range in bounds, the leaves tiling perm). Anything else raises
    ProtocolError; running out of memory, RaytreeError OUT_OF_MEMORY."""
    try:
        t = _decode_tree(meta, data, lo, hi)
        _validate.check_tree(t)
        return t
    except RaytreeError:
        raise
    except MemoryError as x:
        raise out_of_memory("decoding a BuildResponse") from x
    except Exception as x:  # whatever a hostile answer could still provoke
        raise ProtocolError("PROTOCOL", "cannot decode a BuildResponse: "
                            f"{type(x).__name__}: {x}") from x


def _decode_tree(meta: Any, data: Any, lo: int,
                 hi: Optional[int]) -> Tree:
    r = _parse_response(meta)
    _validate.check_counts(r)
    buf = data if isinstance(data, np.ndarray) else memoryview(data)
    hi = len(buf) if hi is None else min(hi, len(buf))
    arrays: Dict[str, np.ndarray] = {}
    extra: Dict[str, np.ndarray] = {}
    spans: List[Tuple[int, int, str]] = []
    for a in r.arrays:
        spec = ARRAYS.get(a.name)
        if spec is None:
            if a.dtype not in _PLAIN_DTYPES or a.name in extra:
                continue  # unknown: skipped
            dtype = np.dtype(a.dtype)
        else:
            if a.dtype != spec[0]:
                raise ProtocolError("PROTOCOL", f"array {a.name} has dtype "
                                    f"{a.dtype!r}, expected {spec[0]!r}")
            if a.name in arrays:
                raise ProtocolError("PROTOCOL", f"array {a.name} comes twice")
            expect = spec[2] * getattr(r, spec[1])
            if a.count != expect:
                raise ProtocolError("PROTOCOL", f"array {a.name} holds "
                                    f"{a.count} elements, expected {expect}")
            dtype = np.dtype(spec[0])
        end = a.offset + a.count * dtype.itemsize
        if a.offset < lo or a.offset % dtype.itemsize or end > hi:
            if spec is None:
                continue
            raise ProtocolError("PROTOCOL",
                                f"array {a.name} lies outside the data")
        spans.append((a.offset, end, a.name))
        if isinstance(buf, np.ndarray):  # views of one array of bytes
            view = buf[a.offset:end].view(dtype)
        else:
            view = np.frombuffer(buf, dtype=dtype, count=a.count,
                                 offset=a.offset)
        (arrays if spec is not None else extra)[a.name] = view
    spans.sort()
    for (_, end, x), (start, _, y) in zip(spans, spans[1:]):
        if start < end:
            raise ProtocolError("PROTOCOL", f"arrays {x} and {y} overlap")
    # The permutation always comes: a tree without it is not a tree.
    if "perm" not in arrays and r.n_valid > 0:
        raise ProtocolError("PROTOCOL", "the answer lacks array perm")
    if "invalid" not in arrays and r.n_invalid > 0:
        raise ProtocolError("PROTOCOL", "the answer lacks array invalid")
    if len(r.root_bounds) != 60:
        raise ProtocolError("PROTOCOL", f"{len(r.root_bounds)} root bounds, "
                            "expected 60")
    nb = arrays.pop("node_bounds", None)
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
        extra=extra,
    )


def _in_index_order(t: Tree) -> bool:
    """Whether the rays of each leaf of t ascend by index, in O(n). True
    when the answer has no nodes or no leaves: nothing to check then. t
    has passed _validate.check_tree: its leaves tile perm in order."""
    if t.leaves is None or t.first is None or t.count is None:
        return True
    n = len(t.perm)
    if n < 2:
        return True
    # perm[i] and perm[i + 1] lie in one leaf unless a leaf starts at i + 1.
    start = np.zeros(n, np.bool_)
    start[t.first[t.leaves]] = True
    return bool(np.all((t.perm[1:] > t.perm[:-1]) | start[1:]))
