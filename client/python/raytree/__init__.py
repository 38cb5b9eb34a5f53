"""raytree: a client of the raytreed 5D ray classification daemon.

    import numpy as np, raytree
    with raytree.Client(socket="/run/raytree.sock") as c:
        t = c.build(origins, directions, leaf_size=64)
        for leaf in range(len(t.leaves)):
            rays = t.leaf_rays(leaf)   # indices of one coherent group

See docs/PROTOCOL.md for the wire format and ../shared/SPEC.md section 10.
"""

from ._client import Client, RaytreeError, Tree, decode_tree

__all__ = ["Client", "RaytreeError", "Tree", "decode_tree"]
__version__ = "0.1.0"
