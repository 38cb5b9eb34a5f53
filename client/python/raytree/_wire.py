"""The wire of the raytree protocol (docs/PROTOCOL.md section 2): the
frame header, the frame types (RT_MSG_MAP in proto/frame.h), the defaults
every client shares and the check of a timeout."""

from __future__ import annotations

import numbers
import struct
from typing import Any, Optional

import numpy as np

from ._errors import InvalidRequestError

MAGIC = b"RTRE"
PROTOCOL_VERSION = 1
HEADER = struct.Struct("<4sHHIIQ")  # magic, version, type, id, meta, data
BUILD_REQUEST, BUILD_RESPONSE, ERROR = 1, 2, 3
INFO_REQUEST, INFO, STATS_REQUEST, STATS, PING, PONG = 4, 5, 6, 7, 8, 9
REGISTER_REGION, REGION, UNREGISTER_REGION = 16, 17, 18
BUILD_SHM_REQUEST, BUILD_SHM_RESPONSE = 19, 20
MAX_META_BYTES = 1 << 20  # the daemon's own limit
#: Where raytreed listens unless told otherwise; RT_DEFAULT_SOCKET in
#: include/raytree/client.h, the systemd unit and the Docker images agree.
DEFAULT_SOCKET = "/run/raytree/raytree.sock"
#: Seconds a call may take unless Client(timeout=...) says otherwise: the C
#: client's RT_CLIENT_TIMEOUT_MS.
DEFAULT_TIMEOUT = 30.0


def _text(s: Any) -> str:
    """A proto2 string field as str (it comes as bytes when its bytes are
    not UTF-8)."""
    return s if isinstance(s, str) else bytes(s).decode("utf-8", "replace")


#: The longest timeout a socket takes (its milliseconds fit an int).
MAX_TIMEOUT = 2147483.0


def check_timeout(timeout: Any) -> Optional[float]:
    """timeout as seconds, or None; InvalidRequestError unless it is a
    finite number > 0 and at most MAX_TIMEOUT."""
    if timeout is None:
        return None
    real = isinstance(timeout, numbers.Real) and not isinstance(
        timeout, (bool, np.bool_))
    t = float(timeout) if real else float("nan")
    if not 0 < t <= MAX_TIMEOUT:
        raise InvalidRequestError(
            "INVALID_ARGUMENT", "timeout must be seconds > 0 and at most "
            f"{MAX_TIMEOUT:.0f}, or None to wait for ever; got {timeout!r}")
    return t
