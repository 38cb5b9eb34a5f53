"""The structural check of every tree the client hands out.

An answer is taken for a tree only when every index and range a renderer
reads off it lies in bounds: perm and invalid together name every ray
once (invalid ascending), the node arrays come all or none, the six roots
and every node's children tile their parent's range of perm in order
(levels, cells and breadth-first numbering consistent), and the leaves are
non-empty childless nodes that tile perm in order (SPEC sections 5 and 6,
docs/PROTOCOL.md section 4.2). The same checks as the C client's
rt_tree_check (proto/tree.c), in O(n_rays + n_nodes) numpy passes.

check_counts() looks at the counts of a BuildResponse alone, before a byte
of its data section is allocated; check_tree() at the decoded arrays.
Either raises ProtocolError naming the first fault it finds.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from ._errors import ProtocolError

ROOTS = 6
MAX_DEPTH = 11
MAX_CHILDREN = 32


def _fail(what: str) -> ProtocolError:
    return ProtocolError("PROTOCOL", f"{what}: this is not a raytreed tree")


def check_counts(r: Any, sent: Optional[int] = None,
                 max_depth: int = MAX_DEPTH) -> None:
    """The counts of BuildResponse r hold together (and, when sent is
    given, fit a request of sent rays built to at most max_depth levels):
    so the data section they size is bounded by the request."""
    if sent is not None and r.n_rays != sent:
        raise ProtocolError(
            "PROTOCOL", f"an answer for {r.n_rays} rays to a request of "
            f"{sent} rays: this is not the answer to that request")
    if r.n_valid + r.n_invalid != r.n_rays:
        raise _fail(f"n_valid {r.n_valid} + n_invalid {r.n_invalid} is not "
                    f"n_rays {r.n_rays}")
    if r.depth > min(MAX_DEPTH, max_depth):
        raise _fail(f"depth {r.depth} is over max_depth "
                    f"{min(MAX_DEPTH, max_depth)}")
    if r.n_leaves > r.n_valid:
        raise _fail(f"{r.n_leaves} leaves for {r.n_valid} valid rays")
    # Below the roots every node holds a ray, and the nodes of one level
    # hold disjoint rays: at most n_valid nodes a level.
    most = ROOTS + r.depth * r.n_valid
    if r.n_nodes and not ROOTS <= r.n_nodes <= most:
        raise _fail(f"n_nodes {r.n_nodes}: a tree of {r.n_valid} valid rays "
                    f"and depth {r.depth} has 6 .. {most} nodes")


def _first_bad(mask: np.ndarray) -> int:
    return int(np.argmax(mask))


def _check_rays(t: Any) -> None:
    n, perm, invalid = t.n_rays, t.perm, t.invalid
    if len(perm) + len(invalid) != n:
        raise _fail(f"perm of {len(perm)} and invalid of {len(invalid)} rays "
                    f"for {n} rays")
    seen = np.zeros(n, np.bool_)
    if len(perm):
        if int(perm.max()) >= n:
            i = _first_bad(perm >= n)
            raise _fail(f"perm[{i}] = {int(perm[i])} is not a ray of the {n} "
                        "sent")
        seen[perm.astype(np.intp)] = True  # intp: numpy's fast scatter
        if np.count_nonzero(seen) != len(perm):  # a repeat: find it
            counts = np.bincount(perm, minlength=n)
            r = _first_bad(counts > 1)
            i = int(np.flatnonzero(perm == r)[1])
            raise _fail(f"perm[{i}] = {r} repeats a ray")
    if len(invalid):
        bad = invalid >= n
        bad[1:] |= invalid[1:] <= invalid[:-1]
        if not bad.any():
            bad = seen[invalid]
        if bad.any():
            i = _first_bad(bad)
            raise _fail(f"invalid[{i}] = {int(invalid[i])} is out of range "
                        f"({n} rays), not ascending or also in perm")


def _check_roots(t: Any, first: np.ndarray, count: np.ndarray) -> None:
    nv = len(t.perm)
    at = np.concatenate(([0], np.cumsum(count[:ROOTS])))
    bad = ((t.level[:ROOTS] != 0) | (t.cell[:ROOTS] != np.arange(ROOTS)) |
           ((count[:ROOTS] != 0) & (first[:ROOTS] != at[:ROOTS])))
    if bad.any():
        f = _first_bad(bad)
        raise _fail(f"root {f} is not at level 0, cell {f}, perm offset "
                    f"{int(at[f])}")
    if at[ROOTS] != nv:
        raise _fail(f"the roots hold {int(at[ROOTS])} rays, perm {nv}")


def _check_nodes(t: Any) -> None:
    nn, nv = t.n_nodes, len(t.perm)
    first = t.first.astype(np.int64)
    count = t.count.astype(np.int64)
    end = first + count
    if int(end.max()) > nv:
        i = _first_bad(end > nv)
        raise _fail(f"node {i}: first {first[i]}, count {count[i]} lie "
                    f"outside perm ({nv})")
    if int(t.level.max()) > t.depth:
        i = _first_bad(t.level > t.depth)
        raise _fail(f"node {i}: level {int(t.level[i])} is below depth "
                    f"{t.depth}")
    _check_roots(t, first, count)
    k = t.child_count
    split = np.flatnonzero(k != 0)
    kk = k[split].astype(np.intp)
    cf = t.child_first[split].astype(np.intp)
    # Breadth-first: the children of the split nodes, in node order, are
    # nodes 6 .. n_nodes - 1, each after its parent.
    nxt = np.empty(len(split) + 1, np.intp)
    nxt[0] = ROOTS
    np.cumsum(kk, out=nxt[1:])
    nxt[1:] += ROOTS
    bad_leaf = (k == 0) & (t.child_first != 0)
    bad_split = (kk > MAX_CHILDREN) | (cf != nxt[:-1]) | (cf <= split)
    if bad_leaf.any() or bad_split.any():
        i = min(_first_bad(bad_leaf) if bad_leaf.any() else nn,
                int(split[_first_bad(bad_split)]) if bad_split.any() else nn)
        raise _fail(f"node {i}: children {int(t.child_first[i])} .. "
                    f"{int(t.child_first[i])} + {int(k[i])} are not the next "
                    f"{int(k[i])} nodes after it (of {nn})")
    if nxt[-1] != nn:
        raise _fail(f"nodes {int(nxt[-1])} .. {nn - 1} are no node's "
                    "children")
    if nn > ROOTS:
        _check_children(t, first, count, end, split, kk, cf)


def _check_children(t: Any, first: np.ndarray, count: np.ndarray,
                    end: np.ndarray, split: np.ndarray, kk: np.ndarray,
                    cf: np.ndarray) -> None:
    """Each split node's children tile its range of perm in order, one
    level down, each non-empty, their cells its cell and ascending digits.
    Nodes 6 .. n_nodes - 1 are the children, split node by split node."""
    head = np.zeros(t.n_nodes - ROOTS, np.bool_)
    head[cf - ROOTS] = True
    # Where each child starts: its parent's first for the first child,
    # its elder sibling's end for the others.
    expect = end[ROOTS - 1:-1].copy()
    expect[cf - ROOTS] = first[split]
    cell = t.cell
    digit = cell[ROOTS:] & np.uint64(31)
    rising = np.empty(len(digit), np.bool_)
    rising[0] = True
    np.greater(digit[1:], digit[:-1], out=rising[1:])
    bad = ((count[ROOTS:] == 0) | (first[ROOTS:] != expect) |
           (t.level[ROOTS:] != np.repeat(t.level[split] + 1, kk)) |
           ((cell[ROOTS:] >> np.uint64(5)) != np.repeat(cell[split], kk)) |
           ~(head | rising))
    if bad.any():
        j = ROOTS + _first_bad(bad)
        p = int(split[np.searchsorted(cf, j, side="right") - 1])
        raise _fail(f"node {j}, child {j - int(t.child_first[p])} of node "
                    f"{p}, does not continue its parent's range, level or "
                    "cell")
    short = end[cf + kk - 1] != end[split]
    if short.any():
        p = int(split[_first_bad(short)])
        raise _fail(f"the children of node {p} do not hold its "
                    f"{int(count[p])} rays")


def _check_leaves(t: Any) -> None:
    leaves, nn, nv = t.leaves, t.n_nodes, len(t.perm)
    if not len(leaves):
        if t.first is not None and nv:
            raise _fail(f"no leaves for the {nv} rays of perm")
        return
    if int(leaves.max()) >= nn:
        if t.first is None and not nn:
            return  # no ranges to tile, no nodes to bound the index by
        i = _first_bad(leaves >= nn)
        raise _fail(f"leaf {i} names node {int(leaves[i])} of {nn}")
    if t.first is None:
        return
    li = leaves.astype(np.intp)
    first = t.first[li]
    count = t.count[li]
    at = np.empty(len(li) + 1, np.int64)
    at[0] = 0
    np.cumsum(count, out=at[1:])
    bad = (t.child_count[li] != 0) | (count == 0) | (first != at[:-1])
    if bad.any():
        i = _first_bad(bad)
        raise _fail(f"leaf {i} names node {int(leaves[i])} (of {nn}), which "
                    "is no non-empty leaf continuing the tiling of perm at "
                    f"{int(at[i])}")
    if at[-1] != nv:
        raise _fail(f"the leaves cover {int(at[-1])} of the {nv} rays of "
                    "perm")


def _check_bounds(t: Any) -> None:
    """Boxes a renderer may cull with: lo <= hi (no NaN) in each."""
    for name, b in (("root_bounds", t.root_bounds),
                    ("node_bounds", t.node_bounds)):
        if b is not None and len(b):
            ok = b[:, 0] <= b[:, 1]
            if not ok.all():
                i = _first_bad(~ok.all(axis=1))
                raise _fail(f"{name} of node {i} have lo > hi or NaN")


_NODE_ARRAYS = ("first", "count", "child_first", "child_count", "level",
                "cell")


def check_tree(t: Any) -> None:
    """Raises ProtocolError unless Tree t holds together (module doc)."""
    came = [getattr(t, a) is not None for a in _NODE_ARRAYS]
    if any(came) and not all(came):
        raise _fail("the tree lacks some node arrays (first, count, "
                    "child_first, child_count, level, cell come together)")
    if t.n_nodes and not all(came) and t.node_bounds is None:
        raise _fail("the tree lacks node arrays or node_bounds for its "
                    "n_nodes")
    if all(came) and t.n_nodes < ROOTS:
        raise _fail(f"n_nodes {t.n_nodes}: the six roots are always nodes "
                    "0..5")
    _check_rays(t)
    if all(came):
        _check_nodes(t)
    if t.leaves is not None:
        _check_leaves(t)
    _check_bounds(t)
