"""Shared-memory regions (docs/PROTOCOL.md section 12): a sealed memfd
mapped here and registered with the daemon, and the size of an output area
that holds any answer."""

from __future__ import annotations

import fcntl
import mmap
import os
import sys
from typing import Optional

import numpy as np

#: Regions a shm=True client keeps at most (the daemon's --max-regions
#: default is 16); with all of them in use a build goes inline.
MAX_REGIONS = 8


def _align64(n: int) -> int:
    return (n + 63) // 64 * 64


def max_nodes(n: int, leaf_size: int = 64, max_depth: int = 11) -> int:
    """The most nodes any tree of n rays can have (rt_tree_max_nodes in
    the C client, whose comment has the proof): the nodes of a level hold
    disjoint rays, a split node more than leaf_size of them and at most 32
    children, and the leaves are at most n."""
    q = n // (leaf_size + 1)
    split = min(6, q)  # split nodes of the level above
    levels = 0
    splits_below = 0
    for level in range(1, max_depth + 1):
        at = min(32 * split, n)
        levels += at
        split = min(at, q) if level < max_depth else 0
        splits_below += split
    return 6 + min(levels, n + splits_below)


def shm_out_bytes(n: int, leaf_size: int = 64, node_bounds: bool = False,
                  max_depth: int = 11) -> int:
    """An output area that holds the answer of any shared-memory build of
    n rays (rt_shm_out_bytes in the C client: a proven upper bound). A
    smaller area works too: an answer that does not fit comes inline."""
    nodes = max_nodes(n, leaf_size or 1, max_depth)

    def a8(b: int) -> int:
        return (b + 7) // 8 * 8

    total = 4 * n + 8  # perm and invalid, each padded by at most 4 bytes
    total += 3 * a8(4 * nodes) + 2 * a8(nodes) + 8 * nodes  # node arrays
    total += a8(4 * min(n, nodes))  # leaves
    if node_bounds:
        total += 40 * nodes
    return a8(total)


class _Region:
    """A memfd sealed against shrinking and growing, mapped here and
    registered with the daemon: one build's rays and answer at a time.
    The trees answered through it are numpy views of the mapping, all made
    from one array whose memoryview base the region holds; it is reused
    only once no array of the last tree is alive, which is when nothing
    but the region refers to that memoryview any more."""

    def __init__(self, size: int):
        fd = os.memfd_create("raytree-region",
                             os.MFD_CLOEXEC | os.MFD_ALLOW_SEALING)
        try:
            os.ftruncate(fd, size)
            fcntl.fcntl(fd, fcntl.F_ADD_SEALS,
                        fcntl.F_SEAL_SHRINK | fcntl.F_SEAL_GROW)
            self.mm = mmap.mmap(fd, size)
        except OSError:
            os.close(fd)
            raise
        self.fd: Optional[int] = fd
        self.size = size
        self.id = 0
        self.busy = False  # a build in flight uses it
        self._base: Optional[memoryview] = None

    def answer_bytes(self) -> np.ndarray:
        """The region as bytes for the next tree's arrays to view."""
        whole = np.frombuffer(self.mm, np.uint8)
        self._base = whole.base
        return whole

    def free(self) -> bool:
        # References to the base: ours and getrefcount's argument; any
        # more are arrays of the last tree, still alive.
        return not self.busy and (self._base is None or
                                  sys.getrefcount(self._base) <= 2)

    def close(self) -> None:
        """Unmaps it, unless arrays of its last tree are still alive: they
        keep the mapping until they go."""
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
        if self.free():
            if self._base is not None:
                self._base.release()
            self._base = None
            self.mm.close()
