"""raytree: a client of the raytreed 5D ray classification daemon.

    import numpy as np, raytree
    with raytree.Client() as c:        # socket=raytree.DEFAULT_SOCKET
        t = c.build(origins, directions, leaf_size=64)
        for leaf in range(len(t.leaves)):
            rays = t.leaf_rays(leaf)   # indices of one coherent group

Errors are RaytreeError with ``.code``; invalid input is also a ValueError
(InvalidRequestError), a failed or timed-out connection also an OSError
(RaytreeIOError). See docs/PROTOCOL.md for the wire format.
"""

from ._client import (DEFAULT_SOCKET, DEFAULT_TIMEOUT, Client,
                      InvalidRequestError, ProtocolError, RaytreeError,
                      RaytreeIOError, Tree, decode_tree, shm_out_bytes)

__all__ = ["Client", "RaytreeError", "InvalidRequestError", "RaytreeIOError",
           "ProtocolError", "Tree", "decode_tree", "shm_out_bytes",
           "DEFAULT_SOCKET", "DEFAULT_TIMEOUT"]
__version__ = "0.1.0"
