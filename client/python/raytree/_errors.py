"""The exceptions of the raytree client."""

from __future__ import annotations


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


def out_of_memory(what: str) -> RaytreeError:
    """The RaytreeError of a MemoryError while doing what."""
    return error("OUT_OF_MEMORY", f"out of memory {what}: free memory or "
                 "send smaller batches")
